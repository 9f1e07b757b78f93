"""The ``dlo`` command line: one entry point, one module per command group.

Each module here registers its group the same way, ``register(subparsers)``, using the helpers of
``_shared`` (``command``, ``group``, ``delegated``): ``app`` (``dlo workbench``), ``sim``, ``flex``,
``policy``, ``reproduce``, ``perceive``, ``bench``, ``bridge`` and ``trial``. A group's arguments
live in its module, except where another entry point shares them: ``dlo workbench`` and
``python -m workbench.app`` take ``workbench.app.cli``'s, ``dlo bridge`` and
``python -m workbench.bridge`` take ``workbench.bridge.cli``'s, ``dlo bench workbench`` takes
``workbench.app.bench``'s.

Runners import their implementation lazily, so ``dlo --help`` stays quick and a missing optional
part (the real-robot extra, say) only affects the command that needs it.
"""

from __future__ import annotations

import argparse
import sys

from workbench.cli import app, bench, bridge, flex, perceive, policy, reproduce, sim, trial

GROUPS = (app, sim, flex, policy, reproduce, perceive, bench, bridge, trial)
"""The command groups in the order ``dlo --help`` lists them."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dlo", description="DLO insertion workbench: simulation, learning, robot bridge and UI."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    for module in GROUPS:
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as exc:  # invalid parameters or paths: the message names them
        print(f"dlo {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # an output path that is a file where a folder goes (or the reverse), unwritable
        where = f": {exc.filename}" if exc.filename else ""
        print(
            f"dlo {args.command}: error: {exc.strerror or exc}{where}; choose another path "
            "(an output folder must not be a file, an output file not a folder)",
            file=sys.stderr,
        )
        return 2
