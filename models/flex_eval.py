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
  paper samples the SAM mask), paper p_10..p_40 kept (the grasp side, grasp first: the learned
  estimators read p_21..p_40, the analytic one eq. (2) at p_10, p_11, p_13), seen in the nominal
  gripper frame, scaled by U(0.97, 1.0) about the grasp (unprojection onto a plane at a slightly
  wrong depth) and perturbed by N(0, 2 mm) per coordinate. The grasp p_10 stays at the origin: it
  is the gripper's position, which the robot knows (``workbench.perception`` also puts it there).
  The noise of p_21..p_40 is drawn first, so those points are the ones of version 1 of the set;
  that of p_11..p_20 is drawn after it.
* Noise sweep: the set keeps its points before the noise too, so Table I can be recomputed with
  the same draws scaled to another standard deviation (``table_one(..., noise_levels_m)``): the
  analytic estimator's sensitivity to noise is the paper's argument against it.

d_pp (eq. (4)): the mean over the 20 points p_21..p_40 of the Euclidean distance between the
observed points and those of the simulated rope whose label f is closest to the estimate. The
simulated ropes form a reference bank (``models.flex_data.reference_bank``): clean n = 40 ropes
at 1.2 cm whose EI / rho is log-spaced over the presets' range, so stiff ropes (small f, large
shape change per unit f) are as well covered as flexible ones. The bank, with its grasp side, is
stored with the evaluation set, and the analytic estimator maps eq. (2) at the grasp to a label
through that same bank.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

import numpy as np

from models.flex_data import (
    DEFAULT_BANK_SIZE,
    INPUT_GRASP,
    INPUT_PARTICLES,
    NUM_GRASP_SIDE_POINTS,
    OBSERVED_OFFSET,
    SEGMENT_LENGTH_M,
    ReferenceBank,
    clamp_points,
    label_flexibility,
    reference_bank,
)
from sim.materials import RopeMaterial
from sim.statics import HangSpec, settle_hanging

EVAL_SET_VERSION = 2
"""Version 2 keeps the grasp side p_10..p_40 and the points before the noise (version 1: p_21..p_40)."""
FINE_FACTOR = 2
"""The eval ropes have segments SEGMENT_LENGTH_M / FINE_FACTOR (0.6 cm)."""
FRAMES_PER_MATERIAL = (5, 5, 5, 4, 4, 4, 4)
CLAMP_ANGLE_JITTER_RAD = 0.03
OBS_SCALE_RANGE = (0.97, 1.0)
OBS_NOISE_STD_M = 0.002
NOISE_LEVELS_M = (0.0, 0.0005, OBS_NOISE_STD_M)
"""Default noise sweep of Table I [m]: clean, a quarter of the set's, the set's."""
EVAL_MATERIALS: dict[str, RopeMaterial] = {
    "wet_silk_thread": RopeMaterial(4.0e-8, 3.0e-4),  # EI/rho 1.3e-4 (silk 1.0e-4)
    "cotton_string": RopeMaterial(6.0e-7, 2.0e-3),  # 3.0e-4 (soaked nylon 2.1e-4)
    "elastic_cord": RopeMaterial(2.0e-5, 2.0e-2, stretch_compliance_m_per_n=1e-4),  # 1.0e-3
    "paracord": RopeMaterial(8.0e-5, 1.0e-2),  # 8.0e-3 (medium nylon 4e-3)
    "usb_cable": RopeMaterial(1.0e-3, 1.5e-2),  # 6.7e-2 (thick nylon 2.5e-2)
    "copper_wire": RopeMaterial(3.0e-3, 1.2e-2),  # 0.25
    "steel_cable": RopeMaterial(8.0e-3, 1.0e-2),  # 0.8 (wire rope 1.67)
}


