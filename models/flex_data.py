"""Flexibility training data: settled ropes in simulation, labels of eq. (2), and the augmentation.

Imports sim and numpy only (no torch, no workbench).

Choices where the paper is open (used everywhere in models/ and by ``dlo flex``):

* Indices: code is 0-based; the paper's 1-based ``p_k`` is ``points[k - 1]``.
* Label: an n = 20 rope grasped "in the middle" at 0-based particle 9 (paper i_p = 10), clamp
  tangent horizontal (+x, clamp angle 0), settled by ``sim.statics.settle_hanging`` until every
  particle moves slower than 1e-5 m/s over two consecutive half-second chunks ("stationary").
  f is eq. (2) at particle 9 on the long side (particles 9, 10, 12).
* Input: the same material as an n = 40 rope grasped at 0-based 9 (paper i_p = 10), same clamp
  pose; the input is paper p_21..p_40 = 0-based particles 20..39 as [x, z] in the gripper plane
  (world x-z plane, origin at the grasped particle, x along the clamp, z up) [m], shape (20, 2).
  The learned estimators read these 20. The grasp side of the same rope, paper p_10..p_40 =
  0-based 9..39, shape (31, 2), grasp first (at the origin), is what the analytic estimator reads
  (eq. (2) at the grasp: p_10, p_11, p_13, i.e. rows 0, 1, 3); its rows 11..30 are p_21..p_40.
* Reference bank (``reference_bank``): clean n = 40 ropes whose EI / rho is log-spaced over the
  presets' range, each with its grasp side and its label. An estimate becomes a rope through it
  (the one with the closest label, for d_pp), and eq. (2) at the grasp of an observed n = 40 rope
  becomes a label through it (the label of the rope with the closest eq. (2) at its grasp,
  interpolated between the two bracketing ropes). That value is not comparable with the labels on
  its own: the n = 40 rope's longer free side bends it more at the grasp than the n = 20 label
  rope (about 284 vs 192 1/m for silk, 0.52 vs 0.048 1/m for wire rope).
* Materials: a rope's static shape depends only on EI / rho (inextensible rope), so a sample is a
  ratio ``EI / rho`` [m^3/s^2] with a density drawn log-uniformly in [1e-3, 2e-2] kg/m. Ratios span
  the presets (silk 1e-4 to wire rope 1.67). The flexibilities are sampled *linearly* between
  f(wire) and f(silk): f is tabulated on a log grid of ratios with one batched settle and
  inverted by monotone interpolation; the label stored is the f actually measured.
* Augmentation (eq. in "GNN-based Flexibility Estimation"): ``p' = lambda (p + n)``, lambda
  uniform in [0.85, 1.0] per rope, n ~ N(0, 0.003 m) per coordinate, applied to the input points
  (origin at the clamp, so lambda scales about the gripper). It is applied on the fly in training.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

import numpy as np

from sim.flexibility import flexibility, project_to_gripper_plane
from sim.materials import (
    PRESET_STIFFNESS_RATIO_RANGE,
    PRESETS,
    SAMPLED_DENSITY_RANGE_KG_PER_M,
    SEGMENT_LENGTH_M,
    RopeMaterial,
)
from sim.statics import HangSpec, settle_hanging

DATASET_VERSION = 1
LABEL_PARTICLES, LABEL_GRASP = 20, 9
INPUT_PARTICLES, INPUT_GRASP = 40, 9
INPUT_FIRST = 20
"""0-based index of paper p_21, the first input particle; inputs are INPUT_FIRST..INPUT_PARTICLES-1."""
NUM_INPUT_POINTS = INPUT_PARTICLES - INPUT_FIRST
NUM_GRASP_SIDE_POINTS = INPUT_PARTICLES - INPUT_GRASP
"""Paper p_10..p_40 (0-based 9..39), grasp first: 31 points."""
OBSERVED_OFFSET = INPUT_FIRST - INPUT_GRASP
"""Row of paper p_21 in the grasp-side points: rows OBSERVED_OFFSET.. are the learned estimators' input."""
DEFAULT_BANK_SIZE = 400
AUG_SCALE_RANGE = (0.85, 1.0)
AUG_NOISE_STD_M = 0.003
DENSITY_RANGE_KG_PER_M = SAMPLED_DENSITY_RANGE_KG_PER_M
RATIO_RANGE = PRESET_STIFFNESS_RATIO_RANGE


