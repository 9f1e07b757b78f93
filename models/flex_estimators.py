"""The four flexibility estimators of Table I, their checkpoints, and ``load_estimator``.

Imports sim, torch and numpy; never workbench. Every estimator takes the observed rope as [x, z]
in the gripper plane [m], origin at the grasp (``models.flex_data`` documents the frame and
indices), in one of two forms, and returns f [1/m]:

* the 20 points paper p_21..p_40 (0-based particles 20..39 of the n = 40 rope grasped at particle
  9), shape (20, 2) or (B, 20, 2): what the learned estimators read;
* the 31 points paper p_10..p_40 with the grasp first (at the origin), shape (31, 2) or
  (B, 31, 2): the learned estimators read its last 20; the analytic estimator needs this form.

* ``analytic``: the paper's "theoretical flexibility using Eq. (2) and the state extracted from
  real images": eq. (2) at the grasp of the observed n = 40 rope (p_10, p_11, p_13). That number
  is not the label's quantity (the label rope is n = 20, grasped in the middle), so it is mapped to
  a label through the reference bank (``models.flex_data.reference_bank``): the label of the
  simulated n = 40 rope whose eq. (2) at the grasp is closest (interpolated between the two that
  bracket it), as the learned rows' estimates pick their closest simulated rope by label. No
  training; the bank is simulated on first use.
* ``mlp``: two linear layers, hidden size 8, ReLU between, on the 40 flattened coordinates.
* ``gnn``: four message-passing layers over the chain graph (edges |i - j| = 1), then mean pooling
  and a linear readout; trained with the augmentation. ``gnn-noaug``: the same, without it.
"""

from __future__ import annotations

import dataclasses
import functools
import pathlib

import numpy as np
import torch
from torch import nn

from models.flex_data import (
    DATASET_VERSION,
    NUM_GRASP_SIDE_POINTS,
    NUM_INPUT_POINTS,
    SEGMENT_LENGTH_M,
    ReferenceBank,
    reference_bank,
)
from sim.flexibility import flexibility

KINDS = ("analytic", "mlp", "gnn", "gnn-noaug")
TRAINED_KINDS = ("mlp", "gnn", "gnn-noaug")
CHECKPOINT_FORMAT = "dlo-flex-estimator"
CHECKPOINT_VERSION = 1
F_SCALE_PER_M = 1.0
"""Networks predict asinh(f / F_SCALE_PER_M), normalised; f itself is what ``predict`` returns."""
SHIPPED_DIR = pathlib.Path(__file__).resolve().parents[1] / "static" / "models"
"""Where the shipped checkpoints live: ``static/models/flex_<kind>.pt``."""


def shipped_checkpoint(kind: str) -> pathlib.Path:
    return SHIPPED_DIR / f"flex_{kind}.pt"


POINT_RANGE_M = 1.0
"""Largest |x| or |z| of an observed point [m]. p_10..p_40 lie at most 30 segments of 1.2 cm (0.36 m)
from the grasp, so anything beyond a metre is not this rope (millimetres, say)."""
GRASP_TOLERANCE_M = SEGMENT_LENGTH_M / 2
"""Largest distance of the first of 31 points from the origin [m]: farther than half a segment, it is
not the grasp p_10 (the points are tip first, or not in the frame whose origin is the grasp)."""


def validate_points(points_m) -> np.ndarray:
    """Return the points as a (B, 20, 2) or (B, 31, 2) float array, or raise ValueError saying what is wrong."""
    p = np.asarray(points_m, dtype=float)
    if p.ndim == 2:
        p = p[None]
    if p.ndim != 3 or p.shape[-1] != 2:
        raise ValueError(
            f"points must be [x, z] pairs of shape (n, 2) or (B, n, 2), n = {NUM_INPUT_POINTS} "
            f"or {NUM_GRASP_SIDE_POINTS}, got shape {p.shape}"
        )
    if p.shape[1] not in (NUM_INPUT_POINTS, NUM_GRASP_SIDE_POINTS):
        raise ValueError(
            f"need {NUM_INPUT_POINTS} points (paper p_21..p_40) or {NUM_GRASP_SIDE_POINTS} "
            f"(p_10..p_40, grasp first), 1.2 cm apart, got {p.shape[1]}"
        )
    if not np.all(np.isfinite(p)):
        raise ValueError("points contain NaN or infinite coordinates")
    if np.abs(p).max() > POINT_RANGE_M:
        raise ValueError(
            f"a point has a coordinate of {np.abs(p).max():.4g} m; give [x, z] in metres from the "
            f"grasp, each within +-{POINT_RANGE_M:g} m (the observed rope reaches 0.36 m)"
        )
    if p.shape[1] == NUM_GRASP_SIDE_POINTS:
        off = np.linalg.norm(p[:, 0], axis=-1).max()
        if off > GRASP_TOLERANCE_M:
            raise ValueError(
                f"the first of {NUM_GRASP_SIDE_POINTS} points must be the grasp p_10 at the origin "
                f"(0, 0), but it is {1e3 * off:.1f} mm from it; give p_10..p_40 with the grasp first "
                "in the frame whose origin is the grasp"
            )
    return p