@dataclasses.dataclass
class EvalSet:
    grasp_side_m: np.ndarray
    """(F, 31, 2) observed p_10..p_40 [m], gripper frame, grasp first: what the estimators are given."""
    clean_grasp_side_m: np.ndarray
    """(F, 31, 2) the same before the observation noise (scaled, resampled) [m]."""
    material: list
    """(F,) material name of each frame."""
    true_flexibility: np.ndarray
    """(F,) label f of each frame's material (n = 20 rope at 1.2 cm) [1/m]."""
    bank: ReferenceBank
    """Reference bank of clean simulated ropes for the closest-flexibility lookup."""
    meta: dict

    @property
    def points_m(self) -> np.ndarray:
        """(F, 20, 2) observed p_21..p_40 [m]: the points d_pp compares."""
        return self.grasp_side_m[:, OBSERVED_OFFSET:]

    def with_noise(self, std_m: float) -> np.ndarray:
        """(F, 31, 2) grasp side with the set's noise draws scaled to standard deviation ``std_m`` [m]."""
        base = float(self.meta["obs_noise_std_m"])
        return self.clean_grasp_side_m + (std_m / base) * (self.grasp_side_m - self.clean_grasp_side_m)


def resample_polyline(points: np.ndarray, spacing_m: float, count: int) -> np.ndarray:
    """``count`` points every ``spacing_m`` of arc length along a 2-D polyline (n, 2), from its start."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    targets = np.arange(count) * spacing_m
    if targets[-1] > s[-1] + 0.002:  # a settled rope may be a fraction of a mm short: clamp to its end
        raise ValueError(f"polyline of length {s[-1]:.4f} m is shorter than {targets[-1]:.4f} m")
    return np.stack([np.interp(targets, s, points[:, k]) for k in range(2)], axis=-1)


def make_eval_set(seed: int = 0, bank_size: int = DEFAULT_BANK_SIZE) -> EvalSet:
    """Simulate and "observe" the 31 frames (deterministic for ``seed``)."""
    rng = np.random.default_rng(seed)
    names = list(EVAL_MATERIALS)
    frame_names = [name for name, k in zip(names, FRAMES_PER_MATERIAL) for _ in range(k)]
    angles = rng.uniform(-CLAMP_ANGLE_JITTER_RAD, CLAMP_ANGLE_JITTER_RAD, len(frame_names))
    n_fine = (INPUT_PARTICLES - 1) * FINE_FACTOR + 1
    grasp_fine = INPUT_GRASP * FINE_FACTOR
    specs = [
        HangSpec(EVAL_MATERIALS[m], n_fine, grasp_fine, float(a), SEGMENT_LENGTH_M / FINE_FACTOR)
        for m, a in zip(frame_names, angles)
    ]
    fine = clamp_points(settle_hanging(specs), grasp_fine)[:, grasp_fine:]
    coarse = np.stack([resample_polyline(p, SEGMENT_LENGTH_M, NUM_GRASP_SIDE_POINTS) for p in fine])
    clean = rng.uniform(*OBS_SCALE_RANGE, (len(coarse), 1, 1)) * coarse
    noise = np.zeros_like(clean)  # the grasp (row 0) is the gripper's known position: no noise
    noise[:, OBSERVED_OFFSET:] = rng.normal(0.0, OBS_NOISE_STD_M, noise[:, OBSERVED_OFFSET:].shape)
    noise[:, 1:OBSERVED_OFFSET] = rng.normal(0.0, OBS_NOISE_STD_M, noise[:, 1:OBSERVED_OFFSET].shape)
    labels = dict(zip(names, label_flexibility([EVAL_MATERIALS[m] for m in names])))
    meta = {
        "version": EVAL_SET_VERSION,
        "seed": int(seed),
        "frames": len(frame_names),
        "materials": {m: dataclasses.asdict(EVAL_MATERIALS[m]) for m in names},
        "frames_per_material": dict(zip(names, FRAMES_PER_MATERIAL)),
        "fine_segment_length_m": SEGMENT_LENGTH_M / FINE_FACTOR,
        "resampled_at_m": SEGMENT_LENGTH_M,
        "clamp_angle_jitter_rad": CLAMP_ANGLE_JITTER_RAD,
        "obs_scale_range": list(OBS_SCALE_RANGE),
        "obs_noise_std_m": OBS_NOISE_STD_M,
        "noise_free_points_0based": [INPUT_GRASP],
        "points_0based": [INPUT_GRASP, INPUT_PARTICLES - 1],
        "clamp_angles_rad": angles.tolist(),
        "bank_size": bank_size,
    }
    return EvalSet(
        clean + noise, clean, frame_names, np.array([labels[m] for m in frame_names]), reference_bank(bank_size), meta
    )


def save_eval_set(path, es: EvalSet) -> pathlib.Path:
    path = pathlib.Path(path).with_suffix(".npz")
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        path,
        grasp_side_m=es.grasp_side_m,
        clean_grasp_side_m=es.clean_grasp_side_m,
        material=np.array(es.material),
        true_flexibility=es.true_flexibility,
        bank_grasp_side_m=es.bank.grasp_side_m,
        bank_flexibility=es.bank.flexibility,
        meta=np.array(json.dumps(es.meta)),
    )
    path.with_suffix(".json").write_text(json.dumps(es.meta, indent=2) + "\n")
    return path


def load_eval_set(path) -> EvalSet:
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"evaluation set {path} does not exist; create it with `dlo flex eval --make-set`")
    remake = "recreate it with `dlo flex eval --make-set`"
    es = None
    try:
        with np.load(path) as z:
            meta = json.loads(str(z["meta"]))
            if meta.get("version") == EVAL_SET_VERSION:
                es = EvalSet(
                    z["grasp_side_m"],
                    z["clean_grasp_side_m"],
                    z["material"].tolist(),
                    z["true_flexibility"],
                    ReferenceBank(z["bank_grasp_side_m"], z["bank_flexibility"]),
                    meta,
                )
    except Exception as exc:
        raise ValueError(f"evaluation set {path} is unreadable ({exc}); {remake}") from exc
    if es is None:
        raise ValueError(
            f"evaluation set {path} has version {meta.get('version')!r}, this code reads version "
            f"{EVAL_SET_VERSION}; {remake}"
        )
    return es


def closest_reference(f_est: np.ndarray, bank: ReferenceBank) -> np.ndarray:
    """Index in ``bank`` of the rope whose label f is closest to each estimate; +inf and NaN (eq. (2)
    on a vertical chord: a rope hanging straight down) go to the largest label, -inf to the smallest."""
    f = bank.flexibility.astype(float)
    f_est = np.clip(np.nan_to_num(np.asarray(f_est, dtype=float), nan=np.inf), f.min(), f.max())
    return np.abs(f[None, :] - f_est[:, None]).argmin(axis=1)


def d_pp_m(observed_m: np.ndarray, simulated_m: np.ndarray) -> np.ndarray:
    """Eq. (4): mean over the points of |p_i - p_hat_i| [m], per rope."""
    return np.linalg.norm(np.asarray(observed_m) - np.asarray(simulated_m), axis=-1).mean(-1)


PAPER_TABLE_I_MM = {"analytic": (11.80, 13.52), "mlp": (9.69, 12.01), "gnn-noaug": (9.76, 12.7), "gnn": (9.16, 11.6)}
"""The paper's Table I, d_pp mean and standard deviation [mm] on its 31 real frames (a citation, not ours)."""


