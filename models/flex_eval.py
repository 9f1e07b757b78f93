"""Held-out "real-like" evaluation set and Table I (d_pp of eq. (4) per estimator).

Imports sim, numpy and matplotlib (Agg); estimators come in as objects with ``predict``.

The real-like set stands in for the paper's 31 frames of 7 real DLOs:

* 7 materials that are not in the training data: EI / rho between or beside the presets', with
  their own densities (one elastic), listed in ``EVAL_MATERIALS``.
* 31 frames (5, 5, 5, 4, 4, 4, 4): each frame re-grasps the rope, so its clamp angle is off by
  U(-0.03, 0.03) rad from the nominal horizontal pose, and is simulated at a finer discretisation
  (0.6 cm segments, 79 particles, grasp at 0-based particle 18: the same 46.8 cm rope and grasp
  point as the n = 40 training rope).
* "Perception": the centre line is resampled every 1.2 cm of arc length from the grasp (as the
  paper samples the SAM mask), paper p_21..p_40 kept, seen in the nominal gripper frame, scaled by
  U(0.97, 1.0) (unprojection onto a plane at a slightly wrong depth) and perturbed by N(0, 2 mm)
  per coordinate.

d_pp (eq. (4)): the mean over the 20 points of the Euclidean distance between the observed points
and those of the simulated rope whose label f is closest to the estimate. The simulated ropes
form a reference bank (``reference_bank``): clean n = 40 ropes at 1.2 cm whose EI / rho is
log-spaced over the presets' range, so stiff ropes (small f, large shape change per unit f) are
as well covered as flexible ones. The bank is stored with the evaluation set.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

import numpy as np

from models.flex_data import (INPUT_FIRST, INPUT_GRASP, INPUT_PARTICLES, RATIO_RANGE, SEGMENT_LENGTH_M,
                              FlexDataset, clamp_points, label_flexibility, observed_points)
from sim.materials import RopeMaterial
from sim.statics import HangSpec, settle_hanging

EVAL_SET_VERSION = 1
FINE_FACTOR = 2
"""The eval ropes have segments SEGMENT_LENGTH_M / FINE_FACTOR (0.6 cm)."""
FRAMES_PER_MATERIAL = (5, 5, 5, 4, 4, 4, 4)
CLAMP_ANGLE_JITTER_RAD = 0.03
OBS_SCALE_RANGE = (0.97, 1.0)
OBS_NOISE_STD_M = 0.002
EVAL_MATERIALS: dict[str, RopeMaterial] = {
    "wet_silk_thread": RopeMaterial(4.0e-8, 3.0e-4),          # EI/rho 1.3e-4 (silk 1.0e-4)
    "cotton_string": RopeMaterial(6.0e-7, 2.0e-3),            # 3.0e-4 (soaked nylon 2.1e-4)
    "elastic_cord": RopeMaterial(2.0e-5, 2.0e-2, stretch_compliance_m_per_n=1e-4),  # 1.0e-3
    "paracord": RopeMaterial(8.0e-5, 1.0e-2),                 # 8.0e-3 (medium nylon 4e-3)
    "usb_cable": RopeMaterial(1.0e-3, 1.5e-2),                # 6.7e-2 (thick nylon 2.5e-2)
    "copper_wire": RopeMaterial(3.0e-3, 1.2e-2),              # 0.25
    "steel_cable": RopeMaterial(8.0e-3, 1.0e-2),              # 0.8 (wire rope 1.67)
}


@dataclasses.dataclass
class EvalSet:
    points_m: np.ndarray
    """(F, 20, 2) observed p_21..p_40 [m], gripper frame."""
    material: list
    """(F,) material name of each frame."""
    true_flexibility: np.ndarray
    """(F,) label f of each frame's material (n = 20 rope at 1.2 cm) [1/m]."""
    bank: FlexDataset
    """Reference bank of clean simulated ropes for the closest-flexibility lookup."""
    meta: dict


