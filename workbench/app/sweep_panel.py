"""The Sweep folder (issue 17 item 9): success against ring angle for the current rope and policy,
live in the page (the README's ring-angle figure): at each angle the policy's own suggestion,
preflighted on perturbed scenes (``PolicyAdvisor.sweep``), drawn point by point in a uPlot plot.

The sweep runs on its own thread (``worker.Job``), so the sliders and the live simulation stay
responsive; it is for the rope, ring radius and position and f at the moment Sweep was pressed
(the folder says so), shows its progress, and Stop ends it after the angle in flight.
"""

from __future__ import annotations

import math
import threading

import numpy as np

from workbench.app.controller import RopeController
from workbench.app.params import RING_ANGLE_DEG
from workbench.app.plots import axes
from workbench.app.policy import PolicyAdvisor, SweepPoint
from workbench.app.policy_panel import PolicyPanel, SceneInputs
from workbench.app.worker import Job, failure_text

PLOT_HEIGHT_PX = 200
SUCCESS_STROKE = "#2a6fdb"
DEFAULT_ANGLES = 10
DEFAULT_SCENES = 16


class SweepPanel:
    def __init__(self, server, advisor: PolicyAdvisor, controller: RopeController, policy: PolicyPanel):
        import viser.uplot as uplot

        self._advisor = advisor
        self._controller = controller
        self._policy = policy
        self._job = Job("workbench-sweep")
        self._stop = threading.Event()
        self.points: list[SweepPoint] = []
        gui = server.gui
        with gui.add_folder("Sweep", expand_by_default=False):
            self.help = gui.add_markdown(
                f"success against ring angle for this rope and policy ({RING_ANGLE_DEG.low:g}-{RING_ANGLE_DEG.high:g}°)"
            )
            self.angles = gui.add_number(
                "angles", DEFAULT_ANGLES, min=2, max=28, step=1, hint="ring angles from 0 to 135 degrees"
            )
            self.scenes = gui.add_number(
                "scenes per angle",
                DEFAULT_SCENES,
                min=1,
                max=64,
                step=1,
                hint="perturbed scenes preflighted at each angle",
            )
            self.button = gui.add_button(
                "Sweep ring angle",
                color="green",
                hint="the policy's suggestion at each angle, preflighted (on its own thread)",
            )
            self.button.on_click(lambda _: self.start())
            self.stop_button = gui.add_button("Stop sweep", disabled=True)
            self.stop_button.on_click(lambda _: self._stop.set())
            self.progress = gui.add_progress_bar(0.0)
            self.info = gui.add_markdown("no sweep yet")
            empty = np.zeros(0)
            self.plot = gui.add_uplot(
                (empty, empty),
                (
                    uplot.Series(label="θ [deg]"),
                    uplot.Series(label="success [%]", stroke=SUCCESS_STROKE, width=2, points={"show": True, "size": 7}),
                ),
                scales={
                    "x": uplot.Scale(time=False, range=(RING_ANGLE_DEG.low, RING_ANGLE_DEG.high)),
                    "y": uplot.Scale(range=(-3.0, 106.0)),
                },
                axes=axes("ring angle θ [deg]", "success [%]"),
                height=PLOT_HEIGHT_PX,
                title="predicted success against ring angle",
            )
        if not advisor.available:
            self.info.content = f"**{advisor.error}** (sweep disabled)"
            self.button.disabled = True

    @property
    def running(self) -> bool:
        return self._job.running

    def start(self) -> bool:
        """Start a sweep on its own thread; False, with a notice, if one runs or there is no f."""
        if self.running or not self._advisor.available:
            return False
        inputs = self._policy.scene_inputs("sweep refused")
        if inputs is None:
            return False
        ring, material, f = inputs.ring, inputs.material, inputs.f_per_m
        n = int(min(max(self.angles.value, 2), 28))
        scenes = int(min(max(self.scenes.value, 1), 64))
        angles = np.radians(np.linspace(RING_ANGLE_DEG.low, RING_ANGLE_DEG.high, n))
        self.points = []
        self._stop.clear()
        self.button.disabled, self.stop_button.disabled = True, False
        self.progress.value = 0.0
        f_text = "" if f is None else f", f = {f:.2f} 1/m"
        self._scene_text = (
            f"{inputs.preset} (EI {material.bend_stiffness_nm2:.2g} N m²{f_text}), ring r "
            f"{100 * ring.inner_radius_m:.1f} cm at x {100 * ring.centre_m[0]:.1f} z "
            f"{100 * ring.centre_m[2]:.1f} cm, {scenes} scenes per angle"
        )
        self.info.content = f"sweeping {n} angles: {self._scene_text}..."
        return self._job.start(lambda: self._run(inputs, angles, scenes), failed=self._failed, ended=self._ended)

    def wait(self, timeout_s: float = 120.0) -> bool:
        return self._job.wait(timeout_s)

    def _run(self, inputs: SceneInputs, angles, scenes: int) -> None:
        self._advisor.sweep(
            inputs.ring,
            inputs.material,
            inputs.f_per_m,
            angles,
            scenes,
            on_point=lambda i, p: self._add(p, i + 1, len(angles)),
            should_stop=self._stop.is_set,
        )
        done = "stopped" if self._stop.is_set() else "done"
        self.info.content = f"**sweep {done}** ({len(self.points)} of {len(angles)} angles): {self._scene_text}"

    def _failed(self, err: Exception) -> None:  # a scene the simulator refuses: say so, stay usable
        self.info.content = f"sweep failed: {failure_text(err)}"

    def _ended(self) -> None:
        self.button.disabled, self.stop_button.disabled = False, True

    def _add(self, point: SweepPoint, done: int, total: int) -> None:
        """After each angle (on the sweep's thread): the point joins the plot, the bar moves."""
        self.points.append(point)
        self.plot.data = (
            np.array([math.degrees(p.angle_rad) for p in self.points]),
            np.array([100.0 * p.success_rate for p in self.points]),
        )
        self.progress.value = round(100.0 * done / total, 1)
        self.info.content = (
            f"sweeping: {done}/{total} angles, θ = {math.degrees(point.angle_rad):.0f}° → "
            f"{100 * point.success_rate:.0f} % · {self._scene_text}"
        )
