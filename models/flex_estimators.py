"""The four flexibility estimators of Table I, their checkpoints, and ``load_estimator``.

Imports sim, torch and numpy; never workbench. Every estimator takes the observed paper p_21..p_40
(0-based particles 20..39 of the n = 40 rope grasped at particle 9) as [x, z] in the gripper plane
[m], origin at the grasp, shape (20, 2) or (B, 20, 2), and returns f [1/m] (``models.flex_data``
documents the frame and indices).

* ``analytic``: eq. (2) applied to the observed points themselves, at their first particle
  (p_21, p_22, p_24): the "local DLO state only" baseline of the paper; no training.
* ``mlp``: two linear layers, hidden size 8, ReLU between, on the 40 flattened coordinates.
* ``gnn``: four message-passing layers over the chain graph (edges |i - j| = 1), then mean pooling
  and a linear readout; trained with the augmentation. ``gnn-noaug``: the same, without it.
"""

from __future__ import annotations

import dataclasses
import pathlib

import numpy as np
import torch
from torch import nn

from sim.flexibility import flexibility
from models.flex_data import DATASET_VERSION, NUM_INPUT_POINTS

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
"""Largest |x| or |z| of an observed point [m]. p_21..p_40 lie 11 to 30 segments of 1.2 cm (at most
0.36 m) from the grasp, so anything beyond a metre is not this rope (millimetres, say)."""


def validate_points(points_m) -> np.ndarray:
    """Return the points as a (B, 20, 2) float array, or raise ValueError saying what is wrong."""
    p = np.asarray(points_m, dtype=float)
    if p.ndim == 2:
        p = p[None]
    if p.ndim != 3 or p.shape[-1] != 2:
        raise ValueError(f"points must be [x, z] pairs of shape (20, 2) or (B, 20, 2), got shape {p.shape}")
    if p.shape[1] != NUM_INPUT_POINTS:
        raise ValueError(f"need exactly {NUM_INPUT_POINTS} points (paper p_21..p_40, 1.2 cm apart), "
                         f"got {p.shape[1]}")
    if not np.all(np.isfinite(p)):
        raise ValueError("points contain NaN or infinite coordinates")
    if np.abs(p).max() > POINT_RANGE_M:
        raise ValueError(f"a point has a coordinate of {np.abs(p).max():.4g} m; give [x, z] in metres from the "
                         f"grasp, each within +-{POINT_RANGE_M:g} m (the observed rope reaches 0.36 m)")
    return p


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
        self.net = nn.Sequential(nn.Flatten(), nn.Linear(2 * NUM_INPUT_POINTS, hidden), nn.ReLU(),
                                 nn.Linear(hidden, 1))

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
        p = torch.as_tensor(validate_points(points_m), dtype=torch.float32)
        with torch.inference_mode():
            z = self.forward_normalised(p)
        return self.norm.decode(z.numpy())

    def save(self, path) -> pathlib.Path:
        path = pathlib.Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save({"format": CHECKPOINT_FORMAT, "format_version": CHECKPOINT_VERSION, "kind": self.kind,
                    "normalisation": dataclasses.asdict(self.norm), "meta": self.meta,
                    "state_dict": self.net.state_dict()}, path)
        return path


class AnalyticEstimator:
    """Eq. (2) on the observed points at their first particle (paper p_21, p_22, p_24)."""

    kind = "analytic"
    meta: dict = {}

    def predict(self, points_m) -> np.ndarray:
        return flexibility(validate_points(points_m), 0)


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
        raise ValueError(f"estimator checkpoint {path} has format version {ckpt.get('format_version')!r}; "
                         f"this code reads version {CHECKPOINT_VERSION}")
    kind = ckpt.get("kind")
    if expected_kind is not None and kind != expected_kind:
        raise ValueError(f"estimator checkpoint {path} holds a {kind!r} model, expected {expected_kind!r}")
    meta = ckpt.get("meta", {})
    if meta.get("dataset_version") != DATASET_VERSION:
        raise ValueError(f"estimator checkpoint {path} was trained on dataset version "
                         f"{meta.get('dataset_version')!r}, this code uses version {DATASET_VERSION}; retrain it")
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
