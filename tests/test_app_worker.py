"""The page's background jobs without a browser or a policy: the Sweep, the twin search and the
Preflight in the Policy folder, and the Trial, each on a stand-in advisor (and robot link) whose
work can be held, made to fail or be cancelled. What they pin is what a person sees: a second
press while one runs is refused (the work starts once), the buttons are disabled while it runs and
enabled after, a failure is shown in words ("<kind> failed: ValueError: ...") and the page stays
usable, and the work runs off the thread that pressed the button (GUI callbacks own no physics)."""

from __future__ import annotations

import threading
import types

import numpy as np
import pytest
from browser import free_port, wait_until

from sim.materials import PRESETS
from sim.ring import Ring
from workbench.app.policy import PreflightConfig, PreflightResult, Suggestion, SweepPoint
from workbench.app.policy_panel import SEARCH_METHOD, FlexibilitySource, PolicyPanel
from workbench.app.sweep_panel import SweepPanel


@pytest.fixture(scope="module")
def server():
    import viser

    s = viser.ViserServer(port=free_port(), verbose=False)
    yield s
    s.stop()


class Controller:
    """The controller's face the panels use: the scene's state, notices, a checked number."""

    def __init__(self):
        self.state = types.SimpleNamespace(ring=Ring(), material=PRESETS["medium_nylon"], preset="medium_nylon")
        self.notices: list[str] = []

    def notify(self, text: str) -> None:
        self.notices.append(text)

    def accept(self, rng, value):
        return value


class Monitor:
    """A flexibility monitor with an estimate (or none) for every material."""

    error = failure = None

    def __init__(self, f_per_m: float | None = 12.0):
        self.f_per_m = f_per_m

    def request(self, material) -> None:
        pass

    def estimate_for(self, material):
        return None if self.f_per_m is None else types.SimpleNamespace(gnn_per_m=self.f_per_m)


class Markers:
    def show(self, suggestion) -> None:
        self.shown = suggestion


def suggestion(ring: Ring, material, f) -> Suggestion:
    pose = np.array([0.3, 0.0, 0.2, 0.0])
    return Suggestion(np.zeros(7), 5, pose, pose, np.tile(pose, (4, 1)), np.zeros((40, 3)), ring, material, f)


class Advisor:
    """A policy advisor whose long calls wait for ``gate`` and then do what ``outcome`` says
    (an exception instance is raised); each call's thread name is kept in ``threads``."""

    available, error, observes_flexibility = True, None, True
    path, layout = "stand_in.zip", "arm"
    preflight_config = PreflightConfig(scenes=4)

    def __init__(self):
        self.gate = threading.Event()
        self.outcome = None
        self.threads: dict[str, list[str]] = {}
        self.in_call = threading.Event()
        self.plannable = True

    def _enter(self, what: str):
        self.threads.setdefault(what, []).append(threading.current_thread().name)
        self.in_call.set()
        assert self.gate.wait(10), "the test never opened the gate"
        if isinstance(self.outcome, BaseException):
            raise self.outcome

    def suggest(self, ring, material, f):
        self.threads.setdefault("suggest", []).append(threading.current_thread().name)
        if isinstance(self.outcome, ValueError):
            raise self.outcome
        return suggestion(ring, material, f)

    def search(self, ring, material, f, progress=None, cancelled=None, time_budget_s=None):
        from models.twin_search import SearchCancelled

        self._enter("search")
        if cancelled is not None and cancelled():
            raise SearchCancelled()
        decision = types.SimpleNamespace(
            action=np.zeros(7),
            candidate_success=[0.5, 0.8],
            predicted_interval=(0.6, 0.9),
            predicted_success=0.8,
            source="search",
            origin="library",
            twins=16,
            candidates=[1, 2],
            rollouts=32,
            seconds=1.0,
            stages=["explore"],
            plan_checks=0,
            plan_refusals=0,
        )
        return (suggestion(ring, material, f) if self.plannable else None), decision

    def preflight(self, s, config=None):
        self._enter("preflight")
        return PreflightResult(0.5, 3.0, config.scenes, 0, 0.1, True)

    def sweep(self, ring, material, f, angles, scenes, on_point=None, should_stop=lambda: False):
        self._enter("sweep")
        for i, a in enumerate(angles):
            if should_stop():
                break
            on_point(i, SweepPoint(float(a), 0.5, 2.0, scenes))


