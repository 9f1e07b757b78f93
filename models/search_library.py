"""Primitives that inserted on simulated development scenes, proposed to the twin search (issue 16).

Each scene's search starts from one policy's action and searches around it, so what it finds
depends on where that policy puts it: on Table II's scenes the three seeds' searches each missed
scenes that another seed's search inserted (README, "Where the search is the limit"). The library
pools experience across scenes instead: the primitives that inserted the *true* scene on
development scenes (`dlo policy eval --seed 2027`, never Table II's seed), with what the robot
knew there. For a new scene the search adds the primitives of the ``k`` nearest library scenes
(``TwinSearch``'s explore stage, ``SearchConfig.library_members``) and judges them in the twins
like every other candidate: a library primitive is only a proposal.

Nearness is in what the robot knows (``features``): the measured ring angle, the estimated f (in
log: a rope twice as floppy is as far as one half as floppy), the ring's x from the rope's head on
the table and the ring's height, each divided by a scale (``FEATURE_SCALES``) at which the
successful primitives of neighbouring scenes were judged alike. The action is in the ring's own
frame (``sim.primitive.decode_action``), so it transfers between scenes whose ring moved.

A policy's library is built from *its own* searches (`dlo policy library --from-log LOG --out
static/models/search_library/<policy file stem>.npz`), so a seed's row in Table II stays that seed's
policy and its own experience; "shipped" finds it by the policy's file name (``shipped_for``). The
file is an ``.npz`` of ``features`` (N, 4), ``actions`` (N, 7) and ``layout`` (``from_logs``).
"""

from __future__ import annotations

import dataclasses
import functools
import pathlib

import numpy as np

from sim.primitive import ACTION_DIM

FEATURE_NAMES = ("ring_angle_rad", "log_f_per_m", "ring_x_from_head_m", "ring_z_m")
FEATURE_SCALES = np.array([0.1, 0.25, 0.02, 0.02])
"""Per feature, the difference that counts as one unit of distance: 0.1 rad (6 degrees) of ring
angle, a factor 1.28 of f, 2 cm of ring position (the ring's box is +-5 cm)."""

SHIPPED_DIR = pathlib.Path(__file__).resolve().parent.parent / "static" / "models" / "search_library"


class LibraryError(ValueError):
    """A library file that cannot be used (missing, corrupt, wrong layout); the message says why."""


def shipped_library_path(layout: str, policy_name: str | None = None) -> pathlib.Path:
    """The shipped library of one policy (named after its file: its own development searches), or
    with ``policy_name`` None the layout's."""
    if policy_name is not None:
        return SHIPPED_DIR / f"{pathlib.Path(policy_name).stem}.npz"
    return SHIPPED_DIR / f"{layout}.npz"


def shipped_for(layout: str, policy_name: str | None) -> pathlib.Path | None:
    """What "shipped" means for a policy: its own library if one ships, else the layout's, else None."""
    for path in ([shipped_library_path(layout, policy_name)] if policy_name else []) + [shipped_library_path(layout)]:
        if path.is_file():
            return path
    return None


def features(ring_angle_rad, flexibility_per_m, ring_centre_m, head_x_m) -> np.ndarray:
    """(4,) the library's coordinates of one scene as the robot knows it."""
    centre = np.asarray(ring_centre_m, dtype=float)
    return np.array(
        [
            float(ring_angle_rad),
            float(np.log(max(float(flexibility_per_m), 1e-6))),
            float(centre[0] - head_x_m),
            float(centre[2]),
        ]
    )


@dataclasses.dataclass(frozen=True)
class Library:
    features: np.ndarray
    """(N, 4) the development scenes' ``features``."""
    actions: np.ndarray
    """(N, 7) the primitive that inserted each, in [-1, 1]."""
    layout: str

    def __post_init__(self):
        f, a = np.asarray(self.features, float), np.asarray(self.actions, float)
        if f.ndim != 2 or f.shape[1] != len(FEATURE_NAMES) or a.shape != (len(f), ACTION_DIM):
            raise LibraryError(
                f"a library needs features (N, {len(FEATURE_NAMES)}) and actions (N, {ACTION_DIM}); "
                f"got {f.shape} and {a.shape}"
            )
        if not (np.all(np.isfinite(f)) and np.all(np.isfinite(a)) and np.all(np.abs(a) <= 1.0)):
            raise LibraryError("a library's features must be finite and its actions in [-1, 1]")

    def __len__(self) -> int:
        return len(self.features)

    def nearest(self, feature: np.ndarray, k: int) -> np.ndarray:
        """(min(k, N), 7) the actions of the k library scenes nearest ``feature``, nearest first
        (ties by index: deterministic)."""
        if k <= 0 or len(self) == 0:
            return np.zeros((0, ACTION_DIM))
        d = np.linalg.norm((np.asarray(self.features) - feature) / FEATURE_SCALES, axis=1)
        order = np.argsort(d, kind="stable")[:k]
        return np.asarray(self.actions, float)[order]

    def save(self, path) -> pathlib.Path:
        path = pathlib.Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "wb") as fh:  # np.savez would append .npz to a name without it
            np.savez_compressed(
                fh,
                features=np.asarray(self.features, np.float32),
                actions=np.asarray(self.actions, np.float32),
                layout=np.array(self.layout),
                feature_names=np.array(FEATURE_NAMES),
            )
        return path


