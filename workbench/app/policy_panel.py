"""The Policy folder: Suggest (the policy's primitive drawn in the scene), Preview (played in the live
simulation) and Preflight (the same primitive on perturbed scenes, batched: the predicted success
rate). Without a loadable policy the folder says "policy missing: <reason>" and its buttons stay
disabled. Work that takes long (a preflight, ~1-2 s) runs on its own thread (``worker.Job``),
buttons disabled.

Suggest offers two methods (``method``): the policy alone (its deterministic action), or the policy
and the twin search (``PolicyAdvisor.search``, issue 16), which runs on its own thread with a
progress bar and Cancel while the sliders stay live, then shows every candidate's success rate over
its twins (a histogram), the chosen grasp and poses (the scene's markers) and the predicted success
with its 95 % interval; Preflight, Preview and Plan / Run on robot then use the chosen primitive.

The f a policy observes is the GNN's estimate of the simulated rope, unless another source was set
with ``use_flexibility`` (the Camera panel's "use image f for policy": f from a camera frame)."""

from __future__ import annotations

import dataclasses
import pathlib
import threading

import numpy as np

from sim.materials import RopeMaterial
from sim.ring import Ring
from workbench.app import params
from workbench.app.controller import RopeController, hand_pitch_deg
from workbench.app.flexibility import FlexibilityMonitor
from workbench.app.plots import axes
from workbench.app.policy import PolicyAdvisor, PreflightResult, Suggestion
from workbench.app.scene import SuggestionMarkers
from workbench.app.worker import Job, failure_text

GNN_SOURCE = "GNN estimate of the simulated rope"
POLICY_METHOD = "policy"
SEARCH_METHOD = "policy + twin search"
SEARCH_BUDGET_S = 60.0
"""Wall-time budget of one twin search [s] (stages that would not fit are skipped)."""
HISTOGRAM_BIN_PCT = 10.0


@dataclasses.dataclass(frozen=True)
class FlexibilitySource:
    """Where Suggest takes f from instead of the GNN on the simulated rope."""

    label: str
    """What it is, for the page ("camera image frame_000.jpg")."""
    f_per_m: float | None
    """f [1/m], or None while the source has no value (Suggest then refuses, saying ``reason``)."""
    reason: str = ""


@dataclasses.dataclass(frozen=True)
class SceneInputs:
    """What a suggestion is made from (``PolicyPanel.scene_inputs``): the scene on display and the f
    the policy observes there, read once, so a thread works on the scene as it was when pressed."""

    ring: Ring
    material: RopeMaterial
    preset: str
    f_per_m: float | None
    """The f the policy observes (None for a policy without the f input)."""
    source: FlexibilitySource | None
    """Where f came from (None: the GNN's estimate of the simulated rope)."""


