"""The scene as a small JSON a user can keep and share (issue 17, item 6): the ring, the rope's
material, the gripper's pose and the policy the page ran.

``scene_json`` writes it; ``parse_scene`` reads one back and refuses, with one line naming the
field, anything the page's own controls would not accept: values outside the sliders' ranges are
refused, not clamped, so that a loaded scene is exactly the saved one or nothing changes.
"""

from __future__ import annotations

import dataclasses
import json
import math

from sim.materials import PRESETS, RopeMaterial
from sim.primitive import GRASP_PITCH_RAD
from sim.ring import Ring
from workbench.app import params
from workbench.app.state import CUSTOM_PRESET

FORMAT = "dlo-workbench scene v1"
MAX_BYTES = 16_384
"""A scene file is well under 1 KiB; anything larger is not one."""


@dataclasses.dataclass(frozen=True)
class Scene:
    ring: Ring
    material: RopeMaterial
    preset: str
    gripper_pose: tuple[float, float, float, float]
    """x, y, z [m], clamp pitch [rad]."""
    policy: str | None = None
    """The policy file's name the page ran when it was saved (informative)."""


def scene_json(scene: Scene) -> bytes:
    r, m = scene.ring, scene.material
    x, y, z, pitch = scene.gripper_pose
    return json.dumps(
        {
            "format": FORMAT,
            "ring": {
                "angle_deg": round(math.degrees(r.angle_rad), 6),
                "inner_radius_cm": round(100 * r.inner_radius_m, 6),
                "x_cm": round(100 * r.centre_m[0], 6),
                "z_cm": round(100 * r.centre_m[2], 6),
            },
            "rope": {"preset": scene.preset, "material": dataclasses.asdict(m)},
            "gripper": {
                "x_cm": round(100 * x, 6),
                "height_cm": round(100 * z, 6),
                "pitch_deg": round(math.degrees(math.remainder(pitch - GRASP_PITCH_RAD, 2 * math.pi)), 6),
            },
            "policy": scene.policy,
        },
        indent=2,
        allow_nan=False,
    ).encode()


def parse_scene(data: bytes, template: Ring) -> Scene:
    """The scene in ``data``; ValueError naming what is wrong. ``template`` gives the ring's fixed
    parts (outer radius, depth, y)."""
    if len(data) > MAX_BYTES:
        raise ValueError(f"scene file: {len(data)} bytes is not a scene (they are under {MAX_BYTES})")
    try:
        d = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as err:
        raise ValueError(f"scene file: not JSON ({err})") from None
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        raise ValueError(f'scene file: not a workbench scene (its "format" must be "{FORMAT}")')
    ring, rope, gripper = (_section(d, k) for k in ("ring", "rope", "gripper"))
    angle = _value(ring, "angle_deg", params.RING_ANGLE_DEG)
    radius = _value(ring, "inner_radius_cm", params.RING_INNER_RADIUS_CM)
    x, z = _value(ring, "x_cm", params.RING_X_CM), _value(ring, "z_cm", params.RING_Z_CM)
    ring_obj = dataclasses.replace(
        template,
        centre_m=(x / 100, template.centre_m[1], z / 100),
        angle_rad=math.radians(angle),
        inner_radius_m=radius / 100,
    )
    preset = rope.get("preset")
    if preset in PRESETS:
        material = PRESETS[preset]
    elif preset == CUSTOM_PRESET:
        fields = _section(rope, "material")
        known = {f.name for f in dataclasses.fields(RopeMaterial)}
        if set(fields) != known or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in fields.values()
        ):
            raise ValueError(f"scene file: rope.material needs exactly the numbers {sorted(known)}")
        material = RopeMaterial(**{k: float(v) for k, v in fields.items()}).validated()
    else:
        raise ValueError(f"scene file: rope.preset {preset!r} is not one of {sorted(PRESETS) + [CUSTOM_PRESET]}")
    height = _value(gripper, "height_cm", params.GRIPPER_HEIGHT_CM)
    pitch = _value(gripper, "pitch_deg", params.GRIPPER_PITCH_DEG)
    gx = _value(gripper, "x_cm", params.RING_X_CM)
    policy = d.get("policy")
    if policy is not None and not isinstance(policy, str):
        raise ValueError("scene file: policy must be a file name or null")
    pose = (gx / 100, 0.0, height / 100, GRASP_PITCH_RAD + math.radians(pitch))
    return Scene(ring_obj, material, preset, pose, policy)


def _section(d: dict, key: str) -> dict:
    section = d.get(key)
    if not isinstance(section, dict):
        raise ValueError(f"scene file: {key!r} must be an object")
    return section


def _value(section: dict, key: str, rng: params.Range) -> float:
    v = section.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f"scene file: {key} must be a number ({rng.label} [{rng.unit}])")
    if not rng.low - 1e-9 <= v <= rng.high + 1e-9:
        raise ValueError(f"scene file: {key} = {v:g} {rng.unit} is outside [{rng.low:g}, {rng.high:g}] {rng.unit}")
    return float(v)
