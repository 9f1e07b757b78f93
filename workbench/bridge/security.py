"""The state stream's protection when the bridge has a token: ZeroMQ CURVE with keys derived
from the token (issue 13).

The command socket authenticates each request by its token; the state (PUB) socket cannot, as a
subscriber sends nothing. With a token, the PUB socket is a CURVE server and admits only the one
client key that the token derives, checked by a ZAP handler: a subscriber without the token can
neither complete the handshake nor read a state message, and what is sent is encrypted.

Both key pairs are derived from the token with SHA-256 over a fixed label (so either side can
compute them); the token itself never travels on the state socket.

Must not import the server, the planner or the backends.
"""

from __future__ import annotations

import hashlib
import hmac

import zmq
import zmq.auth.thread

_SERVER_LABEL = b"dlo-bridge state server v1\0"
_CLIENT_LABEL = b"dlo-bridge state client v1\0"


def _keypair(token: str, label: bytes) -> tuple[bytes, bytes]:
    """(public, secret) Z85 CURVE keys derived from the token."""
    secret = zmq.utils.z85.encode(hashlib.sha256(label + token.encode("utf-8")).digest())
    return zmq.curve_public(secret), secret


def serve_curve(ctx: zmq.Context, sock: zmq.Socket, token: str) -> zmq.auth.thread.ThreadAuthenticator:
    """Make ``sock`` (before bind) a CURVE server admitting only the token's client key; returns
    the running authenticator (stop it before terminating the context)."""
    server_public, server_secret = _keypair(token, _SERVER_LABEL)
    client_public, _ = _keypair(token, _CLIENT_LABEL)
    auth = zmq.auth.thread.ThreadAuthenticator(ctx)
    auth.start()
    auth.configure_curve_callback("*", credentials_provider=_OnlyKey(client_public))
    sock.curve_secretkey = server_secret
    sock.curve_publickey = server_public
    sock.curve_server = True
    return auth


def connect_curve(sock: zmq.Socket, token: str) -> None:
    """Make ``sock`` (before connect) a CURVE client of a bridge with this token."""
    server_public, _ = _keypair(token, _SERVER_LABEL)
    client_public, client_secret = _keypair(token, _CLIENT_LABEL)
    sock.curve_serverkey = server_public
    sock.curve_publickey = client_public
    sock.curve_secretkey = client_secret


class _OnlyKey:
    """ZAP credentials provider that admits exactly one CURVE client key."""

    def __init__(self, public_key_z85: bytes):
        self._key = public_key_z85

    def callback(self, domain: str, key_z85: bytes) -> bool:
        return hmac.compare_digest(key_z85, self._key)