class PolicyPanel:
    def __init__(
        self,
        server,
        advisor: PolicyAdvisor,
        controller: RopeController,
        monitor: FlexibilityMonitor,
        markers: SuggestionMarkers,
        on_suggest=None,
    ):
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
        self.twin_preflight_result: dict | None = None
        """The last Preflight of a searched primitive over the search's own twins (``TwinSearch.preflight``)."""
        self.decision = None
        """The twin search's ``models.twin_search.Decision`` behind the suggestion (None: the policy's)."""
        self._search_job = Job("workbench-twin-search")
        self._cancel = threading.Event()
        self._preflight_job = Job("workbench-preflight")
        import viser.uplot as uplot

        gui = server.gui
        with gui.add_folder("Policy"):
            self.status = gui.add_markdown("")
            self.method = gui.add_dropdown(
                "Suggest with",
                (POLICY_METHOD, SEARCH_METHOD),
                initial_value=POLICY_METHOD,
                hint="the policy's action alone, or searched in simulated twins of the scene (perturbed ring pose "
                "and material) around and beyond it, keeping only primitives the arm can plan",
            )
            self.suggest_button = gui.add_button("Suggest", hint="the policy's grasp and primitive for this scene")
            self.suggest_button.on_click(lambda _: self.suggest_clicked())
            self.search_progress = gui.add_progress_bar(0.0, visible=False)
            self.cancel_button = gui.add_button(
                "Cancel search", visible=False, hint="stop the twin search; the suggestion stays as it was"
            )
            self.cancel_button.on_click(lambda _: self._cancel.set())
            self.search_info = gui.add_markdown("")
            empty = np.zeros(0)
            self.search_plot = gui.add_uplot(
                (empty, empty),
                (
                    uplot.Series(label="success [%]"),
                    uplot.Series(label="candidates", stroke="#2a6fdb", fill="rgba(42, 111, 219, 0.35)", width=1),
                ),
                scales={"x": uplot.Scale(time=False, range=(0.0, 100.0)), "y": uplot.Scale(range=(0.0, 1.0))},
                axes=axes("success over its twins [%]", "candidates"),
                height=160,
                title="searched candidates",
                visible=False,
            )
            self.suggestion_info = gui.add_markdown("no suggestion")
            self.preview_button = gui.add_button("Preview", hint="play the suggested primitive in the simulation")
            self.preview_button.on_click(lambda _: self.preview())
            self.preview_info = gui.add_markdown("")
            self.scenes = gui.add_number(
                "preflight scenes",
                advisor.preflight_config.scenes,
                min=params.PREFLIGHT_SCENES.low,
                max=params.PREFLIGHT_SCENES.high,
                step=1,
                hint="perturbed scenes (ring pose noise, stiffness uncertainty)",
            )
            self.preflight_button = gui.add_button(
                "Preflight", color="green", hint="run the suggestion on perturbed scenes, batched"
            )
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
        f = (
            f"observes the flexibility f ({GNN_SOURCE if source is None else source.label})"
            if advisor.observes_flexibility
            else "without f"
        )
        self.status.content = f"policy `{pathlib.Path(advisor.path).name}` · {f} · {advisor.layout} layout"

    def use_flexibility(self, source: FlexibilitySource | None) -> None:
        """Take f from ``source`` from now on (None: the GNN's estimate of the simulated rope); a
        suggestion made with another f is replaced at the next Preview, Preflight or Plan."""
        self.flexibility_source = source
        self._show_status()

    @property
    def enabled(self) -> bool:
        return self._advisor.available

    @property
    def searching(self) -> bool:
        """Whether the twin search runs (from Suggest until its result and controls are back)."""
        return self._search_job.running

    def _enable(self, busy: bool | None = None) -> None:
        """The controls on, unless the policy is missing or ``busy`` (a job of this folder runs;
        default: whether the twin search does)."""
        busy = self.searching if busy is None else busy
        on = self._advisor.available and not busy
        self.suggest_button.disabled = not on
        self.method.disabled = not on
        self.scenes.disabled = not on
        self.preview_button.disabled = not on or self.suggestion is None
        self.preflight_button.disabled = not on or self.suggestion is None

    def _notify(self, text: str) -> None:
        self._controller.notify(text)

    def suggest(self) -> Suggestion | None:
        """The policy's primitive for the current ring and material (drawn in the scene)."""
        if not self._advisor.available:
            return None
        inputs = self.scene_inputs("refused")
        if inputs is None:
            return None
        try:
            suggestion = self._advisor.suggest(inputs.ring, inputs.material, inputs.f_per_m)
        except ValueError as err:
            self._notify(f"refused: {err}")
            return None
        self.decision = None
        self.search_info.content = ""
        self.search_plot.visible = False
        return self._adopt(suggestion, inputs.source, inputs.f_per_m)

    def _adopt(self, suggestion: Suggestion, source, f) -> Suggestion:
        """Make ``suggestion`` the folder's: markers, text, a fresh Preview and Preflight."""
        self.suggestion = suggestion
        self._suggested_with = source
        self.stale = False
        self.preflight_result = self.twin_preflight_result = None
        self.preview_outcome = None
        self.preview_info.content = ""  # the last Preview played another suggestion
        self._markers.show(suggestion)
        s, e = suggestion.start_pose, suggestion.end_pose
        f_text = "" if f is None else f" · f = {f:.2f} 1/m ({'GNN' if source is None else source.label})"
        self.suggestion_info.content = (
            f"grasp particle **{suggestion.grasp_index}** (of {len(suggestion.rope_m)}){f_text}  \n"
            f"start x {100 * s[0]:.1f} z {100 * s[2]:.1f} cm, hand {hand_pitch_deg(s[3]):.0f}°  \n"
            f"end x {100 * e[0]:.1f} z {100 * e[2]:.1f} cm, hand {hand_pitch_deg(e[3]):.0f}° "
            "(rotation from the grasp from above)"
        )
        self.preflight_info.content = ""
        self._enable()
        if self._on_suggest is not None:
            self._on_suggest(suggestion)
        return suggestion

    def suggest_clicked(self) -> None:
        """Suggest with the chosen method: the policy's action now, or the twin search on a thread."""
        if self.method.value == SEARCH_METHOD:
            self.search_async()
        else:
            self.suggest()

    def search_async(self) -> bool:
        """Start the twin search for the current scene on its own thread; False, with a notice, if
        refused (a search runs, no f, a policy without f)."""
        if not self._advisor.available or self.searching:
            return False
        if not self._advisor.observes_flexibility:
            self._notify("twin search refused: it starts from a policy trained with f (Ours w/ f); this one takes no f")
            return False
        inputs = self.scene_inputs("twin search refused")
        if inputs is None:
            return False
        self._cancel.clear()
        self._enable(busy=True)
        self.search_progress.value = 0.0
        self.search_progress.visible = self.cancel_button.visible = True
        self.search_info.content = "twin search starting (building the twins and the arm's planner)..."
        return self._search_job.start(
            lambda: self._search_and_adopt(inputs), failed=self._search_failed, ended=self._search_ended
        )

    def wait_search(self, timeout_s: float = 120.0) -> bool:
        return self._search_job.wait(timeout_s)

    def _search_progressed(self, done: int, total: int, stage: str) -> None:
        self.search_progress.value = round(100.0 * min(done / max(total, 1), 1.0), 1)
        self.search_info.content = f"twin search: **{stage}**, {done}/{total} rollouts..."

    def _search_and_adopt(self, inputs: SceneInputs) -> None:
        """The twin search's thread: search, then show its candidates and adopt its choice."""
        suggestion, decision = self._advisor.search(
            inputs.ring,
            inputs.material,
            inputs.f_per_m,
            progress=self._search_progressed,
            cancelled=self._cancel.is_set,
            time_budget_s=SEARCH_BUDGET_S,
        )
        self._show_candidates(decision)
        if suggestion is None:
            self.search_info.content = (
                f"twin search: **no candidate the arm can plan** ({decision.plan_checks} asked of "
                f"the planner, {decision.plan_refusals} refused): nothing suggested"
            )
            return
        self._adopt(suggestion, inputs.source, inputs.f_per_m)
        self.decision = decision
        lo, hi = decision.predicted_interval
        chosen = (
            "the policy's own action"
            if decision.source == "policy"
            else "a searched candidate" + (" (from the library)" if decision.origin == "library" else "")
        )
        self.search_info.content = (
            f"twin search chose **{chosen}**: predicted success **{100 * decision.predicted_success:.0f} %** "
            f"(95 % interval {100 * lo:.0f}-{100 * hi:.0f} %, {decision.twins} twins) · "
            f"{len(decision.candidates)} candidates, {decision.rollouts} rollouts in {decision.seconds:.1f} s "
            f"({', '.join(decision.stages)})"
            + (
                f" · planner asked {decision.plan_checks}, refused {decision.plan_refusals}"
                if decision.plan_checks
                else ""
            )
        )

    def _search_failed(self, err: Exception) -> None:
        from models.twin_search import SearchCancelled

        if isinstance(err, SearchCancelled):
            self.search_info.content = "twin search **cancelled**: the suggestion is as it was"
        else:  # a scene the simulator refuses, a planner error: say so, stay usable
            self.search_info.content = f"twin search failed: {failure_text(err)}"

    def _search_ended(self) -> None:
        self.search_progress.visible = self.cancel_button.visible = False
        self._enable(busy=False)  # the search's last word: it counts as running until this returns

    def _show_candidates(self, decision) -> None:
        """The histogram of the candidates' success rates (bars drawn as a filled outline)."""
        rates = 100.0 * np.asarray(decision.candidate_success, dtype=float)
        edges = np.arange(0.0, 100.0 + HISTOGRAM_BIN_PCT, HISTOGRAM_BIN_PCT)
        counts, _ = np.histogram(rates, bins=edges)
        x, y = [], []
        for lo, hi, c in zip(edges[:-1], edges[1:], counts):
            x += [lo + 0.5, lo + 0.5, hi - 0.5, hi - 0.5]
            y += [0.0, float(c), float(c), 0.0]
        self.search_plot.data = (np.array(x), np.array(y))
        self.search_plot.scales = {
            "x": self.search_plot.scales["x"],
            "y": {"time": False, "range": (0.0, float(max(counts.max(), 1)) * 1.1)},
        }
        self.search_plot.visible = True

    def scene_inputs(self, refused: str) -> SceneInputs | None:
        """The inputs of a suggestion for the scene on display (Suggest, the twin search, the
        Sweep); None, with the notice "<refused>: <why>", when the policy observes f and there is none."""
        state = self._controller.state
        source = self.flexibility_source
        f, why = self._flexibility(state.material, source)
        if why:
            self._notify(f"{refused}: {why}")
            return None
        return SceneInputs(state.ring, state.material, state.preset, f, source)

    def _flexibility(self, material, source: FlexibilitySource | None) -> tuple[float | None, str]:
        """(f the policy observes for ``material`` from ``source``, "") or (None, why there is
        none); (None, "") for a policy without the f input."""
        if not self._advisor.observes_flexibility:
            return None, ""
        if source is not None:
            if source.f_per_m is None:
                return None, (
                    f"the policy is to use f from the {source.label}, which has none "
                    f'({source.reason}); untick "use image f for policy" in Camera or load a frame'
                )
            return source.f_per_m, ""
        self._monitor.request(material)
        estimate = self._monitor.estimate_for(material)
        if estimate is None:
            return None, (
                "the policy observes the flexibility f, but there is no GNN estimate "
                f"({self._monitor.error or self._monitor.failure or 'still computing'})"
            )
        return estimate.gnn_per_m, ""

    def _belongs(self, s: Suggestion) -> bool:
        """Whether ``s`` was made for the scene on display (ring, material and f source)."""
        state = self._controller.state
        return (
            s.ring == state.ring
            and s.material == state.material
            and not (self._advisor.observes_flexibility and self._suggested_with != self.flexibility_source)
        )

    def _current(self) -> Suggestion | None:
        """The suggestion if it still belongs to the scene on display (and the f source); otherwise a
        new one from the policy, or, with the twin search, None and a notice (a search takes a while)."""
        s = self.suggestion
        if s is None or not self._belongs(s):
            if self.method.value == SEARCH_METHOD:
                self._notify(
                    "the twin search's suggestion is missing or was made for an earlier scene: press Suggest"
                    + (" and wait for the search" if not self.searching else " once the search ended")
                )
                return None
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
            self.suggestion_info.content = (
                "**stale**: made for an earlier scene (the ring, the rope or f changed since); press Suggest"
            )
            self.preview_info.content = ""
            self.preview_outcome = None
            self.preflight_info.content = ""
            self.preflight_result = self.twin_preflight_result = None
            if self.decision is not None:
                self.search_info.content = "**stale**: the twin search was for an earlier scene; press Suggest"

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

    def preflight_async(self) -> bool:
        """Run ``preflight`` on the Preflight's thread; False (nothing started) while one runs."""
        return self._preflight_job.start(self.preflight, failed=self._preflight_failed)

    def _preflight_failed(self, err: Exception) -> None:
        self.preflight_info.content = f"preflight failed: {failure_text(err)}"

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
                self._preflight_failed(err)
                return None
            self.preflight_result = r
            self.preflight_info.content = (
                f"**predicted success {100 * r.success_rate:.0f} %** ({round(r.success_rate * r.scenes)}/{r.scenes})"
                f", mean distance {r.mean_distance_cm:.1f} cm, nominal scene "
                f"{'inserted' if r.nominal_success else 'not inserted'}"
                f"{f', {r.diverged} diverged' if r.diverged else ''} · {r.wall_s:.2f} s"
            )
            self.twin_preflight_result = None
            if self.decision is not None:  # a searched primitive: also over the search's own twins
                try:
                    t = self._advisor.twin_preflight(s, scenes)
                except Exception as err:
                    self.preflight_info.content += f"  \non the twin search's twins: failed ({failure_text(err)})"
                    return r
                self.twin_preflight_result = t
                lo, hi = t["interval"]
                self.preflight_info.content += (
                    f"  \non the twin search's twins: **{100 * t['success_rate']:.0f} %** (95 % interval "
                    f"{100 * lo:.0f}-{100 * hi:.0f} %, {t['twins']} fresh twins), mean distance "
                    f"{t['avg_distance_cm']:.1f} cm"
                )
            return r
        finally:
            self._enable()
            self._busy.release()
