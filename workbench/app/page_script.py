"""The page's own script (``page_script.js``): STOP on Escape and pinned in view, keys on a focused
control kept from the 3D camera (issue 17).

viser runs no custom scripts, but it renders a GUI HTML element's markup as it is, so the script
rides in the ``onerror`` of an image that cannot load; base64 keeps its quotes out of the markup.
"""

from __future__ import annotations

import base64
import pathlib

SCRIPT_PATH = pathlib.Path(__file__).with_name("page_script.js")


def add_page_script(gui) -> None:
    """Add the script to ``gui`` (a viser GuiApi); every browser that connects runs it once."""
    code = base64.b64encode(SCRIPT_PATH.read_bytes()).decode("ascii")
    gui.add_html(
        f'<img src="data:," alt="" style="display:none" onerror="new Function(atob(\'{code}\'))()">', order=-1000.0
    )