def load(path, layout: str | None = None) -> Library:
    """The library at ``path``; ``LibraryError`` with the fix if it is missing, unreadable or of
    another layout than ``layout``."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise LibraryError(
            f"no search library at {path}: build one with `dlo policy library --from-log LOG --out {path}`, "
            "or run the search without one (--library none)"
        )
    try:
        with np.load(path, allow_pickle=False) as z:
            names = tuple(str(n) for n in z["feature_names"])
            lib = Library(z["features"].astype(float), z["actions"].astype(float), str(z["layout"]))
    except LibraryError:
        raise
    except Exception as exc:  # a truncated or foreign file: say which, never crash the caller
        raise LibraryError(f"{path} is not a search library ({type(exc).__name__}: {exc})") from exc
    if names != FEATURE_NAMES:
        raise LibraryError(f"{path} has features {names}, this version reads {FEATURE_NAMES}: rebuild it")
    if layout is not None and lib.layout != layout:
        raise LibraryError(f"{path} is a {lib.layout!r}-layout library; the search's layout is {layout!r}")
    return lib


@functools.lru_cache(maxsize=8)
def _cached(path: str, layout: str, stamp: tuple) -> Library:
    return load(path, layout)


def _load_cached(path: pathlib.Path, layout: str) -> Library:
    """``load``, once per file version (its modification time and size: a rebuilt file is read anew)."""
    try:
        st = path.stat()
    except OSError:
        return load(path, layout)  # missing: load says so, with the fix
    return _cached(str(path), layout, (st.st_mtime_ns, st.st_size))


def _path(spec: str, layout: str, policy_name: str | None) -> pathlib.Path | None:
    if spec == "none":
        return None
    if spec == "shipped":
        return shipped_for(layout, policy_name)
    return pathlib.Path(spec).resolve()


def resolve(spec: str, layout: str, policy_name: str | None = None) -> Library | None:
    """``SearchConfig.library``: "shipped" (``shipped_for``: the policy's own shipped library, else the
    layout's, else none), "none", or a path (an error if unusable)."""
    path = _path(spec, layout, policy_name)
    return None if path is None else _load_cached(path, layout)


def travelling(spec: str, layout: str, policy_name: str | None = None) -> bytes | None:
    """The bytes of the library ``spec`` names for the policy (the shipped one included), for a task
    on another machine, which has none of this one's files; None for no library. Checked here: an
    unusable file is refused before any task starts."""
    if resolve(spec, layout, policy_name) is None:
        return None
    return _path(spec, layout, policy_name).read_bytes()


def from_logs(paths, layout: str = "arm") -> tuple[Library, dict]:
    """The library of the scenes that the executed primitive inserted, from twin-search logs (lines
    with "action", "knowledge" and the true "success"; ``EvalSearcher`` writes them), and counts."""
    from models.twin_search import _log_rows

    feats, acts = [], []
    counts = {"lines": 0, "inserted": 0, "without_action": 0}
    for p in paths:
        for r in _log_rows(p):  # batch order, whatever order a pool's batches finished in
            counts["lines"] += 1
            if not {"action", "knowledge", "success", "f_estimate_per_m"} <= set(r):
                raise LibraryError(
                    f"{p}: a log line without the executed action and the robot's knowledge "
                    "(written before they were logged): re-run the evaluation with --search-log"
                )
            if not r["success"]:
                continue
            if r["action"] is None:
                counts["without_action"] += 1
                continue
            k = r["knowledge"]
            if not {"ring_angle_rad", "ring_centre_m", "head_x_m"} <= set(k):
                raise LibraryError(f"{p}: a log line's knowledge lacks the ring pose or the rope's head: {k}")
            feats.append(features(k["ring_angle_rad"], r["f_estimate_per_m"], k["ring_centre_m"], k["head_x_m"]))
            acts.append(r["action"])
            counts["inserted"] += 1
    if not feats:
        raise LibraryError(f"no inserted scene in {[str(p) for p in paths]}: nothing to build a library from")
    return Library(np.stack(feats), np.clip(np.array(acts, float), -1.0, 1.0), layout), counts
