"""What every command group of ``dlo`` registers with: a command, a group of commands, a command
whose arguments live in another package, and the one-JSON-object-or-lines output."""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from collections.abc import Callable


def command(
    sub,
    name: str,
    add_arguments: Callable[[argparse.ArgumentParser], None],
    run: Callable[[argparse.Namespace], int],
    help_text: str,
    description: str | None = None,
) -> argparse.ArgumentParser:
    """``dlo [GROUP] NAME``: a parser filled by ``add_arguments``, run by ``run(args) -> exit code``;
    its --help shows ``description`` (default: ``help_text``)."""
    p = sub.add_parser(name, help=help_text, description=help_text if description is None else description)
    add_arguments(p)
    p.set_defaults(func=run)
    return p


def group(sub, name: str, help_text: str):
    """``dlo NAME CMD``: the subparsers that the group's commands are added to."""
    return sub.add_parser(name, help=help_text).add_subparsers(dest=f"{name}_command", required=True)


def delegated(sub, name: str, module: str, help_text: str) -> None:
    """A command whose ``add_arguments`` and ``run`` live in ``module`` because another entry point
    (``python -m workbench.app``, ``python -m workbench.bridge``) shares them. When it cannot be
    imported (a missing optional part), only this command says so; the rest of the CLI works."""
    try:
        impl = importlib.import_module(module)
    except ImportError as exc:

        def missing(_args, exc=exc):
            print(f"dlo {name}: unavailable ({exc}); reinstall with: pip install -e .", file=sys.stderr)
            return 2

        sub.add_parser(name, help=help_text, description=help_text).set_defaults(func=missing)
        return
    command(sub, name, impl.add_arguments, impl.run, help_text)


def print_json_or_table(obj: dict, as_json: bool, lines: list[str]) -> None:
    """With --json exactly one strict JSON object (no NaN or Infinity) on stdout, else ``lines``."""
    print(json.dumps(obj, allow_nan=False) if as_json else "\n".join(lines))


def at_least(low: int):
    """An argparse type: a whole number of at least ``low`` (a count: epochs, repeats, workers)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"{text} is below {low}: give a whole number of at least {low}")
        return value

    parse.__name__ = f"whole number >= {low}"
    return parse


def positive_float(text: str) -> float:
    """An argparse type: a finite number above zero (a time budget, a rate)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (value > 0.0 and value < float("inf")):
        raise argparse.ArgumentTypeError(f"{text} is not above zero: give a positive number")
    return value


def positive_ints(text: str) -> list[int]:
    """An argparse type: comma-separated whole numbers, each at least 1 (batch sizes)."""
    parts = [t for t in text.split(",") if t.strip()]
    if not parts:
        raise argparse.ArgumentTypeError(f"{text!r} names no number: give e.g. 1,64,1024")
    return [at_least(1)(t.strip()) for t in parts]


def warp_device_refusal(device: str | None) -> str | None:
    """Why Warp cannot simulate on ``device`` on this machine (None if it can), with the fix."""
    if device in (None, "cpu"):
        return None
    if not str(device).startswith("cuda"):
        return f"--device {device}: choose cpu or cuda:N"
    import warp as wp

    wp.config.quiet = True
    if not wp.is_cuda_available():
        return f"--device {device}, but Warp finds no CUDA GPU on this machine: use --device cpu (the default)"
    try:
        wp.get_device(device)
    except Exception as exc:  # an index beyond the machine's GPUs
        return f"--device {device}: {exc} (this machine has {wp.get_cuda_device_count()} CUDA device(s))"
    return None