# ---- the helper ---------------------------------------------------------------------------------


def test_a_job_runs_once_at_a_time_off_the_callers_thread_and_ends_after_its_last_word():
    from workbench.app.worker import Job

    job, gate, seen = Job("workbench-test"), threading.Event(), []

    def ended():
        seen.append(("ended", job.running))
        gate.wait(0.05)  # whoever sees running False sees what ended wrote

    assert job.start(lambda: seen.append(threading.current_thread().name) or gate.wait(10), seen.append, ended)
    assert wait_until(lambda: seen, 5) and job.running
    assert not job.start(lambda: seen.append("second"), seen.append)
    gate.set()
    assert job.wait(10) and not job.running
    assert seen == ["workbench-test", ("ended", True)]


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # failed_badly's, on purpose
def test_a_job_hands_its_exception_to_failed_and_can_start_again_even_if_failed_raises():
    from workbench.app.worker import Job, failure_text

    job, seen = Job("workbench-test"), []
    err = ValueError("the ring is inside the table")

    def boom():
        raise err

    assert job.start(boom, lambda e: seen.append(failure_text(e)), lambda: seen.append("ended"))
    assert job.wait(10) and seen == ["ValueError: the ring is inside the table", "ended"]

    def failed_badly(e):
        raise RuntimeError("the folder's own write failed")

    assert job.start(boom, failed_badly, lambda: seen.append("ended again"))
    assert job.wait(10) and seen[-1] == "ended again"  # the thread's excepthook prints the rest
    assert job.start(lambda: seen.append("third"), seen.append) and job.wait(10) and seen[-1] == "third"


def policy_panel(server, advisor=None, monitor=None):
    controller = Controller()
    panel = PolicyPanel(server, advisor or Advisor(), controller, monitor or Monitor(), Markers())
    return panel, controller


# ---- Sweep -------------------------------------------------------------------------------------


def sweep_panel(server, advisor):
    policy, controller = policy_panel(server, advisor)
    panel = SweepPanel(server, advisor, controller, policy)
    panel.angles.value = 3
    return panel, controller


def test_a_sweep_runs_off_the_callers_thread_refuses_a_second_start_and_reenables_its_buttons(server):
    advisor = Advisor()
    panel, _ = sweep_panel(server, advisor)
    assert panel.start()
    assert advisor.in_call.wait(5)
    assert panel.running and panel.button.disabled and not panel.stop_button.disabled
    assert not panel.start()  # a second press while it runs
    advisor.gate.set()
    assert panel.wait(10)
    assert advisor.threads["sweep"] == ["workbench-sweep"]
    assert "sweep done" in panel.info.content and len(panel.points) == 3 and panel.progress.value == 100.0
    assert not panel.running and not panel.button.disabled and panel.stop_button.disabled


def test_a_failed_sweep_says_why_in_the_folder_and_the_sweep_button_works_again(server):
    advisor = Advisor()
    advisor.outcome = ValueError("the ring is inside the table")
    advisor.gate.set()
    panel, _ = sweep_panel(server, advisor)
    assert panel.start() and panel.wait(10)
    assert panel.info.content == "sweep failed: ValueError: the ring is inside the table"
    assert not panel.running and not panel.button.disabled and panel.stop_button.disabled
    advisor.outcome = None
    assert panel.start() and panel.wait(10) and "sweep done" in panel.info.content


def test_stop_ends_a_sweep_and_says_stopped(server):
    advisor = Advisor()
    panel, _ = sweep_panel(server, advisor)
    assert panel.start() and advisor.in_call.wait(5)
    panel._stop.set()  # what Stop sweep's callback does
    advisor.gate.set()
    assert panel.wait(10)
    assert "sweep stopped" in panel.info.content and panel.points == []


def test_a_sweep_without_f_is_refused_with_a_notice(server):
    advisor = Advisor()
    policy, controller = policy_panel(server, advisor, Monitor(None))
    panel = SweepPanel(server, advisor, controller, policy)
    assert not panel.start()
    assert controller.notices[-1].startswith("sweep refused: the policy observes the flexibility f, but there is no")
    assert "sweep" not in advisor.threads and not panel.running and not panel.button.disabled


# ---- Policy: Suggest and the twin search --------------------------------------------------------


