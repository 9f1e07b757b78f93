"""The viewer page in headless Chromium: the scene renders the rope and ring, and keyboard moves of
the ring-angle and stiffness sliders reach the simulator."""

from __future__ import annotations

import math

import numpy as np
import pytest

from browser import colour_count, free_port, headless_page, screenshot_pixels, wait_for_scene, wait_until
from workbench.app import WorkbenchViewer
from workbench.app.scene import RING_COLOR, ROPE_COLOR

pytestmark = pytest.mark.browser

SCREENSHOT_PATH = "/tmp/viewer.png"


@pytest.fixture(scope="module")
def viewer():
    v = WorkbenchViewer(port=free_port()).start()
    yield v
    v.stop()


@pytest.fixture(scope="module")
def page(viewer):
    """One page for the module: SwiftShader's shader compile after connecting costs seconds."""
    with headless_page() as page:
        page.goto(viewer.url)
        page.get_by_text("Ring", exact=True).wait_for(timeout=30_000)
        yield page


def slider(page, minimum, maximum):
    """A viser slider's thumb (role=slider); its range tells which control it is."""
    thumb = page.locator(f'[role="slider"][aria-valuemin="{minimum:g}"][aria-valuemax="{maximum:g}"]')
    assert thumb.count() == 1, f"expected one slider over [{minimum}, {maximum}], found {thumb.count()}"
    return thumb


def test_page_renders_the_rope_and_the_ring(page, viewer):
    scene = wait_for_scene(page)
    page.wait_for_timeout(1500)  # let the first frames after the shader compile land
    screenshot_pixels(page, path=SCREENSHOT_PATH)  # the whole page, kept as the test's artifact
    scene = screenshot_pixels(page, scene_only=True)
    grey = scene.astype(float).mean(axis=-1)
    assert grey.std() > 10, "the canvas is (nearly) uniform"
    rope, ring = colour_count(scene, ROPE_COLOR), colour_count(scene, RING_COLOR)
    assert rope > 800, f"only {rope} rope-coloured pixels in the scene"
    assert ring > 2000, f"only {ring} ring-coloured pixels in the scene"
    assert viewer.loop.running and viewer.state.frame > 60


def test_keyboard_on_the_ring_angle_slider_turns_the_simulated_and_drawn_ring(page, viewer):
    thumb = slider(page, 0, 135)
    before_deg = math.degrees(viewer.state.ring.angle_rad)
    key = "ArrowRight" if before_deg < 130 else "ArrowLeft"
    thumb.focus()
    for _ in range(3):
        thumb.press(key)
    expected = before_deg + (3 if key == "ArrowRight" else -3)
    assert wait_until(lambda: abs(math.degrees(viewer.state.ring.angle_rad) - expected) < 1e-6), \
        f"ring angle stayed {math.degrees(viewer.state.ring.angle_rad):.1f} deg, expected {expected:.1f}"
    axis = viewer.controller.sim._host["ring_axis"][0]
    assert np.allclose(axis, viewer.state.ring.axis, atol=1e-6)  # the simulator collides with it
    assert wait_until(lambda: np.allclose(viewer.scene._ring.vertices, viewer.state.ring.mesh().vertices,
                                          atol=1e-6))  # and the scene draws the same ring


def test_keyboard_on_the_stiffness_slider_changes_the_simulated_material(page, viewer):
    thumb = slider(page, -7, -2)
    before_ei = viewer.state.material.bend_stiffness_nm2
    before_compliance = float(viewer.controller.sim._host["bend_compliance"][0])
    key = "ArrowLeft" if math.log10(before_ei) > -6.5 else "ArrowRight"
    thumb.focus()
    for _ in range(4):
        thumb.press(key)
    assert wait_until(lambda: abs(math.log10(viewer.state.material.bend_stiffness_nm2 / before_ei)) > 0.1), \
        "the simulated bending stiffness did not change"
    after_compliance = float(viewer.controller.sim._host["bend_compliance"][0])
    assert math.isclose(after_compliance, 0.012 / viewer.state.material.bend_stiffness_nm2, rel_tol=1e-5)
    assert after_compliance != before_compliance
    assert viewer.state.resets == 0


def test_missing_chromium_fails_with_the_install_command(monkeypatch):
    import browser

    monkeypatch.setattr(browser, "CHROMIUM_PATH", "/nonexistent/chromium")
    with pytest.raises(pytest.fail.Exception, match=r"apt-get install -y chromium"):
        browser.require_chromium()