def learned_input(points_m) -> np.ndarray:
    """The learned estimators' (B, 20, 2) p_21..p_40 from either form of ``validate_points``."""
    return validate_points(points_m)[:, -NUM_INPUT_POINTS:]


class ChainGNN(nn.Module):
    """Message passing on the rope's chain graph: h_i <- relu(A h_i + B mean_{|j-i|=1} h_j + c)."""

    def __init__(self, hidden: int = 32, layers: int = 4):
        super().__init__()
        dims = [2] + [hidden] * layers
        self.self_lin = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.nbr_lin = nn.ModuleList(nn.Linear(a, b, bias=False) for a, b in zip(dims[:-1], dims[1:]))
        self.readout = nn.Linear(hidden, 1)

    @staticmethod
    def neighbour_mean(h: torch.Tensor) -> torch.Tensor:
        """Mean over chain neighbours of each node, h (B, n, H); end nodes have one neighbour."""
        zero = torch.zeros_like(h[:, :1])
        total = torch.cat([zero, h[:, :-1]], 1) + torch.cat([h[:, 1:], zero], 1)
        degree = torch.full((h.shape[1], 1), 2.0, dtype=h.dtype)
        degree[0] = degree[-1] = 1.0
        return total / degree

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = x
        for lin_s, lin_n in zip(self.self_lin, self.nbr_lin):
            h = torch.relu(lin_s(h) + lin_n(self.neighbour_mean(h)))
        return self.readout(h.mean(1)).squeeze(-1)


