"""The page's uPlot axes: labelled, and wide enough for their tick labels.

uPlot reserves 50 px for a y axis by default, which clipped ticks such as "18.475" on the left of
the Flexibility plot (issue 17 item 13). ``axes`` gives both axes a label and the y axis the room
of ``Y_TICK_CHARS`` characters of its font plus the label's line.
"""

from __future__ import annotations

AXIS_FONT = "11px system-ui, sans-serif"
LABEL_FONT = "bold 11px system-ui, sans-serif"
Y_TICK_CHARS = 7
"""The longest y tick label the page's plots draw ("18.475", "100 %")."""
CHAR_PX = 7
LABEL_SIZE_PX = 16
"""The axis label's line [px]."""


def axes(x_label: str, y_label: str) -> tuple[dict, dict]:
    """uPlot axes (``viser.uplot.Axis`` dicts) for x along the bottom and y on the left."""
    x = {"label": x_label, "font": AXIS_FONT, "labelFont": LABEL_FONT, "labelSize": LABEL_SIZE_PX, "size": 36}
    y = {
        "label": y_label,
        "font": AXIS_FONT,
        "labelFont": LABEL_FONT,
        "labelSize": LABEL_SIZE_PX,
        "size": Y_TICK_CHARS * CHAR_PX + 8,
        "gap": 4,
    }
    return x, y
