"""Reusable headless-Chromium helpers for tests of the viser page (RECIPES.md, "Browser tests").

Drives the system Chromium (``apt-get install -y chromium``) through Playwright; never downloads a
browser. viser's websocket lives in a Web Worker, so tests assert on server-side state and on
screenshots, not on websocket traffic. Import the fixture explicitly:
``from browser import chromium_page`` (tests/ is on sys.path under pytest).
"""

from __future__ import annotations

import contextlib
import io
import os
import socket
import tempfile
import time

import numpy as np
import pytest

CHROMIUM_PATH = "/usr/bin/chromium"
CHROMIUM_FLAGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--enable-unsafe-swiftshader",  # WebGL through SwiftShader: the scene renders without a GPU
]
VIEWPORT = {"width": 1280, "height": 800}


def require_chromium() -> str:
    """The Chromium binary, or fail (not skip: CI must run these) saying how to install it."""
    if not os.access(CHROMIUM_PATH, os.X_OK):
        pytest.fail(
            f"{CHROMIUM_PATH} not found: browser tests need the system Chromium; "
            "run `apt-get install -y chromium` (CI installs it). Never `playwright install`."
        )
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        pytest.fail("the Python package playwright is missing: install the test extra, `pip install -e '.[test]'`")
    return CHROMIUM_PATH


def free_port() -> int:
    """A loopback TCP port nobody is listening on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def headless_page(viewport: dict = VIEWPORT):
    """A Playwright page in a fresh headless Chromium profile; closed on exit."""
    executable = require_chromium()
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory(prefix="chromium-profile-") as profile, sync_playwright() as p:
        # launch_persistent_context is Playwright's way of passing a fresh --user-data-dir.
        context = p.chromium.launch_persistent_context(
            profile, executable_path=executable, headless=True, args=CHROMIUM_FLAGS, viewport=viewport
        )
        try:
            yield context.new_page()
        finally:
            context.close()


@contextlib.contextmanager
def workbench_page(viewer, folder: str, viewport: dict = VIEWPORT, robot_connected: bool = False):
    """A headless page on ``viewer`` once ``folder``'s title is shown and the 3D scene is drawn
    (and, with ``robot_connected``, the bridge answers)."""
    with headless_page(viewport) as page:
        page.goto(viewer.url)
        page.get_by_text(folder, exact=True).first.wait_for(timeout=30_000)
        wait_for_scene(page)
        if robot_connected:
            assert wait_until(lambda: viewer.robot.connected, timeout_s=15), viewer.robot.status_line()
        yield page


@pytest.fixture
def chromium_page():
    """Function-scoped headless page; fails with install instructions if Chromium is missing."""
    with headless_page() as page:
        yield page


def screenshot_pixels(page, path: str | None = None, scene_only: bool = False) -> np.ndarray:
    """(H, W, 3) uint8 screenshot; ``scene_only`` hides every element but the canvases (GUI panel,
    notifications) for that one shot, so pixel statistics measure the 3D scene alone."""
    from PIL import Image

    style = None
    if scene_only:
        style = page.add_style_tag(
            content="body * { visibility: hidden !important; } canvas { visibility: visible !important; }"
        )
        page.wait_for_timeout(100)
    try:
        png = page.screenshot(path=path)
    finally:
        if style is not None:
            style.evaluate("node => node.remove()")
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def is_blank(pixels: np.ndarray) -> bool:
    """True for a uniform (or nearly uniform) image: a canvas that has not rendered yet."""
    grey = pixels.astype(float).mean(axis=-1)
    distinct = len(np.unique(pixels.reshape(-1, 3)[::7], axis=0))
    return grey.std() < 8.0 or distinct < 64


def colour_count(pixels: np.ndarray, rgb, tolerance: float = 0.25) -> int:
    """How many pixels have the hue of ``rgb``: the same chromaticity (r, g, b) / (r + g + b) within
    ``tolerance``, and enough saturation to tell it from white/grey under any shading."""
    p = pixels.astype(float)
    total = p.sum(axis=-1, keepdims=True) + 1e-6
    chroma = p / total
    target = np.asarray(rgb, float) / sum(rgb)
    saturated = p.max(axis=-1) - p.min(axis=-1) > 60
    return int(np.sum((np.abs(chroma - target).max(axis=-1) < tolerance * target.max()) & saturated))


def wait_for_scene(page, timeout_s: float = 60.0, poll_s: float = 1.0) -> np.ndarray:
    """Wait for the WebGL canvas and then for it to show something (SwiftShader compiles shaders for
    several seconds after connecting); returns the first non-blank scene-only screenshot."""
    page.wait_for_selector("canvas", state="attached", timeout=timeout_s * 1000)
    deadline = time.monotonic() + timeout_s
    while True:
        pixels = screenshot_pixels(page, scene_only=True)
        if not is_blank(pixels):
            return pixels
        if time.monotonic() > deadline:
            raise AssertionError(f"the 3D canvas stayed blank for {timeout_s:.0f} s")
        time.sleep(poll_s)


def wait_until(condition, timeout_s: float = 10.0, poll_s: float = 0.05) -> bool:
    """Poll ``condition()`` until true or timeout; returns its last value."""
    deadline = time.monotonic() + timeout_s
    while not (ok := condition()) and time.monotonic() < deadline:
        time.sleep(poll_s)
    return bool(ok)


def slider(page, minimum, maximum):
    """A viser slider's thumb (role=slider); its range tells which control it is."""
    thumb = page.locator(f'[role="slider"][aria-valuemin="{minimum:g}"][aria-valuemax="{maximum:g}"]')
    assert thumb.count() == 1, f"expected one slider over [{minimum}, {maximum}], found {thumb.count()}"
    return thumb
