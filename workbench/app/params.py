"""The ranges the GUI offers, in the units a person reads; the controller clamps to them.

The simulator accepts wider ranges (``sim.materials``, ``sim.ring``); these are the paper's
randomisation ranges (ring angle 0-135 degrees, inner radius 1-2.5 cm) and a table-top workspace.
"""

from __future__ import annotations

import dataclasses
import math


@dataclasses.dataclass(frozen=True)
class Range:
    """One GUI quantity: its label, unit, bounds and slider step."""

    label: str
    unit: str
    low: float
    high: float
    step: float

    def check(self, value) -> tuple[float | None, str | None]:
        """(accepted value, notice): non-numbers and NaN are refused (None), out-of-range values clamped."""
        try:
            v = float(value)
        except (TypeError, ValueError):
            return None, f"{self.label} {value!r} is not a number; nothing changed"
        if not math.isfinite(v):
            return None, f"{self.label} {value!r} is not finite; nothing changed"
        if v < self.low or v > self.high:
            clamped = min(max(v, self.low), self.high)
            return clamped, (
                f"{self.label} {v:g} {self.unit} is outside [{self.low:g}, {self.high:g}] "
                f"{self.unit}; clamped to {clamped:g} {self.unit}"
            )
        return v, None


RING_ANGLE_DEG = Range("ring angle", "deg", 0.0, 135.0, 1.0)
RING_INNER_RADIUS_CM = Range("ring inner radius", "cm", 1.0, 2.5, 0.1)
RING_X_CM = Range("ring x", "cm", -20.0, 40.0, 0.5)
RING_Z_CM = Range("ring z", "cm", 4.0, 60.0, 0.5)
"""Above 4 cm (the outer radius) a ring of any angle stays above the table."""
BEND_STIFFNESS_LOG10 = Range("bending stiffness", "log10 N m^2", -7.0, -2.0, 0.05)
"""Silk (1e-7 N m^2) to iron wire (1e-2 N m^2): five decades, hence a log slider."""
LINEAR_DENSITY_G_PER_M = Range("linear density", "g/m", 0.5, 50.0, 0.5)
GRIPPER_HEIGHT_CM = Range("gripper height", "cm", 5.0, 80.0, 0.5)
GRIPPER_PITCH_DEG = Range("gripper pitch", "deg", -90.0, 90.0, 1.0)
"""The hand's rotation from level (head towards the ring), as the task's actions q0, qT."""
PREFLIGHT_SCENES = Range("preflight scenes", "scenes", 1, 256, 1)
"""How many perturbed scenes a Preflight runs (64 by default)."""
