"""The Trial folder (inside Robot): one trial of ``workbench.trial`` on the page's rope and ring.

Trial (needs this browser's Arm tick, as Run does) runs ``PageTrial`` off the GUI thread; the folder
shows the stage and a progress bar, the rendered estimation frame with the perceived rope over it,
the perceived f and ring pose beside the truth, then the arm executing (the page's rope follows its
TCP) and the outcome; below, the last trials with their failed stage and reason. STOP (always on
the page) stops the arm mid-trial, which then ends as an execution failure. ``refresh()`` (called
by the viewer a few times a second) writes the trial's state into the controls.
"""

from __future__ import annotations

import numpy as np

from workbench.app.trial import PageTrial, PageTrialView

NO_FRAME = np.full((2, 2, 3), 235, dtype=np.uint8)


class TrialPanel:
    def __init__(self, server, trial: PageTrial, controller, robot_panel):
        self._trial = trial
        self._controller = controller
        self._robot_panel = robot_panel
        self._shown_frame = None
        gui = server.gui
        with robot_panel.folder, gui.add_folder("Trial"):
            self.button = gui.add_button(
                "Trial",
                color="orange",
                hint="one trial of `dlo trial` on this rope preset and ring: the camera frame perceived, the "
                "policy's primitive planned and executed by the arm (needs Arm ticked in this browser), "
                "the rope judged",
            )
            self.button.on_click(lambda event: self.start(event.client_id))
            self.progress = gui.add_progress_bar(0.0)
            self.stage = gui.add_markdown("no trial yet")
            self.picture = gui.add_image(
                NO_FRAME, label="estimation frame (green: perceived rope, red: ring axis)", format="jpeg", visible=False
            )
            self.perceived = gui.add_markdown("")
            self.outcome = gui.add_markdown("")
            self.history = gui.add_markdown("")

    def start(self, client_id: int | None = None) -> bool:
        if self._robot_panel.refused("Trial"):
            return False
        s = self._controller.state
        started = self._trial.start(s.preset, s.ring, client_id)
        self._robot_panel.refresh()  # the Arm tick clears at once, refused or not
        self.refresh()
        return started

    @staticmethod
    def _set(handle, attr, value) -> None:
        if getattr(handle, attr) != value:
            setattr(handle, attr, value)

    def refresh(self) -> None:
        trial = self._trial
        view = trial.view
        self._set(self.button, "disabled", trial.running)
        if view is None:
            return
        self._set(self.progress, "value", round(100.0 * trial.execution_progress(), 1))
        self._set(
            self.stage,
            "content",
            f"**trial {view.number}**: {view.dlo.replace('_', ' ')}, "
            f"θ {view.angle_deg:.0f}° · {view.outcome() if view.finished else 'stage: ' + view.stage + '...'}",
        )
        frame = view.frame_rgb
        if frame is not None and frame is not self._shown_frame:
            self._shown_frame = frame
            self.picture.image = frame
            self._set(self.picture, "visible", True)
        self._set(self.perceived, "content", perceived_text(view))
        self._set(
            self.outcome,
            "content",
            f"**{'inserted' if view.success else 'failed'}**: {view.outcome()} ({view.seconds:.1f} s)"
            if view.finished
            else "",
        )
        self._set(self.history, "content", history_table(list(trial.trials)))


def perceived_text(view: PageTrialView) -> str:
    """The perceived f and ring pose beside the truth (cm, degrees)."""
    p = view.perceived
    if not p:
        return ""
    c, tc = p["ring_centre_m"], p["true_ring_centre_m"]
    truth_f = "" if view.true_f_per_m is None else f" (truth: label {view.true_f_per_m:.1f} 1/m)"
    return (
        f"perceived f **{p['flexibility_per_m']:.1f} 1/m**{truth_f}  \n"
        f"ring perceived x {_one(100 * c[0])} z {_one(100 * c[2])} cm, θ {_one(p['ring_angle_deg'])}° "
        f"(truth: x {_one(100 * tc[0])} z {_one(100 * tc[2])} cm, θ {_one(p['true_ring_angle_deg'])}°)"
    )


def _one(value: float) -> str:
    """One decimal, without a "-0.0" for a value that rounds to zero."""
    return f"{value:.1f}" if round(value, 1) != 0 else "0.0"


def history_table(trials: list[PageTrialView]) -> str:
    """The last trials, the latest first: rope, angle, outcome or failed stage with its reason."""
    if not trials:
        return ""
    rows = ["| # | rope | θ | outcome |", "|---|---|---|---|"]
    for t in trials:
        what = (
            f"inserted ({t.avg_distance_cm:.1f} cm)"
            if t.success
            else f"**{t.failed_stage}**: {t.reason}".replace("|", "/")
        )
        rows.append(f"| {t.number} | {t.dlo.replace('_', ' ')} | {t.angle_deg:.0f}° | {what} |")
    return "\n".join(rows)
