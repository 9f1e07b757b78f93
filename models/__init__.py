"""Learning: flexibility estimators, datasets, policy training and baselines.

Imports ``sim``, never ``workbench``. Empty until the flexibility and policy issues land.
"""
