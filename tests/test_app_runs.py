"""Issue 17 items 7, 8, 9, 12 and 13 in headless Chromium, on one workbench with its sim bridge:
the idle arm holds the rope at the clamp; a Preview is recorded, saved under the runs folder with
viser's scene recording and an offline page, listed and replayed; a ring-angle sweep runs off the
GUI thread with the sliders live and draws its plot; the Camera folder shows the frame with the
perceived rope and markers over it, the ring's paper theta, and takes an uploaded image (a bad one
is refused in words); the plots' axis labels are not clipped.

Screenshots are kept in /tmp as the tests' artifacts (the README's come from them)."""

from __future__ import annotations

import math
import pathlib

import numpy as np
import pytest
from browser import free_port, screenshot_pixels, slider, wait_for_scene, wait_until, workbench_page
from test_app_models import untrained_policy

from workbench.app import WorkbenchViewer
from workbench.app.camera import DEFAULT_FRAMES_DIR
from workbench.app.robot import BridgeOptions, bridge_pose

pytestmark = [pytest.mark.browser, pytest.mark.slow]

REPLAY_SCREENSHOT_PATH = "/tmp/runs_replay.png"
OFFLINE_SCREENSHOT_PATH = "/tmp/runs_offline.png"
SWEEP_SCREENSHOT_PATH = "/tmp/runs_sweep.png"
CAMERA_SCREENSHOT_PATH = "/tmp/runs_camera.png"
FLEX_PLOT_SCREENSHOT_PATH = "/tmp/runs_flex_plot.png"


@pytest.fixture(scope="module")
def viewer(tmp_path_factory):
    policy = untrained_policy(tmp_path_factory.mktemp("policy") / "untrained_sac.zip")
    v = WorkbenchViewer(
        port=free_port(),
        robot=BridgeOptions(speed_scale=1.0),
        policy_path=policy,
        runs_dir=tmp_path_factory.mktemp("runs"),
        upload_dir=tmp_path_factory.mktemp("uploads"),
    ).start()
    yield v
    v.stop()


@pytest.fixture(scope="module")
def page(viewer):
    with workbench_page(viewer, "Runs", robot_connected=True) as page:
        yield page


def open_folder(page, name: str, probe: str) -> None:
    """Expand a folder that starts collapsed (Sweep, Runs) until ``probe`` (a text in it) shows."""
    inside = page.get_by_text(probe, exact=False).first
    for _ in range(3):
        if inside.is_visible():
            return
        page.get_by_text(name, exact=True).first.click()
        page.wait_for_timeout(700)
    assert inside.is_visible(), f"the {name} folder did not open"


def tcp_in_sim(viewer) -> np.ndarray:
    """Where the drawn arm's TCP is, in the simulator frame [m]."""
    holder = viewer.holder
    base_tcp = holder.kin.fk(viewer.arm.configuration[:7])
    return (np.linalg.inv(viewer.robot.T_base_sim) @ np.append(base_tcp.translation, 1.0))[:3]


def test_the_idle_arm_holds_the_rope_at_the_clamp_and_follows_the_gripper_slider(page, viewer):
    assert wait_until(lambda: viewer.holding, timeout_s=10)
    s = viewer.controller.snapshot()
    assert np.linalg.norm(tcp_in_sim(viewer) - s.gripper_pose[:3]) < 0.002  # the hand is at the clamp...
    assert np.linalg.norm(s.positions_m[s.grasp_index] - s.gripper_pose[:3]) < 0.005  # ...which holds the rope
    assert not viewer.scene.clamp_visible  # no second, floating gripper
    assert viewer.holder.kin.within_limits(viewer.arm.configuration[:7])
    pitch = bridge_pose(s.gripper_pose)[3]
    R = viewer.robot.T_base_sim[:3, :3].T @ viewer.holder.kin.fk(viewer.arm.configuration[:7]).rotation
    assert math.isclose(math.atan2(-R[2, 0], R[0, 0]), pitch, abs_tol=1e-2)  # and turned as the clamp
    z0 = viewer.state.gripper_target[2]
    thumb = slider(page, 5, 80)  # gripper height [cm]
    thumb.focus()
    for _ in range(6):
        thumb.press("ArrowLeft")
    assert wait_until(lambda: viewer.state.gripper_target[2] < z0 - 0.02)
    assert wait_until(lambda: abs(tcp_in_sim(viewer)[2] - viewer.state.gripper_target[2]) < 0.002, timeout_s=10)
    assert viewer.holding and not viewer.scene.clamp_visible


