"""``dlo bridge``: the Franka bridge process. Its arguments are ``workbench.bridge.cli``'s, which
``python -m workbench.bridge`` shares (the bridge runs beside a real arm with nothing else)."""

from __future__ import annotations

from workbench.cli._shared import delegated

HELP = "run the Franka bridge process (sim backend by default, or a real arm via franky)"


def register(sub) -> None:
    delegated(sub, "bridge", "workbench.bridge.cli", HELP)