@dataclasses.dataclass
class FlexDataset:
    """Inputs, labels and provenance of one collection run."""

    points_m: np.ndarray
    """(N, 20, 2) float32: paper p_21..p_40 of the n = 40 rope, [x, z] in the gripper plane [m]."""
    flexibility: np.ndarray
    """(N,) float32: label f [1/m] of eq. (2) on the n = 20 rope."""
    bend_stiffness_nm2: np.ndarray
    """(N,) EI [N m^2]."""
    linear_density_kg_per_m: np.ndarray
    """(N,) rho [kg/m]."""
    meta: dict


def clamp_points(positions_m: np.ndarray, grasp_index: int) -> np.ndarray:
    """World ropes (E, n, 3) -> gripper-plane [x, z] (E, n, 2), origin at the grasped particle."""
    return project_to_gripper_plane(positions_m, origin_m=np.asarray(positions_m)[:, grasp_index])


def settle_batched(specs: list[HangSpec], batch_size: int = 256, progress=None) -> np.ndarray:
    """Settle specs in batches of ``batch_size`` ropes (one batched simulation each); (E, n, 3) [m].

    ``progress(k)`` is called with the number of ropes finished after each batch.
    """
    out = []
    for start in range(0, len(specs), batch_size):
        out.append(settle_hanging(specs[start : start + batch_size]))
        if progress is not None:
            progress(len(out[-1]))
    return np.concatenate(out)


def _material(ratio: float, density: float) -> RopeMaterial:
    return RopeMaterial(float(ratio * density), float(density))


def label_flexibility(materials: list[RopeMaterial], batch_size: int = 256, progress=None) -> np.ndarray:
    """f [1/m] of each material's n = 20 rope grasped at particle 9 and settled (the label)."""
    specs = [HangSpec(m, LABEL_PARTICLES, LABEL_GRASP, 0.0, SEGMENT_LENGTH_M) for m in materials]
    pts = clamp_points(settle_batched(specs, batch_size, progress), LABEL_GRASP)
    return flexibility(pts, LABEL_GRASP)


def grasp_side_points(materials: list[RopeMaterial], batch_size: int = 256, progress=None) -> np.ndarray:
    """(E, 31, 2) [m]: p_10..p_40 of each material's n = 40 rope grasped at particle 9, grasp first."""
    specs = [HangSpec(m, INPUT_PARTICLES, INPUT_GRASP, 0.0, SEGMENT_LENGTH_M) for m in materials]
    pts = clamp_points(settle_batched(specs, batch_size, progress), INPUT_GRASP)
    return pts[:, INPUT_GRASP:]


def observed_points(materials: list[RopeMaterial], batch_size: int = 256, progress=None) -> np.ndarray:
    """Input (E, 20, 2) [m]: p_21..p_40 of each material's n = 40 rope grasped at particle 9."""
    return grasp_side_points(materials, batch_size, progress)[:, OBSERVED_OFFSET:]


@dataclasses.dataclass
class ReferenceBank:
    """Clean simulated n = 40 ropes and their labels (see the module docstring for its two uses)."""

    grasp_side_m: np.ndarray
    """(N, 31, 2) p_10..p_40 [m], gripper frame, grasp first, EI / rho increasing with the row."""
    flexibility: np.ndarray
    """(N,) label f [1/m] of eq. (2) on the n = 20 rope of the same material."""

    @property
    def points_m(self) -> np.ndarray:
        """(N, 20, 2) p_21..p_40 [m]: what the learned estimators read and d_pp compares."""
        return self.grasp_side_m[:, OBSERVED_OFFSET:]

    @property
    def grasp_flexibility(self) -> np.ndarray:
        """(N,) eq. (2) at the grasp of the n = 40 rope (p_10, p_11, p_13) [1/m]."""
        return flexibility(self.grasp_side_m, 0)


def reference_bank(size: int = DEFAULT_BANK_SIZE) -> ReferenceBank:
    """Clean n = 40 ropes with EI / rho log-spaced over the presets' range, and their labels."""
    if size < 2:
        raise ValueError(f"a reference bank of {size} ropes is too small; use at least 2")
    mats = [_material(r, 1e-2) for r in np.geomspace(*RATIO_RANGE, size)]
    return ReferenceBank(grasp_side_points(mats), label_flexibility(mats))


def flexibility_table(grid_size: int = 48) -> dict:
    """Label f [1/m] on a log grid of EI / rho over the presets' range (one batched settle).

    f decreases monotonically with the ratio; a RuntimeError says so if the simulation disagrees.
    """
    grid = np.geomspace(*RATIO_RANGE, grid_size)
    f = label_flexibility([_material(r, 1e-2) for r in grid])
    if not np.all(np.diff(f) < 0):
        raise RuntimeError(f"f(EI/rho) is not monotone on the grid: {np.round(f, 3).tolist()}")
    return {"ratio_grid": grid.tolist(), "f_grid": f.tolist()}


