"""Runs the page keeps (issue 17 item 8): a Preview or a robot run, recorded frame by frame, saved
under ``runs/workbench/`` and replayed in the page; GUI-free.

A run is saved as three files with one stem, ``<UTC time>_<kind>``:
- ``.npz``: the trajectory the page replays, one row per frame: ``t_s`` (F,) [s], ``rope_m``
  (F, n, 3) [m], ``gripper`` (F, 4) (x, y, z [m], clamp pitch [rad]), ``grasp_index`` (F,),
  ``ring`` (F, 5) (centre x, y, z [m], theta [rad], inner radius [m]), ``arm_q`` (F, 7) [rad]
  (empty without an arm), and ``meta``, one JSON string: the kind, the scene
  (``scene_file``'s format), the chosen primitive, the Preflight's per-scene outcomes and the
  verdict. Read with ``np.load(path, allow_pickle=False)``.
- ``.viser``: viser's own scene recording (``ViserServer.get_scene_serializer``) of the same frames.
- ``.html``: viser's client with that recording embedded: it plays offline in any browser, with
  no server (double-click the file).

``read_run`` checks every array's shape and the metadata before anything is drawn: a corrupt or
foreign file is a ``RunFileError`` that says what is wrong.
"""

from __future__ import annotations

import base64
import dataclasses
import datetime
import json
import pathlib
import zipfile

import numpy as np

from sim.ring import Ring

REPO_ROOT = pathlib.Path(__file__).resolve().parents[2]
DEFAULT_RUNS_DIR = REPO_ROOT / "runs" / "workbench"
FORMAT = "dlo-workbench run v1"
MAX_FRAMES = 60 * 120
"""A recording stops growing after two minutes of frames (a run that never ends)."""


class RunFileError(ValueError):
    """A run file that cannot be replayed; the message says which file and why."""


@dataclasses.dataclass
class Run:
    """One recorded run: its frames and what it was."""

    meta: dict
    t_s: np.ndarray
    rope_m: np.ndarray
    gripper: np.ndarray
    grasp_index: np.ndarray
    ring: np.ndarray
    arm_q: np.ndarray
    name: str = ""
    """The file stem it was saved as or read from."""

    @property
    def frames(self) -> int:
        return len(self.t_s)

    def ring_at(self, i: int) -> Ring:
        c = self.ring[i]
        return Ring(centre_m=(float(c[0]), float(c[1]), float(c[2])), angle_rad=float(c[3]), inner_radius_m=float(c[4]))

    def summary(self) -> str:
        """One line for the list: when, what, and how it ended."""
        m = self.meta
        return f"{self.name}: {m.get('kind', '?')}, {self.frames} frames, {m.get('verdict') or 'no verdict'}"


def ring_row(ring: Ring) -> list[float]:
    return [*map(float, ring.centre_m), float(ring.angle_rad), float(ring.inner_radius_m)]


class RunRecorder:
    """Collects one run's frames (``add``) and the scene recording of viser's serializer."""

    def __init__(self, kind: str, meta: dict, serializer=None):
        self.kind = kind
        self.meta = dict(
            meta,
            kind=kind,
            format=FORMAT,
            started_utc=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        )
        self._serializer = serializer
        self._rows: list[tuple] = []
        self._t0: float | None = None
        self._last_t: float | None = None

    def add(self, t: float, snapshot, arm_q=None) -> None:
        """One frame: ``snapshot`` (a ``controller.Snapshot``) at time ``t`` [s, perf_counter]."""
        if len(self._rows) >= MAX_FRAMES:
            return
        if self._t0 is None:
            self._t0 = t
        if self._serializer is not None and self._last_t is not None:
            self._serializer.insert_sleep(max(0.0, t - self._last_t))
        self._last_t = t
        q = np.zeros(0) if arm_q is None else np.asarray(arm_q, dtype=float)[:7]
        self._rows.append(
            (
                t - self._t0,
                snapshot.positions_m.copy(),
                snapshot.gripper_pose.copy(),
                snapshot.grasp_index,
                ring_row(snapshot.ring),
                q,
            )
        )

    @property
    def frames(self) -> int:
        return len(self._rows)

    def finish(self, **meta) -> tuple[Run, bytes | None]:
        """The run (``meta`` added: the verdict and the like) and the serialized scene recording."""
        self.meta.update(meta)
        recording = self._serializer.serialize() if self._serializer is not None else None
        self._serializer = None
        rows = self._rows
        q = [r[5] for r in rows]
        arm_q = np.stack(q) if q and all(len(v) == 7 for v in q) else np.zeros((0, 7))
        run = Run(
            self.meta,
            np.array([r[0] for r in rows], dtype=float),
            np.stack([r[1] for r in rows]) if rows else np.zeros((0, 0, 3)),
            np.stack([r[2] for r in rows]) if rows else np.zeros((0, 4)),
            np.array([r[3] for r in rows], dtype=np.int64),
            np.array([r[4] for r in rows], dtype=float).reshape(-1, 5),
            arm_q,
        )
        return run, recording

    def cancel(self) -> None:
        """Drop the recording (and unregister viser's serializer)."""
        if self._serializer is not None:
            self._serializer.serialize()
            self._serializer = None