def _score(estimators: dict, observed_m: np.ndarray, true_f: np.ndarray, bank: ReferenceBank, material: list):
    """Rows, per-frame details and the oracle of one set of observed grasp sides (F, 31, 2)."""
    rows, details, points = [], {}, observed_m[:, OBSERVED_OFFSET:]
    names = np.asarray(material)
    for name, est in estimators.items():
        f = np.asarray(est.predict(observed_m), dtype=float)
        idx = closest_reference(f, bank)
        d = d_pp_m(points, bank.points_m[idx]) * 1e3
        paper = PAPER_TABLE_I_MM.get(getattr(est, "kind", name))
        by_material = {m: round(float(d[names == m].mean()), 2) for m in dict.fromkeys(material)}
        rows.append(
            {
                "model": name,
                "d_pp_mm_mean": round(float(d.mean()), 3),
                "d_pp_mm_std": round(float(d.std()), 3),
                "paper_d_pp_mm_mean": paper and paper[0],
                "paper_d_pp_mm_std": paper and paper[1],
                "d_pp_mm_by_material": by_material,
            }
        )
        details[name] = {
            "f": [v if np.isfinite(v) else None for v in f.tolist()],
            "bank_index": idx.tolist(),
            "d_pp_mm": d.tolist(),
        }
        if hasattr(est, "grasp_flexibility"):  # the analytic row: eq. (2) at the grasp before the mapping
            g = est.grasp_flexibility(observed_m)
            details[name]["grasp_f"] = [v if np.isfinite(v) else None for v in g.tolist()]
            rows[-1]["grasp_flexibility_per_m_median_by_material"] = {
                m: round(float(np.nanmedian(g[names == m])), 2) for m in dict.fromkeys(material)
            }
    oracle = d_pp_m(points, bank.points_m[closest_reference(true_f, bank)]) * 1e3
    return rows, details, {"d_pp_mm_mean": round(float(oracle.mean()), 3), "d_pp_mm_std": round(float(oracle.std()), 3)}


