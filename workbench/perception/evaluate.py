"""Accuracy of the pipeline on rendered frames with ground truth (``dlo perceive eval``).

Imports numpy, this package and (through the pipeline) the shipped GNN.

Per frame: RMS distance [mm] between the extracted particles p_10..p_40 and the simulated ones
(and over the estimator's p_21..p_40 alone), the ring centre error [mm] and insertion-angle error
[deg], and the flexibility from the image next to the GNN on the clean simulated points, both
against the label of eq. (2). A frame the pipeline refuses counts as a failure, with its error.

Bars (issue 7): particle RMS <= 3 mm, ring <= 2 mm and 1 deg on every frame; the image
flexibility's mean absolute error within the clean-points GNN's plus ``FLEX_MARGIN_PER_M``.
"""

from __future__ import annotations

import math

import numpy as np

from workbench.perception.pipeline import PerceptionConfig, _estimator, perceive

PARTICLE_RMS_BAR_MM = 3.0
RING_POSITION_BAR_MM = 2.0
RING_ANGLE_BAR_DEG = 1.0
FLEX_MARGIN_PER_M = 0.5
"""Allowed extra mean |f error| from images over clean particles [1/m] (f spans 0.06 to 190 1/m)."""


def frame_metrics(frame, config: PerceptionConfig) -> dict:
    """Errors of one frame with ground truth (keys in the module docstring)."""
    truth = frame.truth
    out = {"image": frame.path.name}
    try:
        result = perceive(frame.image_bgr, frame.camera, config, frame.background_bgr)
    except ValueError as exc:
        out.update(ok=False, error=f"{type(exc).__name__}: {exc}")
        return out
    grasp = truth["grasp_index"]
    true_particles = np.asarray(truth["particles_world_m"])[grasp:]
    d = np.linalg.norm(result.particles_m - true_particles, axis=1)
    d_obs = np.linalg.norm(result.observed_points_m - np.asarray(truth["observed_points_m"]), axis=1)
    clean = float(
        _estimator(config.estimator, config.estimator_path).predict(np.asarray(truth["observed_points_m"]))[0]
    )
    out.update(
        ok=True,
        particle_rms_mm=1e3 * float(np.sqrt(np.mean(d**2))),
        particle_max_mm=1e3 * float(d.max()),
        observed_rms_mm=1e3 * float(np.sqrt(np.mean(d_obs**2))),
        flexibility_label_per_m=truth["flexibility_label_per_m"],
        flexibility_image_per_m=result.flexibility_per_m,
        flexibility_clean_per_m=clean,
        pipeline_ms=result.timings_ms["total"],
    )
    ring = result.ring_pose
    if ring is None:
        out.update(ring_found=False)
    else:
        angle = (ring.angle_rad - truth["ring"]["angle_rad"] + math.pi) % (2 * math.pi) - math.pi
        out.update(
            ring_found=True,
            ring_markers=len(ring.marker_ids),
            ring_position_mm=1e3 * float(np.linalg.norm(ring.centre_m - np.asarray(truth["ring"]["centre_m"]))),
            ring_angle_deg=abs(math.degrees(angle)),
        )
    return out


def summarise(rows: list[dict]) -> dict:
    """Aggregate frame metrics and check the bars."""
    ok = [r for r in rows if r["ok"]]
    rings = [r for r in ok if r["ring_found"]]

    def stats(key, items):
        v = np.array([r[key] for r in items]) if items else np.array([np.nan])
        return {"mean": round(float(v.mean()), 3), "max": round(float(v.max()), 3)}

    label = np.array([r["flexibility_label_per_m"] for r in ok])
    err_img = np.array([abs(r["flexibility_image_per_m"] - r["flexibility_label_per_m"]) for r in ok])
    err_clean = np.array([abs(r["flexibility_clean_per_m"] - r["flexibility_label_per_m"]) for r in ok])
    diff = np.array([abs(r["flexibility_image_per_m"] - r["flexibility_clean_per_m"]) for r in ok])
    rel = lambda e: float(np.median(e / np.maximum(np.abs(label), 1e-9))) if len(ok) else math.nan  # noqa: E731
    flex = {
        "mae_image_per_m": round(float(err_img.mean()), 4) if len(ok) else None,
        "mae_clean_per_m": round(float(err_clean.mean()), 4) if len(ok) else None,
        "mean_abs_image_minus_clean_per_m": round(float(diff.mean()), 4) if len(ok) else None,
        "median_rel_error_image": round(rel(err_img), 4),
        "median_rel_error_clean": round(rel(err_clean), 4),
        "margin_per_m": FLEX_MARGIN_PER_M,
    }
    bars = {
        "all_frames_perceived": len(ok) == len(rows),
        "particle_rms_le_3mm": bool(ok) and stats("particle_rms_mm", ok)["max"] <= PARTICLE_RMS_BAR_MM,
        "ring_found_in_all": len(rings) == len(ok),
        "ring_position_le_2mm": bool(rings) and stats("ring_position_mm", rings)["max"] <= RING_POSITION_BAR_MM,
        "ring_angle_le_1deg": bool(rings) and stats("ring_angle_deg", rings)["max"] <= RING_ANGLE_BAR_DEG,
        "flexibility_within_clean_plus_margin": bool(ok)
        and flex["mae_image_per_m"] <= flex["mae_clean_per_m"] + flex["margin_per_m"],
    }
    return {
        "frames": len(rows),
        "perceived": len(ok),
        "failures": [r for r in rows if not r["ok"]],
        "particle_rms_mm": stats("particle_rms_mm", ok),
        "particle_max_mm": stats("particle_max_mm", ok),
        "observed_rms_mm": stats("observed_rms_mm", ok),
        "ring_position_mm": stats("ring_position_mm", rings),
        "ring_angle_deg": stats("ring_angle_deg", rings),
        "flexibility": flex,
        "pipeline_ms": stats("pipeline_ms", ok),
        "bars": bars,
        "passed": all(bars.values()),
    }


def evaluate(frames, config: PerceptionConfig = PerceptionConfig()) -> dict:
    """Summary (``summarise``) plus the per-frame rows of frames that carry ground truth."""
    rows = [frame_metrics(f, config) for f in frames if f.truth is not None]
    if not rows:
        raise ValueError("none of the frames has ground truth (frame_NNN.json); render them with `dlo perceive render`")
    return {**summarise(rows), "per_frame": rows}
