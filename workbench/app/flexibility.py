"""The live flexibility estimate of the viewer's rope material, GUI-free.

For the rope's current material the ``FlexibilityMonitor`` computes, on its own thread, the two
numbers the Flexibility panel shows, both under the predefined estimation grasp of
``models.flex_data`` (its functions, not a copy of them):

* the GNN estimate: the shipped ``static/models/flex_gnn.pt`` (``models.flex_estimators``) on
  ``observed_points`` (paper p_21..p_40 of the settled n = 40 rope grasped at particle 9);
* the analytic value: eq. (2) on the settled n = 20 rope grasped at particle 9
  (``label_flexibility``), the label the GNN was trained to predict.

Both settles take about 10-20 ms of one core, so a change is computed at once; requests made while
one is running coalesce into the latest. A missing or corrupt checkpoint (or a missing torch) leaves
``error`` set and the monitor idle: the panel shows the reason and everything else runs.
"""

from __future__ import annotations

import collections
import dataclasses
import threading
import time
from collections.abc import Callable

from sim.materials import PRESET_STIFFNESS_RATIO_RANGE, RopeMaterial
from sim.statics import NotSettled

HISTORY_LENGTH = 240
"""Samples kept for the live plot (one per estimate and one per sampling tick)."""


@dataclasses.dataclass(frozen=True)
class Estimate:
    """One estimate of one material."""

    material: RopeMaterial
    gnn_per_m: float
    """The GNN's f [1/m]."""
    analytic_per_m: float
    """Eq. (2) on the settled label rope, f [1/m]."""
    requested_s: float
    """``time.perf_counter()`` when the material was requested."""
    finished_s: float
    """``time.perf_counter()`` when both values were known."""

    @property
    def latency_s(self) -> float:
        return self.finished_s - self.requested_s


class OutsideEstimator(ValueError):
    """The rope lies outside the range the flexibility estimator was made for."""


class FlexibilityMonitor:
    """Estimates f of the latest requested material on a daemon thread; ``latest`` is the newest."""

    def __init__(self, model_path=None):
        self.error: str | None = None
        """Why the estimator is unavailable (None when it loaded)."""
        self._estimator = None
        try:
            from models.flex_estimators import load_estimator  # torch: only when the panel is built

            self._estimator = load_estimator("gnn", model_path)
        except Exception as exc:  # missing file, corrupt file, missing torch: the panel says which
            self.error = f"{type(exc).__name__}: {exc}"
        self._cond = threading.Condition()
        self._pending: tuple[RopeMaterial, float] | None = None
        self._stop = False
        self._listeners: list[Callable[[Estimate], None]] = []
        self.latest: Estimate | None = None
        self.history: collections.deque[tuple[float, float, float]] = collections.deque(maxlen=HISTORY_LENGTH)
        """(time [s] since start, GNN f, analytic f) samples for the plot."""
        self.t0 = time.perf_counter()
        self.failure: str | None = None
        """The last computation's error, if it failed (the material is then shown as unknown)."""
        self.failed_material: RopeMaterial | None = None
        """The material of that failure."""
        self._thread = threading.Thread(target=self._run, name="workbench-flex", daemon=True)

    @property
    def available(self) -> bool:
        return self._estimator is not None

    def on_estimate(self, listener: Callable[[Estimate], None]) -> None:
        """Call ``listener(estimate)`` on the monitor's thread after each new estimate."""
        self._listeners.append(listener)

    def start(self) -> None:
        if self.available and not self._thread.is_alive():
            self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        if self._thread.is_alive():
            self._thread.join(timeout_s)

    def request(self, material: RopeMaterial) -> None:
        """Estimate ``material`` soon (non-blocking); supersedes a request not yet started."""
        if not self.available:
            return
        with self._cond:
            self._pending = (material, time.perf_counter())
            self._cond.notify_all()

    def estimate_for(self, material: RopeMaterial, timeout_s: float = 2.0) -> Estimate | None:
        """The estimate of exactly ``material``, waiting up to ``timeout_s`` for it; None if none came."""
        deadline = time.perf_counter() + timeout_s
        with self._cond:
            while self.latest is None or self.latest.material != material:
                left = deadline - time.perf_counter()
                if left <= 0 or not self.available:
                    return None
                self._cond.wait(left)
            return self.latest

    def compute(self, material: RopeMaterial) -> tuple[float, float]:
        """(GNN f, analytic f) [1/m] of ``material`` under the estimation grasp, on this thread.

        Raises ``OutsideEstimator`` for a rope beyond the presets' EI / rho: the estimator was
        trained on that range, and floppier ropes do not settle within the data's settle."""
        from models.flex_data import label_flexibility, observed_points

        ratio = material.bend_stiffness_nm2 / material.linear_density_kg_per_m
        lo, hi = PRESET_STIFFNESS_RATIO_RANGE
        if not lo * (1 - 1e-9) <= ratio <= hi * (1 + 1e-9):
            raise OutsideEstimator(
                f"this rope is outside what the estimator knows: EI/ρ = {ratio:.2g} m³/s², the "
                f"presets span {lo:.2g} (silk) .. {hi:.2g} (wire rope); "
                + ("make it stiffer or lighter" if ratio < lo else "make it floppier or heavier")
            )

        gnn = float(self._estimator.predict(observed_points([material]))[0])
        return gnn, float(label_flexibility([material])[0])

    def sample(self) -> None:
        """Append the latest estimate at the current time, so the plot runs on while nothing changes."""
        latest = self.latest
        if latest is not None:
            self.history.append((time.perf_counter() - self.t0, latest.gnn_per_m, latest.analytic_per_m))

    def _run(self) -> None:
        while True:
            with self._cond:
                while self._pending is None and not self._stop:
                    self._cond.wait()
                if self._stop:
                    return
                material, requested = self._pending
                self._pending = None
            try:
                gnn, analytic = self.compute(material)
            except OutsideEstimator as exc:
                self.failure, self.failed_material = str(exc), material
                continue
            except NotSettled:
                self.failure, self.failed_material = (
                    (
                        "this rope did not come to rest under the estimation grasp within the estimator's "
                        "settle (60 s simulated); make it stiffer or lighter"
                    ),
                    material,
                )
                continue
            except Exception as exc:  # a material the settle rejects: say so, keep running
                self.failure, self.failed_material = f"the estimate failed: {exc}", material
                continue
            self.failure = None
            estimate = Estimate(material, gnn, analytic, requested, time.perf_counter())
            with self._cond:
                self.latest = estimate
                self._cond.notify_all()
            self.sample()
            for listener in self._listeners:
                listener(estimate)