def stem_for(kind: str, when: datetime.datetime | None = None) -> str:
    when = when or datetime.datetime.now(datetime.timezone.utc)
    return f"{when.strftime('%Y%m%dT%H%M%S_%fZ')[:-4]}_{kind}"


def offline_html(recording: bytes) -> bytes:
    """viser's single-file client with ``recording`` embedded (``window.__VISER_EMBED_DATA__``):
    it plays the recording with no server, from a file."""
    import viser

    client = pathlib.Path(viser.__file__).parent / "client" / "build" / "index.html"
    page = client.read_text(encoding="utf-8")
    data = base64.b64encode(recording).decode("ascii")
    script = f'<script>window.__VISER_EMBED_DATA__ = "{data}";</script>'
    return page.replace("<head>", "<head>" + script, 1).encode("utf-8")


def save_run(run: Run, recording: bytes | None, runs_dir: pathlib.Path, stem: str) -> list[pathlib.Path]:
    """Write the run's files (module docstring); returns their paths."""
    runs_dir.mkdir(parents=True, exist_ok=True)
    npz = runs_dir / f"{stem}.npz"
    np.savez_compressed(
        npz,
        meta=np.array(json.dumps(run.meta)),
        t_s=run.t_s,
        rope_m=run.rope_m,
        gripper=run.gripper,
        grasp_index=run.grasp_index,
        ring=run.ring,
        arm_q=run.arm_q,
    )
    paths = [npz]
    if recording is not None:
        viser_file = runs_dir / f"{stem}.viser"
        viser_file.write_bytes(recording)
        html = runs_dir / f"{stem}.html"
        html.write_bytes(offline_html(recording))
        paths += [viser_file, html]
    run.name = stem
    return paths


def list_runs(runs_dir: pathlib.Path) -> list[str]:
    """The run files' stems in ``runs_dir``, newest first."""
    if not runs_dir.is_dir():
        return []
    return sorted((p.stem for p in runs_dir.glob("*.npz")), reverse=True)


def read_run(path: pathlib.Path) -> Run:
    """The run in ``path``, every array checked; ``RunFileError`` saying what is wrong otherwise."""
    path = pathlib.Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in ("meta", "t_s", "rope_m", "gripper", "grasp_index", "ring", "arm_q")}
    except FileNotFoundError:
        raise RunFileError(f"{path.name} does not exist") from None
    except KeyError as err:
        raise RunFileError(f"{path.name} is not a workbench run (no {err} array)") from None
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as err:
        raise RunFileError(f"{path.name} is not a readable run file ({type(err).__name__}: {err})") from None
    try:
        meta = json.loads(str(arrays["meta"]))
    except (ValueError, TypeError):
        raise RunFileError(f"{path.name}: its meta is not JSON") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise RunFileError(f"{path.name} is not a {FORMAT!r} file")
    t, rope, grip = arrays["t_s"], arrays["rope_m"], arrays["gripper"]
    F = len(t)
    checks = [
        (t.ndim == 1 and F >= 1, "t_s must be (F,) with F >= 1"),
        (rope.ndim == 3 and rope.shape[0] == F and rope.shape[2] == 3, "rope_m must be (F, n, 3)"),
        (grip.shape == (F, 4), "gripper must be (F, 4)"),
        (arrays["grasp_index"].shape == (F,), "grasp_index must be (F,)"),
        (arrays["ring"].shape == (F, 5), "ring must be (F, 5)"),
        (arrays["arm_q"].shape in ((0, 7), (F, 7)), "arm_q must be (0, 7) or (F, 7)"),
    ]
    for ok, what in checks:
        if not ok:
            raise RunFileError(f"{path.name}: {what}")
    for key in ("t_s", "rope_m", "gripper", "ring", "arm_q"):
        if not np.all(np.isfinite(arrays[key].astype(float))):
            raise RunFileError(f"{path.name}: {key} has NaN or infinite values")
    n = rope.shape[1]
    if np.any(arrays["grasp_index"] < 0) or np.any(arrays["grasp_index"] >= n):
        raise RunFileError(f"{path.name}: grasp_index outside [0, {n - 1}]")
    try:
        for row in arrays["ring"][:: max(1, F // 8)]:
            Ring(centre_m=tuple(row[:3]), angle_rad=row[3], inner_radius_m=row[4]).validated()
    except ValueError as err:
        raise RunFileError(f"{path.name}: a ring in it is refused ({err})") from None
    return Run(
        meta,
        t.astype(float),
        rope.astype(float),
        grip.astype(float),
        arrays["grasp_index"].astype(int),
        arrays["ring"].astype(float),
        arrays["arm_q"].astype(float),
        name=path.stem,
    )


class Replay:
    """A run being played back in the page against the wall clock: ``frame_at(t)``."""

    def __init__(self, run: Run, t0: float):
        self.run = run
        self.t0 = t0
        self.index = 0

    def frame_at(self, t: float) -> int | None:
        """The frame to show at wall time ``t`` [s, perf_counter], or None once the run is over."""
        elapsed = t - self.t0
        if elapsed > self.run.t_s[-1]:
            return None
        self.index = int(np.clip(np.searchsorted(self.run.t_s, elapsed, side="right") - 1, 0, self.run.frames - 1))
        return self.index