class MLP(nn.Module):
    """Two linear layers with hidden size 8 (the paper's MLP baseline)."""

    def __init__(self, hidden: int = 8):
        super().__init__()
        self.net = nn.Sequential(nn.Flatten(), nn.Linear(2 * NUM_INPUT_POINTS, hidden), nn.ReLU(), nn.Linear(hidden, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x).squeeze(-1)


def build_network(kind: str, hidden: int) -> nn.Module:
    if kind == "mlp":
        return MLP(hidden)
    if kind in ("gnn", "gnn-noaug"):
        return ChainGNN(hidden)
    raise ValueError(f"unknown trainable estimator {kind!r}; choose one of {TRAINED_KINDS}")


@dataclasses.dataclass
class Normalisation:
    """Input and label scaling learnt from the training set (stored in the checkpoint)."""

    input_mean_m: list
    """[x, z] mean of the input coordinates [m]."""
    input_std_m: list
    """[x, z] standard deviation of the input coordinates [m]."""
    f_mean: float
    """Mean of the transformed label asinh(f / F_SCALE)."""
    f_std: float
    """Standard deviation of the transformed label."""

    def encode(self, f):
        """Label f [1/m] -> network target. asinh keeps stiff ropes (f ~ 0.1-2 1/m, whose shapes
        differ by centimetres) from drowning in the linear range up to ~200 1/m."""
        return (np.arcsinh(np.asarray(f, dtype=float) / F_SCALE_PER_M) - self.f_mean) / self.f_std

    def decode(self, z):
        return F_SCALE_PER_M * np.sinh(np.asarray(z, dtype=float) * self.f_std + self.f_mean)


class NetworkEstimator:
    """A trained network with numpy in/out: ``predict(points (20, 2) or (B, 20, 2)) -> f (B,)``."""

    def __init__(self, kind: str, net: nn.Module, norm: Normalisation, meta: dict):
        self.kind, self.net, self.norm, self.meta = kind, net.eval(), norm, meta
        self._mean = torch.tensor(norm.input_mean_m, dtype=torch.float32)
        self._std = torch.tensor(norm.input_std_m, dtype=torch.float32)

    def forward_normalised(self, points: torch.Tensor) -> torch.Tensor:
        """Normalised prediction on a (B, 20, 2) tensor [m] (used by training)."""
        return self.net((points - self._mean) / self._std)

    def predict(self, points_m) -> np.ndarray:
        p = torch.as_tensor(learned_input(points_m), dtype=torch.float32)
        with torch.inference_mode():
            z = self.forward_normalised(p)
        return self.norm.decode(z.numpy())

    def save(self, path) -> pathlib.Path:
        path = pathlib.Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save(
            {
                "format": CHECKPOINT_FORMAT,
                "format_version": CHECKPOINT_VERSION,
                "kind": self.kind,
                "normalisation": dataclasses.asdict(self.norm),
                "meta": self.meta,
                "state_dict": self.net.state_dict(),
            },
            path,
        )
        return path


ANALYTIC_BANK_SIZE = 48
"""Ropes of the bank the analytic estimator simulates when given none (about 2 s once per process);
between ropes it interpolates, so 48 ropes over four decades of EI / rho recover clean labels to
within 1 % (``tests/test_flex_pipeline.py``). ``dlo flex eval`` passes the evaluation set's bank."""


@functools.lru_cache(maxsize=2)
def _default_bank(size: int) -> ReferenceBank:
    return reference_bank(size)


class AnalyticEstimator:
    """Eq. (2) at the grasp (paper p_10, p_11, p_13) of the observed n = 40 rope, mapped to a label
    through ``bank`` (default: ``reference_bank(bank_size)``, simulated on first use, once per process).

    The mapping: the bank's ropes, ordered by EI / rho, have eq. (2) at their grasp and their label
    both decreasing; the observed value is placed between the two bank ropes that bracket it and
    the label interpolated there (log label linear in log eq. (2)), i.e. the label of the closest
    simulated rope refined between its neighbours. Beyond the bank's ends (eq. (2) above the
    floppiest rope's, or below the stiffest's, zero and negative included) it is the end rope's label.
    """

    kind = "analytic"

    def __init__(self, bank: ReferenceBank | None = None, bank_size: int = ANALYTIC_BANK_SIZE):
        self._bank, self.bank_size = bank, len(bank.flexibility) if bank is not None else bank_size
        self.meta = {"bank_size": self.bank_size}

    @property
    def bank(self) -> ReferenceBank:
        if self._bank is None:
            self._bank = _default_bank(self.bank_size)
        return self._bank

    @staticmethod
    def grasp_flexibility(points_m) -> np.ndarray:
        """Eq. (2) at the grasp of the observed rope [1/m] (before the mapping to a label)."""
        p = validate_points(points_m)
        if p.shape[1] != NUM_GRASP_SIDE_POINTS:
            raise ValueError(
                f"the analytic estimator needs the {NUM_GRASP_SIDE_POINTS} points p_10..p_40 with the "
                f"grasp first (eq. (2) at the grasp reads p_10, p_11, p_13); got {p.shape[1]} "
                f"(p_21..p_40, the learned estimators' input)"
            )
        return flexibility(p, 0)

    def predict(self, points_m) -> np.ndarray:
        """Label f [1/m] of the observed rope through the bank; NaN where eq. (2) is not finite."""
        f_grasp = self.grasp_flexibility(points_m)
        g, label = self.bank.grasp_flexibility[::-1], self.bank.flexibility[::-1].astype(float)
        if not (np.all(np.diff(g) > 0) and np.all(np.diff(label) > 0) and g[0] > 0):
            raise RuntimeError(
                "the reference bank's eq. (2) at the grasp and its labels are not both positive and "
                "monotone in EI / rho; re-simulate it (`dlo flex eval --make-set`)"
            )
        with np.errstate(invalid="ignore", divide="ignore"):
            x = np.log(np.clip(f_grasp, g[0], None))
        f = np.exp(np.interp(x, np.log(g), np.log(label)))
        return np.where(np.isfinite(f_grasp), f, np.nan)


def load_checkpoint(path, expected_kind: str | None = None) -> NetworkEstimator:
    """Load a checkpoint written by ``NetworkEstimator.save``; errors name the file and the problem."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"estimator checkpoint {path} does not exist; train one with `dlo flex train`")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ValueError(f"estimator checkpoint {path} is corrupt or not a torch file ({exc})") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"estimator checkpoint {path} is not a {CHECKPOINT_FORMAT} checkpoint")
    if ckpt.get("format_version") != CHECKPOINT_VERSION:
        raise ValueError(
            f"estimator checkpoint {path} has format version {ckpt.get('format_version')!r}; "
            f"this code reads version {CHECKPOINT_VERSION}"
        )
    kind = ckpt.get("kind")
    if expected_kind is not None and kind != expected_kind:
        raise ValueError(f"estimator checkpoint {path} holds a {kind!r} model, expected {expected_kind!r}")
    meta = ckpt.get("meta", {})
    if meta.get("dataset_version") != DATASET_VERSION:
        raise ValueError(
            f"estimator checkpoint {path} was trained on dataset version "
            f"{meta.get('dataset_version')!r}, this code uses version {DATASET_VERSION}; retrain it"
        )
    try:
        net = build_network(kind, int(meta["config"]["hidden"]))
        net.load_state_dict(ckpt["state_dict"])
        norm = Normalisation(**ckpt["normalisation"])
    except Exception as exc:
        raise ValueError(f"estimator checkpoint {path} does not match the {kind!r} network ({exc})") from exc
    return NetworkEstimator(kind, net, norm, meta)


def load_estimator(kind: str = "gnn", path=None):
    """The estimator ``kind`` (one of KINDS), from ``path`` or the shipped checkpoint; numpy in/out."""
    if kind == "analytic":
        return AnalyticEstimator()
    if kind not in TRAINED_KINDS:
        raise ValueError(f"unknown estimator {kind!r}; choose one of {KINDS}")
    return load_checkpoint(path if path is not None else shipped_checkpoint(kind), expected_kind=kind)