def test_suggest_without_f_or_refused_by_the_policy_says_so(server):
    panel, controller = policy_panel(server, monitor=Monitor(None))
    assert panel.suggest() is None
    assert controller.notices[-1].startswith("refused: the policy observes the flexibility f, but there is no GNN")
    panel, controller = policy_panel(server)
    panel._advisor.outcome = ValueError("no estimate")
    assert panel.suggest() is None and controller.notices[-1] == "refused: no estimate"


def test_suggest_takes_the_scene_and_the_chosen_f_source(server):
    panel, controller = policy_panel(server)
    s = panel.suggest()
    assert s.ring == controller.state.ring and s.material == controller.state.material
    assert s.flexibility_per_m == 12.0 and "(GNN)" in panel.suggestion_info.content
    source = FlexibilitySource("camera image frame_000.jpg", 20.0)
    panel.use_flexibility(source)
    s = panel.suggest()
    assert s.flexibility_per_m == 20.0 and panel._suggested_with is source
    panel.use_flexibility(FlexibilitySource("camera image frame_001.jpg", None, "no rope found"))
    assert panel.suggest() is None
    assert controller.notices[-1].startswith(
        "refused: the policy is to use f from the camera image frame_001.jpg, which has none (no rope found)"
    )


def test_a_twin_search_runs_off_the_callers_thread_refuses_a_second_start_and_adopts_its_choice(server):
    panel, _ = policy_panel(server)
    advisor = panel._advisor
    panel.method.value = SEARCH_METHOD
    panel.suggest_clicked()
    assert advisor.in_call.wait(5)
    assert panel.searching and panel.suggest_button.disabled and panel.method.disabled
    assert panel.search_progress.visible and panel.cancel_button.visible
    assert not panel.search_async()  # a second press while it runs
    advisor.gate.set()
    assert panel.wait_search(10)
    assert advisor.threads["search"] == ["workbench-twin-search"]
    assert panel.decision is not None and panel.suggestion is not None
    assert "twin search chose **a searched candidate (from the library)**" in panel.search_info.content
    assert panel.search_plot.visible
    assert not panel.searching and not panel.suggest_button.disabled and not panel.preflight_button.disabled
    assert not panel.search_progress.visible and not panel.cancel_button.visible


def test_a_twin_search_with_nothing_plannable_suggests_nothing_and_says_so(server):
    panel, _ = policy_panel(server)
    advisor = panel._advisor
    advisor.plannable = False
    advisor.gate.set()
    assert panel.search_async() and panel.wait_search(10)
    assert panel.search_info.content.startswith("twin search: **no candidate the arm can plan**")
    assert panel.suggestion is None and panel.search_plot.visible and not panel.suggest_button.disabled


def test_a_failure_while_showing_the_searchs_choice_is_shown_too_and_the_folder_stays_usable(server):
    panel, _ = policy_panel(server)
    panel._advisor.gate.set()

    def broken(s):
        raise RuntimeError("the scene refused a marker")

    panel._markers.show = broken
    assert panel.search_async() and panel.wait_search(10)
    assert panel.search_info.content == "twin search failed: RuntimeError: the scene refused a marker"
    assert not panel.searching and not panel.suggest_button.disabled and not panel.cancel_button.visible


def test_a_failed_twin_search_says_why_and_leaves_the_folder_usable(server):
    panel, _ = policy_panel(server)
    s = panel.suggest()
    advisor = panel._advisor
    advisor.outcome = RuntimeError("the planner died")
    advisor.gate.set()
    assert panel.search_async() and panel.wait_search(10)
    assert panel.search_info.content == "twin search failed: RuntimeError: the planner died"
    assert panel.suggestion is s and panel.decision is None
    assert not panel.searching and not panel.suggest_button.disabled and not panel.preview_button.disabled
    assert not panel.search_progress.visible and not panel.cancel_button.visible


def test_a_cancelled_twin_search_leaves_the_suggestion_as_it_was(server):
    panel, _ = policy_panel(server)
    s = panel.suggest()
    advisor = panel._advisor
    assert panel.search_async() and advisor.in_call.wait(5)
    panel._cancel.set()  # what Cancel search's callback does
    advisor.gate.set()
    assert panel.wait_search(10)
    assert panel.search_info.content == "twin search **cancelled**: the suggestion is as it was"
    assert panel.suggestion is s and not panel.searching and not panel.suggest_button.disabled


