"""Typed errors of the perception pipeline: each one names what went wrong and how to fix it.

All derive from ``PerceptionError`` (a ``ValueError``), so ``dlo`` prints them and exits with 2.
Imports nothing.
"""

from __future__ import annotations


class PerceptionError(ValueError):
    """A frame from which the pipeline cannot give a trustworthy answer."""


class NoRopeFound(PerceptionError):
    """No rope-coloured region is attached to the gripper."""


class SeveralRopes(PerceptionError):
    """More than one rope-like region could be the held rope."""


class RopeLeavesFrame(PerceptionError):
    """The held rope touches the image border, so its far end is not seen."""


class RopeTooShort(PerceptionError):
    """The visible rope is shorter than the particles the estimator needs."""


class GripperPlaneBehindCamera(PerceptionError):
    """The gripper plane is behind the camera or parallel to the viewing rays."""
