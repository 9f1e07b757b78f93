"""The Policy folder: Suggest (the policy's primitive drawn in the scene), Preview (played in the live
simulation) and Preflight (the same primitive on perturbed scenes, batched: the predicted success
rate). Without a loadable policy the folder says "policy missing: <reason>" and its buttons stay
disabled. Work that takes long (a preflight, ~1-2 s) runs on its own thread, buttons disabled.

The f a policy observes is the GNN's estimate of the simulated rope, unless another source was set
with ``use_flexibility`` (the Camera panel's "use image f for policy": f from a camera frame)."""

from __future__ import annotations

import dataclasses
import pathlib
import threading

from workbench.app import params
from workbench.app.controller import RopeController, hand_pitch_deg
from workbench.app.flexibility import FlexibilityMonitor
from workbench.app.policy import PolicyAdvisor, PreflightResult, Suggestion
from workbench.app.scene import SuggestionMarkers

GNN_SOURCE = "GNN estimate of the simulated rope"


@dataclasses.dataclass(frozen=True)
class FlexibilitySource:
    """Where Suggest takes f from instead of the GNN on the simulated rope."""

    label: str
    """What it is, for the page ("camera image frame_000.jpg")."""
    f_per_m: float | None
    """f [1/m], or None while the source has no value (Suggest then refuses, saying ``reason``)."""
    reason: str = ""


