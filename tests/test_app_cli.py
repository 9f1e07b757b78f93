"""``python -m workbench.app`` serves the page on the requested loopback port and stops on Ctrl-C."""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
import urllib.request

from browser import free_port, wait_until

from workbench.app import cli


def test_add_arguments_defaults_to_loopback_8080():
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    args = parser.parse_args([])
    assert (args.host, args.port) == ("127.0.0.1", 8080)
    assert parser.parse_args(["--port", "9001", "--host", "0.0.0.0"]).port == 9001


def test_module_serves_the_page_and_stops_cleanly_on_ctrl_c():
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "workbench.app", "--port", str(port)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:

        def page_served():
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=1) as response:
                    return response.status == 200
            except OSError:
                return proc.poll() is not None  # stop polling if it died

        assert wait_until(page_served, timeout_s=60, poll_s=0.2) and proc.poll() is None
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=60)  # shutdown stops the bridge child too; slow when loaded
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out
    assert f"127.0.0.1:{port}" in out and "stopped" in out
    assert "Traceback" not in out, out
