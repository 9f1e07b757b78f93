"""The Flexibility folder: the GNN's estimate and eq. (2)'s value of the current material, and a
live plot of both over time (viser's uPlot element). Reads a ``FlexibilityMonitor``; without an
estimator the folder shows why and nothing else in it is active."""

from __future__ import annotations

import time

import numpy as np

from workbench.app.flexibility import Estimate, FlexibilityMonitor
from workbench.app.plots import axes

PLOT_HEIGHT_PX = 190
"""With the axes' labels (``plots.axes``) the plot area keeps about the 150 px it had."""
GNN_STROKE = "#1a9e3c"
ANALYTIC_STROKE = "#d9730d"


class FlexibilityPanel:
    def __init__(self, server, monitor: FlexibilityMonitor):
        import viser.uplot as uplot

        self._monitor = monitor
        gui = server.gui
        self.shown: Estimate | None = None
        """The estimate on display, and ``shown_s`` when it was written into the readout."""
        self.shown_s = 0.0
        self._plotted = 0
        with gui.add_folder("Flexibility"):
            self.readout = gui.add_markdown("estimating...")
            self.detail = gui.add_markdown("")
            empty = np.zeros(0)
            self.plot = gui.add_uplot(
                (empty, empty, empty),
                (
                    uplot.Series(label="t [s]"),
                    uplot.Series(label="GNN f [1/m]", stroke=GNN_STROKE, width=2),
                    uplot.Series(label="eq. (2) f [1/m]", stroke=ANALYTIC_STROKE, width=1, dash=(4, 4)),
                ),
                scales={"x": uplot.Scale(time=False)},
                axes=axes("t [s]", "f [1/m]"),
                height=PLOT_HEIGHT_PX,
                title="flexibility estimate over time",
            )
        if not monitor.available:
            self.readout.content = f"**Flexibility unavailable** (panel disabled): {monitor.error}"
            self.plot.visible = False
        else:
            monitor.on_estimate(self._show)

    @property
    def enabled(self) -> bool:
        return self._monitor.available

    def _show(self, estimate: Estimate) -> None:
        m = estimate.material
        self.readout.content = (
            f"**GNN estimate f = {estimate.gnn_per_m:.2f} 1/m** · eq. (2) f = {estimate.analytic_per_m:.2f} 1/m"
        )
        self.detail.content = (
            f"EI {m.bend_stiffness_nm2:.2g} N m², ρ {1000 * m.linear_density_kg_per_m:.3g} g/m; "
            f"hanging from the estimation grasp (particle 10, clamp horizontal); "
            f"computed in {1000 * estimate.latency_s:.0f} ms"
        )
        self.shown, self.shown_s = estimate, time.perf_counter()

    def refresh(self) -> None:
        """Extend the plot with a sample of the current estimate (called a few times a second)."""
        monitor = self._monitor
        if not monitor.available:
            return
        if monitor.failure is not None:
            self.readout.content = f"**no estimate** for this material: {monitor.failure}"
            m = monitor.failed_material
            if m is not None:  # not the last estimated material's numbers
                self.detail.content = (
                    f"EI {m.bend_stiffness_nm2:.2g} N m², ρ {1000 * m.linear_density_kg_per_m:.3g} g/m; no estimate"
                )
        monitor.sample()
        history = np.array(monitor.history, dtype=float).reshape(-1, 3)
        if len(history) >= 2:
            self.plot.data = (history[:, 0], history[:, 1], history[:, 2])