def table_one(estimators: dict, es: EvalSet, noise_levels_m=NOISE_LEVELS_M) -> dict:
    """Table I at the set's noise level (rows, per-frame details, an oracle line) and a noise sweep.

    Each estimator is given the frames' grasp side (F, 31, 2); the learned ones read p_21..p_40 of
    it. The sweep recomputes the rows and the oracle with the set's noise draws scaled to each of
    ``noise_levels_m`` [m] (d_pp then compares with the points at that noise).
    """
    rows, details, oracle = _score(estimators, es.grasp_side_m, es.true_flexibility, es.bank, es.material)
    sweep = []
    for std in noise_levels_m:
        r, _, o = _score(estimators, es.with_noise(std), es.true_flexibility, es.bank, es.material)
        sweep.append({"noise_mm": round(1e3 * std, 4), "rows": r, "oracle_true_f": o})
    g = es.bank.grasp_flexibility
    bank = {
        "size": len(g),
        "grasp_flexibility_per_m_floppiest_stiffest": [round(float(g[0]), 3), round(float(g[-1]), 3)],
        "label_per_m_floppiest_stiffest": [
            round(float(es.bank.flexibility[0]), 3),
            round(float(es.bank.flexibility[-1]), 3),
        ],
    }
    return {
        "rows": rows,
        "oracle_true_f": oracle,
        "noise_mm": round(1e3 * float(es.meta["obs_noise_std_m"]), 4),
        "noise_sweep": sweep,
        "bank": bank,
        "frames": len(es.material),
        "materials": sorted(set(es.material)),
        "details": details,
    }


def markdown_table(result: dict) -> str:
    """Table I beside the paper's, then the noise sweep (mean ± std of d_pp [mm])."""

    def cell(row):
        return f"{row['d_pp_mm_mean']:.2f} ± {row['d_pp_mm_std']:.2f}"

    lines = [f"| model | d_pp (mm), ours, noise {result['noise_mm']:g} mm | d_pp (mm), paper |", "| --- | --- | --- |"]
    for r in result["rows"]:
        paper = f"{r['paper_d_pp_mm_mean']:.2f} ± {r['paper_d_pp_mm_std']:.2f}" if r["paper_d_pp_mm_mean"] else ""
        lines.append(f"| {r['model']} | {cell(r)} | {paper} |")
    lines.append(f"| oracle (rope closest to the true label) | {cell(result['oracle_true_f'])} | |")
    lines.append(f"\n{result['frames']} frames of {len(result['materials'])} materials.\n")
    sweep = result["noise_sweep"]
    if sweep:
        lines.append("| model | " + " | ".join(f"noise {s['noise_mm']:g} mm" for s in sweep) + " |")
        lines.append("| --- |" + " --- |" * len(sweep))
        for k, r in enumerate(result["rows"]):
            lines.append(f"| {r['model']} | " + " | ".join(cell(s["rows"][k]) for s in sweep) + " |")
        lines.append("| oracle | " + " | ".join(cell(s["oracle_true_f"]) for s in sweep) + " |")
    return "\n".join(lines) + "\n"


def plot_table_one(result: dict, es: EvalSet, path) -> pathlib.Path:
    """Per material: the first observed frame (p_10..p_40) and each estimator's closest simulated rope."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(dict.fromkeys(es.material))
    fig, axes = plt.subplots(1, len(names), figsize=(2.3 * len(names), 3.2), sharey=True)
    for ax, name in zip(np.atleast_1d(axes), names):
        i = es.material.index(name)
        ax.plot(*es.grasp_side_m[i].T, "ko", ms=3, label="observed")
        for model, det in result["details"].items():
            ax.plot(*es.bank.grasp_side_m[det["bank_index"][i]].T, "-", lw=1.2, label=model)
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