def test_a_preview_is_recorded_saved_listed_and_replayed_and_plays_offline(page, viewer):
    assert wait_until(lambda: viewer.flexibility.latest is not None, timeout_s=30)
    page.get_by_role("button", name="Suggest").click()
    assert wait_until(lambda: viewer.policy_panel.suggestion is not None, timeout_s=10), viewer.state.notice
    page.get_by_role("button", name="Preflight", exact=True).click()
    assert wait_until(lambda: viewer.policy_panel.preflight_result is not None, timeout_s=30)
    page.get_by_role("button", name="Preview").click()
    assert wait_until(lambda: len(viewer.saved_runs) == 1, timeout_s=30), viewer.state.notice
    stem = viewer.saved_runs[0]
    runs = viewer.runs_dir
    for suffix in (".npz", ".viser", ".html"):
        assert (runs / f"{stem}{suffix}").stat().st_size > 1000, suffix
    from workbench.app.runs import read_run

    run = read_run(runs / f"{stem}.npz")
    meta = run.meta
    assert meta["kind"] == "preview" and meta["verdict"].startswith("preview: ")
    assert meta["primitive"]["grasp_index"] == viewer.policy_panel.suggestion.grasp_index
    assert len(meta["preflight"]["per_scene"]["success"]) == meta["preflight"]["scenes"]
    assert meta["scene"]["ring"]["angle_deg"] == pytest.approx(math.degrees(viewer.state.ring.angle_rad))
    assert run.frames > 60 and run.arm_q.shape == (run.frames, 7)
    path = viewer.policy_panel.suggestion.trajectory
    gap = np.abs(run.gripper[:40, None, :] - path[None, :, :]).max(axis=-1).min(axis=1)
    assert gap.max() < 1e-4  # the recorded gripper is the primitive's, frame by frame

    open_folder(page, "Runs", "recorded Previews and robot runs")
    assert wait_until(lambda: viewer.runs_panel.choice.value == stem, timeout_s=10)
    assert wait_until(lambda: "the .html plays offline" in viewer.runs_panel.info.content, timeout_s=10)
    page.get_by_role("button", name="Replay", exact=True).click()
    assert wait_until(lambda: viewer.replaying, timeout_s=5), viewer.state.notice
    live_frame = viewer.state.frame
    page.wait_for_timeout(1500)
    assert viewer.state.frame - live_frame < 5  # the live simulation waits while the run plays
    screenshot_pixels(page, path=REPLAY_SCREENSHOT_PATH)
    assert wait_until(lambda: not viewer.replaying, timeout_s=30)
    assert "ended" in viewer.state.notice

    offline = page.context.new_page()  # the .html: viser's client with the recording inside, no server
    try:
        offline.goto((runs / f"{stem}.html").as_uri())
        wait_for_scene(offline, timeout_s=60)
        offline.wait_for_timeout(1500)
        screenshot_pixels(offline, path=OFFLINE_SCREENSHOT_PATH)
    finally:
        offline.close()

    (runs / "corrupt.npz").write_bytes(b"PK\x03\x04 not a run")
    page.get_by_role("button", name="Refresh list").click()
    viewer.runs_panel.choice.value = "corrupt"
    page.get_by_role("button", name="Replay", exact=True).click()
    page.get_by_text("cannot replay", exact=False).first.wait_for(timeout=10_000)
    assert "corrupt.npz is not a readable run file" in viewer.runs_panel.info.content
    assert not viewer.replaying and viewer.loop.running and viewer.loop.error is None