def ratios_for_flexibility(targets: np.ndarray, table: dict) -> np.ndarray:
    """EI / rho ratios whose label f is ``targets`` [1/m], by interpolating log ratio in ``table``."""
    f = np.asarray(table["f_grid"])
    return np.exp(np.interp(targets, f[::-1], np.log(table["ratio_grid"])[::-1]))


def collect(num_samples: int, seed: int, batch_size: int = 256, progress=None) -> FlexDataset:
    """Simulate ``num_samples`` ropes with linearly spaced flexibility (deterministic for ``seed``).

    ``progress(k)`` receives the number of ropes settled after each batch (2 settles per sample).
    """
    if num_samples < 2:
        raise ValueError(f"num_samples = {num_samples} is too small; collect at least 2 ropes")
    rng = np.random.default_rng(seed)
    table = flexibility_table()
    f_lo, f_hi = table["f_grid"][-1], table["f_grid"][0]
    ratios = ratios_for_flexibility(rng.uniform(f_lo, f_hi, num_samples), table)
    density = np.exp(rng.uniform(*np.log(DENSITY_RANGE_KG_PER_M), num_samples))
    materials = [_material(r, d) for r, d in zip(ratios, density)]
    labels = label_flexibility(materials, batch_size, progress)
    points = observed_points(materials, batch_size, progress)
    meta = {
        "version": DATASET_VERSION,
        "seed": int(seed),
        "num_samples": int(num_samples),
        "f_target_range_per_m": [f_lo, f_hi],
        "ratio_range_m3_per_s2": list(RATIO_RANGE),
        "density_range_kg_per_m": list(DENSITY_RANGE_KG_PER_M),
        "presets_spanned": {k: m.bend_stiffness_nm2 / m.linear_density_kg_per_m for k, m in PRESETS.items()},
        "label": {"particles": LABEL_PARTICLES, "grasp_index_0based": LABEL_GRASP},
        "input": {
            "particles": INPUT_PARTICLES,
            "grasp_index_0based": INPUT_GRASP,
            "points_0based": [INPUT_FIRST, INPUT_PARTICLES - 1],
        },
        "segment_length_m": SEGMENT_LENGTH_M,
        "clamp_angle_rad": 0.0,
        "table": table,
    }
    return FlexDataset(
        points.astype(np.float32),
        labels.astype(np.float32),
        np.array([m.bend_stiffness_nm2 for m in materials]),
        density,
        meta,
    )


def save_dataset(path, ds: FlexDataset) -> tuple[pathlib.Path, pathlib.Path]:
    """Write ``path`` (.npz arrays) and its ``.json`` metadata next to it; return both paths."""
    path = pathlib.Path(path).with_suffix(".npz")
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        path,
        points_m=ds.points_m,
        flexibility=ds.flexibility,
        bend_stiffness_nm2=ds.bend_stiffness_nm2,
        linear_density_kg_per_m=ds.linear_density_kg_per_m,
        meta=np.array(json.dumps(ds.meta)),
    )
    meta_path = path.with_suffix(".json")
    meta_path.write_text(json.dumps(ds.meta, indent=2) + "\n")
    return path, meta_path


def load_dataset(path) -> FlexDataset:
    """Read a dataset written by ``save_dataset``; errors name the file and what is wrong."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"flexibility dataset {path} does not exist; create it with `dlo flex collect`")
    try:
        with np.load(path) as z:
            arrays = {
                k: z[k] for k in ("points_m", "flexibility", "bend_stiffness_nm2", "linear_density_kg_per_m", "meta")
            }
        meta = json.loads(str(arrays.pop("meta")))
    except Exception as exc:
        raise ValueError(
            f"flexibility dataset {path} is unreadable ({exc}); recreate it with `dlo flex collect`"
        ) from exc
    if meta.get("version") != DATASET_VERSION:
        raise ValueError(
            f"flexibility dataset {path} has version {meta.get('version')!r}, this code reads "
            f"version {DATASET_VERSION}; recreate it with `dlo flex collect`"
        )
    return FlexDataset(meta=meta, **arrays)


def augment(
    points_m: np.ndarray, rng: np.random.Generator, scale_range=AUG_SCALE_RANGE, noise_std_m: float = AUG_NOISE_STD_M
) -> np.ndarray:
    """p' = lambda (p + n): lambda ~ U(scale_range) per rope, n ~ N(0, noise_std_m) per coordinate."""
    p = np.asarray(points_m)
    lam = rng.uniform(*scale_range, size=p.shape[:-2] + (1, 1))
    return (lam * (p + rng.normal(0.0, noise_std_m, size=p.shape))).astype(p.dtype)