def test_a_twin_search_is_refused_without_f_or_for_a_policy_without_f(server):
    panel, controller = policy_panel(server, monitor=Monitor(None))
    assert not panel.search_async()
    assert controller.notices[-1].startswith("twin search refused: the policy observes the flexibility f, but")
    advisor = Advisor()
    advisor.observes_flexibility = False
    panel, controller = policy_panel(server, advisor)
    assert not panel.search_async()
    assert controller.notices[-1].startswith("twin search refused: it starts from a policy trained with f")
    assert "search" not in advisor.threads and not panel.searching


# ---- Policy: Preflight -------------------------------------------------------------------------


def test_a_preflight_runs_off_the_callers_thread_once_at_a_time(server):
    panel, _ = policy_panel(server)
    advisor = panel._advisor
    panel.suggest()
    panel.preflight_async()
    assert advisor.in_call.wait(5)
    assert panel.preflight_button.disabled and panel.suggest_button.disabled
    panel.preflight_async()  # a second press while it runs: nothing more runs
    advisor.gate.set()
    assert wait_until(lambda: panel.preflight_result is not None and not panel.preflight_button.disabled, 10)
    assert advisor.threads["preflight"] == ["workbench-preflight"]
    assert "predicted success 50 %" in panel.preflight_info.content and not panel.suggest_button.disabled


def test_a_failed_preflight_says_why_and_reenables_the_buttons(server):
    panel, _ = policy_panel(server)
    advisor = panel._advisor
    panel.suggest()
    advisor.outcome = ValueError("a perturbed ring left the range")
    advisor.gate.set()
    panel.preflight_async()
    assert wait_until(lambda: "failed" in panel.preflight_info.content and not panel.preflight_button.disabled, 10)
    assert panel.preflight_info.content == "preflight failed: ValueError: a perturbed ring left the range"
    assert panel.preflight_result is None and not panel.suggest_button.disabled


# ---- Trial ---------------------------------------------------------------------------------------


class Link:
    """The robot link's face a trial uses."""

    stops = 0

    def __init__(self):
        self.notices: list[str] = []
        self.results: list[str] = []

    def _notify(self, text: str) -> None:
        self.notices.append(text)

    def begin_trial(self, client_id=None) -> bool:
        return True

    def end_trial(self, result: str) -> None:
        self.results.append(result)


def page_trial(stages):
    from workbench.app.trial import PageTrial

    changes = []
    trial = PageTrial(Link(), types.SimpleNamespace(available=True, error=None), on_change=lambda: changes.append(1))
    trial._stages = stages
    return trial, changes


def test_a_trial_runs_off_the_callers_thread_and_a_second_start_is_refused_in_words(server):
    gate, threads = threading.Event(), []

    def stages(view, dlo, ring, stops):
        threads.append(threading.current_thread().name)
        assert gate.wait(10)
        view.success, view.avg_distance_cm = True, 1.5

    trial, changes = page_trial(stages)
    assert trial.start("thin_nylon", Ring())
    assert wait_until(lambda: threads, 5) and trial.running
    assert not trial.start("thin_nylon", Ring())
    assert trial._link.notices == ["Trial refused: a trial is already running"]
    gate.set()
    assert wait_until(lambda: not trial.running, 10)
    assert threads == ["workbench-trial"] and trial.count == 1
    last = trial.trials[0]  # listed by the time it is no longer running
    assert last.finished and last.success and trial._link.results == ["trial 1: inserted, average distance 1.5 cm"]
    assert changes


def test_a_trial_that_raises_is_a_failure_of_its_stage_named_in_words(server):
    from workbench.trial.run import TrialRefused

    def refused(view, dlo, ring, stops):
        view.stage = "policy"
        raise TrialRefused("plan", "the planner found no path")

    def broken(view, dlo, ring, stops):
        view.stage = "policy"
        raise KeyError("action")

    trial, _ = page_trial(refused)
    assert trial.start("thin_nylon", Ring()) and wait_until(lambda: not trial.running, 10)
    last = trial.trials[0]
    assert (last.failed_stage, last.reason, last.success) == ("plan", "the planner found no path", False)
    assert trial._link.results == ["trial 1: failed at plan: the planner found no path"]
    trial._stages = broken
    assert trial.start("thin_nylon", Ring()) and wait_until(lambda: not trial.running, 10)
    last = trial.trials[0]
    assert (last.failed_stage, last.reason) == ("policy", "KeyError: 'action'") and last.finished
    assert last.seconds >= 0 and len(trial.trials) == 2