def test_a_ring_angle_sweep_runs_off_the_gui_thread_shows_progress_and_keeps_sliders_live(page, viewer):
    # The longest sweep the panel allows (28 angles x 64 scenes, seconds even on a fast machine): a
    # short one could end before the slider's round trip, and the test would prove nothing.
    panel = viewer.sweep_panel
    open_folder(page, "Sweep", "scenes per angle")
    panel.angles.value, panel.scenes.value = 28, 64
    page.get_by_role("button", name="Sweep ring angle").click()
    assert wait_until(lambda: panel.running, timeout_s=5), viewer.state.notice
    before = round(math.degrees(viewer.state.ring.angle_rad))
    thumb = slider(page, 0, 135)
    thumb.focus()
    thumb.press("ArrowRight" if before < 130 else "ArrowLeft")
    seen = {}  # the sweep's state at the moment the slider's change reached the simulation

    def answered() -> bool:
        seen.update(running=panel.running, points=len(panel.points))
        return round(math.degrees(viewer.state.ring.angle_rad)) != before

    assert wait_until(answered, timeout_s=3)
    assert seen["running"] and seen["points"] < 28, (seen, panel.info.content)  # answered mid-sweep
    assert wait_until(lambda: not panel.running, timeout_s=180), panel.info.content
    assert panel.progress.value == 100.0 and "sweep done" in panel.info.content
    x, y = panel.plot.data
    assert np.allclose(x, np.linspace(0, 135, 28)) and np.all((0 <= y) & (y <= 100))
    plot = page.locator(".uplot").filter(has_text="success against ring angle")
    plot.scroll_into_view_if_needed()
    page.wait_for_timeout(800)
    plot.screenshot(path=SWEEP_SCREENSHOT_PATH)


def axis_labels_fit(path: str) -> bool:
    """No dark (text) pixel in the six leftmost columns of a plot's screenshot (its frame and
    margin): tick labels that spill over the plot's left edge are cut there (the old Flexibility
    plot's "18.475" was dark from the third column on)."""
    from PIL import Image

    px = np.asarray(Image.open(path).convert("L"), dtype=float)
    return bool(px[:, :6].min() > 150)


def test_the_plots_axis_labels_are_not_clipped(page, viewer):
    plot = page.locator(".uplot").filter(has_text="flexibility estimate over time")
    plot.scroll_into_view_if_needed()
    assert wait_until(lambda: len(viewer.flexibility.history) >= 3, timeout_s=20)
    page.wait_for_timeout(1500)
    plot.screenshot(path=FLEX_PLOT_SCREENSHOT_PATH)
    assert axis_labels_fit(FLEX_PLOT_SCREENSHOT_PATH)
    assert [a["label"] for a in viewer.flex_panel.plot.axes] == ["t [s]", "f [1/m]"]
    assert axis_labels_fit(SWEEP_SCREENSHOT_PATH)


def test_the_camera_shows_the_frame_with_its_overlay_the_paper_theta_and_takes_uploads(page, viewer, tmp_path):
    panel = viewer.camera_panel
    page.get_by_role("button", name="Load", exact=True).click()
    page.get_by_text("image f =", exact=False).first.wait_for(timeout=30_000)
    assert wait_until(lambda: panel.picture.visible, timeout_s=10)
    # frame_000's ring: markers give 173.1 degrees, the same ring as theta = -6.9 degrees
    assert "θ = -6.9°" in panel.ring.content and "173.1" not in panel.ring.content
    image = page.get_by_text("cyan: perceived rope", exact=False).first
    image.scroll_into_view_if_needed()
    page.wait_for_timeout(800)
    screenshot_pixels(page, path=CAMERA_SCREENSHOT_PATH)
    overlay = panel.picture.image
    assert overlay.shape[1] <= 480 and overlay.shape[2] == 3
    cyan = np.all(np.abs(overlay.astype(int) - (20, 185, 200)) < 40, axis=-1).sum()
    assert cyan > 200, f"only {cyan} cyan (perceived rope) pixels over the frame"

    bad = tmp_path / "not_an_image.png"
    bad.write_bytes(b"this is text, not a PNG")
    with page.expect_file_chooser(timeout=15_000) as chooser:
        page.get_by_role("button", name="Upload image").click()
    chooser.value.set_files(str(bad))
    page.get_by_text("upload refused", exact=False).first.wait_for(timeout=15_000)
    assert "does not decode as an image" in panel.result.content and not panel.picture.visible
    assert viewer.loop.running and viewer.loop.error is None

    with page.expect_file_chooser(timeout=15_000) as chooser:
        page.get_by_role("button", name="Upload image").click()
    chooser.value.set_files(str(DEFAULT_FRAMES_DIR / "frame_002.jpg"))
    assert wait_until(
        lambda: (
            viewer.camera.latest is not None
            and viewer.camera.latest.ok
            and viewer.camera.latest.image.parent == pathlib.Path(viewer._upload_dir)
        ),
        timeout_s=30,
    )
    assert wait_until(lambda: panel.picture.visible and "θ = -40.3°" in panel.ring.content, timeout_s=10)