class PolicyPanel:
    def __init__(self, server, advisor: PolicyAdvisor, controller: RopeController,
                 monitor: FlexibilityMonitor, markers: SuggestionMarkers, on_suggest=None):
        self._advisor = advisor
        self._controller = controller
        self._monitor = monitor
        self._markers = markers
        self._on_suggest = on_suggest
        self._busy = threading.Lock()
        self.suggestion: Suggestion | None = None
        self.preflight_result: PreflightResult | None = None
        self.preview_outcome: str | None = None
        self.flexibility_source: FlexibilitySource | None = None
        """None: f is the GNN's estimate of the simulated rope."""
        self._suggested_with: FlexibilitySource | None = None
        self.stale = False
        """True once the scene changed away from the suggestion's (``refresh``)."""
        gui = server.gui
        with gui.add_folder("Policy"):
            self.status = gui.add_markdown("")
            self.suggest_button = gui.add_button("Suggest", hint="the policy's grasp and primitive for this scene")
            self.suggest_button.on_click(lambda _: self.suggest())
            self.suggestion_info = gui.add_markdown("no suggestion")
            self.preview_button = gui.add_button("Preview", hint="play the suggested primitive in the simulation")
            self.preview_button.on_click(lambda _: self.preview())
            self.preview_info = gui.add_markdown("")
            self.scenes = gui.add_number("preflight scenes", advisor.preflight_config.scenes, min=params.PREFLIGHT_SCENES.low,
                                         max=params.PREFLIGHT_SCENES.high, step=1,
                                         hint="perturbed scenes (ring pose noise, stiffness uncertainty)")
            self.preflight_button = gui.add_button("Preflight", color="green",
                                                   hint="run the suggestion on perturbed scenes, batched")
            self.preflight_button.on_click(lambda _: self.preflight_async())
            self.preflight_info = gui.add_markdown("")
        self._show_status()
        self._enable()

    def _show_status(self) -> None:
        advisor = self._advisor
        if not advisor.available:
            self.status.content = f"**{advisor.error}** (panel disabled)"
            return
        source = self.flexibility_source
        f = (f"observes the flexibility f ({GNN_SOURCE if source is None else source.label})"
             if advisor.observes_flexibility else "without f")
        self.status.content = f"policy `{pathlib.Path(advisor.path).name}` · {f} · {advisor.layout} layout"

    def use_flexibility(self, source: FlexibilitySource | None) -> None:
        """Take f from ``source`` from now on (None: the GNN's estimate of the simulated rope); a
        suggestion made with another f is replaced at the next Preview, Preflight or Plan."""
        self.flexibility_source = source
        self._show_status()

    @property
    def enabled(self) -> bool:
        return self._advisor.available

    def _enable(self, busy: bool = False) -> None:
        on = self._advisor.available and not busy
        self.suggest_button.disabled = not on
        self.scenes.disabled = not on
        self.preview_button.disabled = not on or self.suggestion is None
        self.preflight_button.disabled = not on or self.suggestion is None

    def _notify(self, text: str) -> None:
        self._controller.notify(text)

    def suggest(self) -> Suggestion | None:
        """The policy's primitive for the current ring and material (drawn in the scene)."""
        if not self._advisor.available:
            return None
        state = self._controller.state
        ring, material = state.ring, state.material
        source = self.flexibility_source
        f, why = self.policy_flexibility(material)
        if why:
            self._notify(f"refused: {why}")
            return None
        try:
            suggestion = self._advisor.suggest(ring, material, f)
        except ValueError as err:
            self._notify(f"refused: {err}")
            return None
        self.suggestion = suggestion
        self._suggested_with = source
        self.stale = False
        self.preflight_result = None
        self.preview_outcome = None
        self.preview_info.content = ""  # the last Preview played another suggestion
        self._markers.show(suggestion)
        s, e = suggestion.start_pose, suggestion.end_pose
        f_text = "" if f is None else f" · f = {f:.2f} 1/m ({'GNN' if source is None else source.label})"
        self.suggestion_info.content = (
            f"grasp particle **{suggestion.grasp_index}** (of {len(suggestion.rope_m)}){f_text}  \n"
            f"start x {100 * s[0]:.1f} z {100 * s[2]:.1f} cm, hand {hand_pitch_deg(s[3]):.0f}°  \n"
            f"end x {100 * e[0]:.1f} z {100 * e[2]:.1f} cm, hand {hand_pitch_deg(e[3]):.0f}° "
            "(rotation from the grasp from above)")
        self.preflight_info.content = ""
        self._enable()
        if self._on_suggest is not None:
            self._on_suggest(suggestion)
        return suggestion

    def policy_flexibility(self, material) -> tuple[float | None, str]:
        """(f the policy observes for ``material``, "") or (None, why there is none); (None, "")
        for a policy without the f input."""
        source = self.flexibility_source
        if not self._advisor.observes_flexibility:
            return None, ""
        if source is not None:
            if source.f_per_m is None:
                return None, (f"the policy is to use f from the {source.label}, which has none "
                              f"({source.reason}); untick \"use image f for policy\" in Camera or load a frame")
            return source.f_per_m, ""
        self._monitor.request(material)
        estimate = self._monitor.estimate_for(material)
        if estimate is None:
            return None, ("the policy observes the flexibility f, but there is no GNN estimate "
                          f"({self._monitor.error or self._monitor.failure or 'still computing'})")
        return estimate.gnn_per_m, ""

    def _belongs(self, s: Suggestion) -> bool:
        """Whether ``s`` was made for the scene on display (ring, material and f source)."""
        state = self._controller.state
        return (s.ring == state.ring and s.material == state.material
                and not (self._advisor.observes_flexibility and self._suggested_with != self.flexibility_source))

    def _current(self) -> Suggestion | None:
        """The suggestion if it still belongs to the scene on display (and the f source); otherwise a new one."""
        s = self.suggestion
        if s is None or not self._belongs(s):
            s = self.suggest()
        return s

    def refresh(self) -> None:
        """Mark what was computed for an earlier scene as stale (called a few times a second): the
        suggestion's text says so, its markers, Preview line and Preflight result go."""
        s = self.suggestion
        stale = s is not None and not self._belongs(s)
        if stale == self.stale:
            return
        self.stale = stale
        if stale:
            self._markers.show(None)
            self.suggestion_info.content = ("**stale**: made for an earlier scene (the ring, the rope or "
                                            "f changed since); press Suggest")
            self.preview_info.content = ""
            self.preview_outcome = None
            self.preflight_info.content = ""
            self.preflight_result = None

    def planned_suggestion(self) -> Suggestion | None:
        """What the Robot panel's Plan sends: None until Suggest was pressed once; then the suggestion
        for the current scene (made anew if the ring, material or f source changed since)."""
        if self.suggestion is None or not self._advisor.available:
            return None
        return self._current()

    def preview(self) -> bool:
        s = self._current()
        if s is None:
            return False
        self.preview_outcome = None
        self.preview_info.content = "preview playing..."
        return self._controller.play_preview(s.trajectory, s.grasp_index, s.rope_m, on_done=self._preview_done)

    def _preview_done(self, outcome: str) -> None:
        self.preview_outcome = outcome
        self.preview_info.content = outcome

    def preflight_async(self) -> None:
        threading.Thread(target=self.preflight, name="workbench-preflight", daemon=True).start()

    def preflight(self) -> PreflightResult | None:
        """Run the preflight now (blocking); the folder shows the result."""
        if not self._busy.acquire(blocking=False):
            return None
        try:
            s = self._current()
            if s is None:
                return None
            scenes = self._controller.accept(params.PREFLIGHT_SCENES, self.scenes.value)
            if scenes is None:
                scenes = self._advisor.preflight_config.scenes
            scenes = int(scenes)
            self.scenes.value = scenes
            self._enable(busy=True)
            self.preflight_info.content = f"preflight: {scenes} rollouts running..."
            config = dataclasses.replace(self._advisor.preflight_config, scenes=scenes)
            try:
                r = self._advisor.preflight(s, config)
            except Exception as err:  # a perturbed scene the simulator refuses: say so, stay usable
                self.preflight_info.content = f"preflight failed: {type(err).__name__}: {err}"
                return None
            self.preflight_result = r
            self.preflight_info.content = (
                f"**predicted success {100 * r.success_rate:.0f} %** ({round(r.success_rate * r.scenes)}/{r.scenes})"
                f", mean distance {r.mean_distance_cm:.1f} cm, nominal scene "
                f"{'inserted' if r.nominal_success else 'not inserted'}"
                f"{f', {r.diverged} diverged' if r.diverged else ''} · {r.wall_s:.2f} s")
            return r
        finally:
            self._enable()
            self._busy.release()
