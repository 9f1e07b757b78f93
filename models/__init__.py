"""Learning: flexibility estimators, datasets, policy training and baselines.

Imports ``sim``, never ``workbench``. Flexibility (Table I): ``flex_data`` (simulated dataset and
augmentation), ``flex_estimators`` (Analytic, MLP, GNN; ``load_estimator``), ``flex_train``,
``flex_eval`` (held-out real-like set and d_pp). Insertion (Table II): ``insertion_policy`` (SB3's
vectorised env over ``sim.env``, the settings, shipped and exported policies; ``load_policy``),
``policy_train`` (SAC, ``TrainConfig``), ``policy_eval`` (Table II, the angle figure),
``visual_baselines`` (VB w/ f, VB w/o f), ``policy_ceiling`` (what any hand-built primitive
inserts) and ``twin_search`` (choosing the primitive by rollouts in perturbed twins of the scene).
"""


def load_estimator(kind: str = "gnn", path=None):
    """``models.flex_estimators.load_estimator``, imported lazily so ``import models`` loads no torch."""
    from models.flex_estimators import load_estimator as load

    return load(kind, path)


__all__ = ["load_estimator"]
