"""``dlo workbench``: the interactive viewer. Its arguments are ``workbench.app.cli``'s, which
``python -m workbench.app`` shares."""

from __future__ import annotations

from workbench.cli._shared import delegated

HELP = "run the interactive viser workbench (browse to http://127.0.0.1:8080)"


def register(sub) -> None:
    delegated(sub, "workbench", "workbench.app.cli", HELP)