def reference_bank(size: int = 400) -> FlexDataset:
    """Clean simulated n = 40 ropes, EI / rho log-spaced over the presets' range, with labels."""
    ratios = np.geomspace(*RATIO_RANGE, size)
    mats = [RopeMaterial(float(r * 1e-2), 1e-2) for r in ratios]
    return FlexDataset(observed_points(mats), label_flexibility(mats), ratios * 1e-2,
                       np.full(size, 1e-2), {"ratios_m3_per_s2": [float(r) for r in ratios[[0, -1]]]})


def resample_polyline(points: np.ndarray, spacing_m: float, count: int) -> np.ndarray:
    """``count`` points every ``spacing_m`` of arc length along a 2-D polyline (n, 2), from its start."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    targets = np.arange(count) * spacing_m
    if targets[-1] > s[-1] + 0.002:  # a settled rope may be a fraction of a mm short: clamp to its end
        raise ValueError(f"polyline of length {s[-1]:.4f} m is shorter than {targets[-1]:.4f} m")
    return np.stack([np.interp(targets, s, points[:, k]) for k in range(2)], axis=-1)


def make_eval_set(seed: int = 0, bank_size: int = 400) -> EvalSet:
    """Simulate and "observe" the 31 frames (deterministic for ``seed``)."""
    rng = np.random.default_rng(seed)
    names = list(EVAL_MATERIALS)
    frame_names = [name for name, k in zip(names, FRAMES_PER_MATERIAL) for _ in range(k)]
    angles = rng.uniform(-CLAMP_ANGLE_JITTER_RAD, CLAMP_ANGLE_JITTER_RAD, len(frame_names))
    n_fine = (INPUT_PARTICLES - 1) * FINE_FACTOR + 1
    grasp_fine = INPUT_GRASP * FINE_FACTOR
    specs = [HangSpec(EVAL_MATERIALS[m], n_fine, grasp_fine, float(a), SEGMENT_LENGTH_M / FINE_FACTOR)
             for m, a in zip(frame_names, angles)]
    fine = clamp_points(settle_hanging(specs), grasp_fine)[:, grasp_fine:]
    count = INPUT_PARTICLES - INPUT_GRASP
    coarse = np.stack([resample_polyline(p, SEGMENT_LENGTH_M, count) for p in fine])
    observed = coarse[:, INPUT_FIRST - INPUT_GRASP:]
    scale = rng.uniform(*OBS_SCALE_RANGE, (len(observed), 1, 1))
    observed = scale * observed + rng.normal(0.0, OBS_NOISE_STD_M, observed.shape)
    labels = dict(zip(names, label_flexibility([EVAL_MATERIALS[m] for m in names])))
    meta = {"version": EVAL_SET_VERSION, "seed": int(seed), "frames": len(frame_names),
            "materials": {m: dataclasses.asdict(EVAL_MATERIALS[m]) for m in names},
            "frames_per_material": dict(zip(names, FRAMES_PER_MATERIAL)),
            "fine_segment_length_m": SEGMENT_LENGTH_M / FINE_FACTOR, "resampled_at_m": SEGMENT_LENGTH_M,
            "clamp_angle_jitter_rad": CLAMP_ANGLE_JITTER_RAD, "obs_scale_range": list(OBS_SCALE_RANGE),
            "obs_noise_std_m": OBS_NOISE_STD_M, "clamp_angles_rad": angles.tolist(), "bank_size": bank_size}
    return EvalSet(observed, frame_names, np.array([labels[m] for m in frame_names]),
                   reference_bank(bank_size), meta)


def save_eval_set(path, es: EvalSet) -> pathlib.Path:
    path = pathlib.Path(path).with_suffix(".npz")
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, points_m=es.points_m, material=np.array(es.material),
                        true_flexibility=es.true_flexibility, bank_points_m=es.bank.points_m,
                        bank_flexibility=es.bank.flexibility, meta=np.array(json.dumps(es.meta)))
    path.with_suffix(".json").write_text(json.dumps(es.meta, indent=2) + "\n")
    return path


def load_eval_set(path) -> EvalSet:
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"evaluation set {path} does not exist; create it with `dlo flex eval --make-set`")
    try:
        with np.load(path) as z:
            meta = json.loads(str(z["meta"]))
            bank = FlexDataset(z["bank_points_m"], z["bank_flexibility"], np.zeros(0), np.zeros(0), {})
            es = EvalSet(z["points_m"], z["material"].tolist(), z["true_flexibility"], bank, meta)
    except Exception as exc:
        raise ValueError(f"evaluation set {path} is unreadable ({exc})") from exc
    if es.meta.get("version") != EVAL_SET_VERSION:
        raise ValueError(f"evaluation set {path} has version {es.meta.get('version')!r}, expected {EVAL_SET_VERSION}")
    return es


def closest_reference(f_est: np.ndarray, bank: FlexDataset) -> np.ndarray:
    """Index in ``bank`` of the rope whose label f is closest to each estimate (non-finite -> nearest end)."""
    f_est = np.nan_to_num(np.asarray(f_est, dtype=float), nan=np.inf, posinf=np.inf, neginf=-np.inf)
    return np.abs(bank.flexibility[None, :].astype(float) - f_est[:, None]).argmin(axis=1)


def d_pp_m(observed_m: np.ndarray, simulated_m: np.ndarray) -> np.ndarray:
    """Eq. (4): mean over the points of |p_i - p_hat_i| [m], per rope."""
    return np.linalg.norm(np.asarray(observed_m) - np.asarray(simulated_m), axis=-1).mean(-1)


def table_one(estimators: dict, es: EvalSet) -> dict:
    """Table I rows (model, d_pp_mm_mean, d_pp_mm_std) plus per-frame details and an oracle line."""
    rows, details, bank = [], {}, es.bank
    for name, est in estimators.items():
        f = np.asarray(est.predict(es.points_m), dtype=float)
        idx = closest_reference(f, bank)
        d = d_pp_m(es.points_m, bank.points_m[idx]) * 1e3
        rows.append({"model": name, "d_pp_mm_mean": round(float(d.mean()), 3),
                     "d_pp_mm_std": round(float(d.std()), 3)})
        details[name] = {"f": f.tolist(), "bank_index": idx.tolist(), "d_pp_mm": d.tolist()}
    oracle = d_pp_m(es.points_m, bank.points_m[closest_reference(es.true_flexibility, bank)]) * 1e3
    return {"rows": rows, "oracle_true_f": {"d_pp_mm_mean": round(float(oracle.mean()), 3),
                                            "d_pp_mm_std": round(float(oracle.std()), 3)},
            "frames": len(es.material), "materials": sorted(set(es.material)), "details": details}


def markdown_table(result: dict) -> str:
    lines = ["| model | d_pp (mm) |", "| --- | --- |"]
    lines += [f"| {r['model']} | {r['d_pp_mm_mean']:.2f} ± {r['d_pp_mm_std']:.2f} |" for r in result["rows"]]
    o = result["oracle_true_f"]
    lines.append(f"\nOracle (simulated rope closest to the true label f): {o['d_pp_mm_mean']:.2f} ± "
                 f"{o['d_pp_mm_std']:.2f} mm; {result['frames']} frames of {len(result['materials'])} materials.")
    return "\n".join(lines) + "\n"


def plot_table_one(result: dict, es: EvalSet, path) -> pathlib.Path:
    """Per material: the first observed frame and each estimator's closest simulated rope."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(dict.fromkeys(es.material))
    fig, axes = plt.subplots(1, len(names), figsize=(2.3 * len(names), 3.2), sharey=True)
    for ax, name in zip(np.atleast_1d(axes), names):
        i = es.material.index(name)
        ax.plot(*es.points_m[i].T, "ko", ms=3, label="observed")
        for model, det in result["details"].items():
            ax.plot(*es.bank.points_m[det["bank_index"][i]].T, "-", lw=1.2, label=model)
        ax.set_title(name.replace("_", " "), fontsize=8)
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
    np.atleast_1d(axes)[0].set_ylabel("z [m]")
    np.atleast_1d(axes)[0].legend(fontsize=6, loc="lower left")
    fig.tight_layout()
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
