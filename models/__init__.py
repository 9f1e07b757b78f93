"""Learning: flexibility estimators, datasets, policy training and baselines.

Imports ``sim``, never ``workbench``. Flexibility (Table I): ``flex_data`` (simulated dataset and
augmentation), ``flex_estimators`` (Analytic, MLP, GNN; ``load_estimator``), ``flex_train``,
``flex_eval`` (held-out real-like set and d_pp). The policy issue has not landed yet.
"""



def load_estimator(kind: str = "gnn", path=None):
    """``models.flex_estimators.load_estimator``, imported lazily so ``import models`` loads no torch."""
    from models.flex_estimators import load_estimator as load

    return load(kind, path)


__all__ = ["load_estimator"]
