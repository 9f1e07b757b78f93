"""Backends behind one interface (base.py): ``sim`` (sim.py) and ``franka`` (franka.py)."""
