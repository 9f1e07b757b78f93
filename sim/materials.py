"""Rope materials in SI units, their validation, and the paper's seven real DLOs as presets.

A rope is a discretised Kirchhoff rod without twist: ``n`` particles on a chain with segment
rest length ``segment_length_m``. Bending energy per joint is ``EI / (2 l) |t_b - t_a|^2``
(t unit tangents), so the static shape depends on EI, the linear density and the geometry only.

Imports nothing from models/ or workbench/.
"""

from __future__ import annotations

import dataclasses
import math

# Bounds a physicist would still call a rope on a table top; outside them we refuse.
BEND_STIFFNESS_RANGE_NM2 = (1e-9, 1.0)
LINEAR_DENSITY_RANGE_KG_PER_M = (1e-5, 1.0)
SEGMENT_LENGTH_RANGE_M = (1e-3, 0.05)
ROPE_RADIUS_RANGE_M = (1e-4, 0.01)
PARTICLE_COUNT_RANGE = (3, 400)

SEGMENT_LENGTH_M = 0.012
"""The paper's rope: segments of 1.2 cm (its n = 40 particles span 0.468 m). The one place this
default is written; every other module imports it."""


@dataclasses.dataclass(frozen=True)
class RopeMaterial:
    """Physical parameters of one rope."""

    bend_stiffness_nm2: float
    """Bending stiffness EI [N m^2]."""
    linear_density_kg_per_m: float
    """Mass per unit length rho [kg/m]."""
    stretch_compliance_m_per_n: float = 0.0
    """Compliance of one segment's length constraint, l / (EA) [m/N]; 0 = inextensible."""
    radius_m: float = 0.003
    """Rope (particle) radius used for contact [m]."""
    damping_per_s: float = 0.5
    """Explicit velocity drag coefficient [1/s]; affects motion, never the static shape."""
    friction: float = 0.4
    """Coulomb friction coefficient against the table and the ring [-]."""

    def validated(self) -> RopeMaterial:
        """Return self after checking every field; raise ValueError naming the bad one."""
        check_range("bend_stiffness_nm2", self.bend_stiffness_nm2, *BEND_STIFFNESS_RANGE_NM2, "N m^2")
        check_range("linear_density_kg_per_m", self.linear_density_kg_per_m, *LINEAR_DENSITY_RANGE_KG_PER_M, "kg/m")
        check_range("stretch_compliance_m_per_n", self.stretch_compliance_m_per_n, 0.0, 1.0, "m/N")
        check_range("radius_m", self.radius_m, *ROPE_RADIUS_RANGE_M, "m")
        check_range("damping_per_s", self.damping_per_s, 0.0, 100.0, "1/s")
        check_range("friction", self.friction, 0.0, 2.0, "")
        return self


def check_range(name: str, value: float, low: float, high: float, unit: str) -> float:
    """Raise a ValueError that names the parameter and its valid range unless low <= value <= high."""
    value_f = float(value)
    if not math.isfinite(value_f) or not low <= value_f <= high:
        unit_s = f" {unit}" if unit else ""
        raise ValueError(f"{name} = {value!r}{unit_s} is outside the valid range [{low:g}, {high:g}]{unit_s}")
    return value_f


# Plausible SI values for the paper's seven DLOs (RECIPES.md has the orders of magnitude).
# EI spans iron wire (1e-2) to silk (1e-7): the flexibility range the estimators must cover.
PRESETS: dict[str, RopeMaterial] = {
    "wire_rope": RopeMaterial(1.0e-2, 6.0e-3, radius_m=0.0015, friction=0.3),
    "rubber_rope": RopeMaterial(6.0e-5, 2.0e-2, stretch_compliance_m_per_n=2.0e-4, radius_m=0.0025, friction=0.8),
    "thick_nylon": RopeMaterial(5.0e-4, 2.0e-2, radius_m=0.004),
    "medium_nylon": RopeMaterial(4.0e-5, 1.0e-2, radius_m=0.003),
    "thin_nylon": RopeMaterial(1.0e-5, 5.0e-3, radius_m=0.002),
    "soaked_thin_nylon": RopeMaterial(1.5e-6, 7.0e-3, radius_m=0.002, damping_per_s=1.0),
    "silk": RopeMaterial(1.0e-7, 1.0e-3, radius_m=0.001, friction=0.5),
}


PRESET_STIFFNESS_RATIO_RANGE = (
    min(m.bend_stiffness_nm2 / m.linear_density_kg_per_m for m in PRESETS.values()),
    max(m.bend_stiffness_nm2 / m.linear_density_kg_per_m for m in PRESETS.values()),
)
"""EI / rho [m^3/s^2] of the most and least flexible presets (silk, wire rope). A held inextensible
rope's static shape depends on this ratio only, so sampled materials draw it in this range."""
SAMPLED_DENSITY_RANGE_KG_PER_M = (1e-3, 2e-2)
"""Linear densities sampled materials draw (log-uniform), spanning the presets."""


def preset(name: str) -> RopeMaterial:
    """Look up a preset by name with an error that lists the valid names."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown rope preset {name!r}; choose one of {sorted(PRESETS)}") from None
