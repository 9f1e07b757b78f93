"""Training the flexibility estimators on a ``models.flex_data`` dataset (loss log, curve, checkpoint).

Imports sim (through models), torch, numpy and matplotlib (Agg); never workbench.
The loss is the mean squared error of the normalised asinh(f / 1 m^-1) (see
``models.flex_estimators.Normalisation``). Augmented kinds (``gnn``, ``mlp``)
draw a fresh ``p' = lambda (p + n)`` for every rope in every epoch; ``gnn-noaug`` sees the clean
simulated points. A fixed 10 % of the ropes is held out for the validation loss.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

import numpy as np
import torch

from models.flex_data import DATASET_VERSION, FlexDataset, augment
from models.flex_estimators import F_SCALE_PER_M, TRAINED_KINDS, NetworkEstimator, Normalisation, build_network


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Hyper-parameters of one training run (saved in the checkpoint)."""

    kind: str = "gnn"
    """Estimator: mlp, gnn or gnn-noaug."""
    epochs: int = 150
    """Passes over the training ropes."""
    batch_size: int = 64
    """Ropes per gradient step."""
    learning_rate: float = 3e-3
    """Adam step size (cosine-annealed to zero)."""
    hidden: int | None = None
    """Hidden width; None = 8 for mlp (the paper's), 32 for the GNNs."""
    val_fraction: float = 0.1
    """Share of ropes held out for the validation loss."""
    seed: int = 0
    """Seeds the split, the initialisation and the augmentation."""

    @property
    def augmented(self) -> bool:
        return self.kind != "gnn-noaug"

    def resolved_hidden(self) -> int:
        return self.hidden if self.hidden is not None else (8 if self.kind == "mlp" else 32)


@dataclasses.dataclass
class TrainResult:
    estimator: NetworkEstimator
    train_loss: list
    val_loss: list


def train(ds: FlexDataset, config: TrainConfig, progress=None) -> TrainResult:
    """Train ``config.kind`` on ``ds``; ``progress(epoch, train_loss, val_loss)`` after each epoch."""
    if config.kind not in TRAINED_KINDS:
        raise ValueError(f"cannot train {config.kind!r}; choose one of {TRAINED_KINDS}")
    rng = np.random.default_rng(config.seed)
    torch.manual_seed(config.seed)
    n = len(ds.flexibility)
    order = rng.permutation(n)
    n_val = max(1, int(round(config.val_fraction * n)))
    val_idx, train_idx = order[:n_val], order[n_val:]
    x_train, f_train = ds.points_m[train_idx], ds.flexibility[train_idx]
    t_train = np.arcsinh(f_train / F_SCALE_PER_M)
    norm = Normalisation(
        x_train.reshape(-1, 2).mean(0).tolist(),
        x_train.reshape(-1, 2).std(0).tolist(),
        float(t_train.mean()),
        float(t_train.std()) or 1.0,
    )
    meta = {
        "config": {**dataclasses.asdict(config), "hidden": config.resolved_hidden()},
        "dataset_version": DATASET_VERSION,
        "dataset_seed": ds.meta.get("seed"),
        "dataset_samples": n,
    }
    est = NetworkEstimator(config.kind, build_network(config.kind, config.resolved_hidden()), norm, meta)
    net = est.net.train()
    opt = torch.optim.Adam(net.parameters(), lr=config.learning_rate)
    steps_per_epoch = int(np.ceil(len(train_idx) / config.batch_size))
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=config.epochs * steps_per_epoch)
    z_train = torch.tensor(norm.encode(f_train), dtype=torch.float32)
    x_val = torch.tensor(ds.points_m[val_idx], dtype=torch.float32)
    z_val = torch.tensor(norm.encode(ds.flexibility[val_idx]), dtype=torch.float32)
    train_log, val_log = [], []
    for epoch in range(config.epochs):
        x_epoch = augment(x_train, rng) if config.augmented else x_train
        x_epoch = torch.tensor(x_epoch, dtype=torch.float32)
        perm = torch.from_numpy(rng.permutation(len(train_idx)))
        total = 0.0
        net.train()
        for start in range(0, len(perm), config.batch_size):
            b = perm[start : start + config.batch_size]
            loss = torch.mean((est.forward_normalised(x_epoch[b]) - z_train[b]) ** 2)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            total += float(loss.detach()) * len(b)
        net.eval()
        with torch.no_grad():
            val = float(torch.mean((est.forward_normalised(x_val) - z_val) ** 2))
        train_log.append(total / len(perm))
        val_log.append(val)
        if progress is not None:
            progress(epoch, train_log[-1], val)
    net.eval()
    return TrainResult(est, train_log, val_log)


def write_training_outputs(result: TrainResult, out_dir, checkpoint_path=None) -> dict:
    """Write the checkpoint, the loss log (JSON) and the training curve (PNG); return their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    kind = result.estimator.kind
    ckpt = result.estimator.save(checkpoint_path or out_dir / f"flex_{kind}.pt")
    log_path = out_dir / f"flex_{kind}_losses.json"
    log_path.write_text(
        json.dumps(
            {"kind": kind, "train_loss": result.train_loss, "val_loss": result.val_loss, "meta": result.estimator.meta}
        )
        + "\n"
    )
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.semilogy(result.train_loss, label="train")
    ax.semilogy(result.val_loss, label="validation")
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE of normalised asinh f")
    ax.set_title(f"flexibility estimator: {kind}")
    ax.legend()
    fig.tight_layout()
    png = out_dir / f"flex_{kind}_curve.png"
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return {"checkpoint": str(ckpt), "loss_log": str(log_path), "curve": str(png)}
