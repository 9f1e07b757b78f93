"""``make gpu-bundle``: this package's dependencies packed for a GPU machine with no package index.

A GPU node that cannot reach a package index (a cluster's compute node, this project's device
machine: Python 3.12 with PyTorch, NumPy and SciPy, nothing else of ours) needs Warp, SB3 and
the rest carried in. This builds, on a machine that can download, one xz archive of those
distributions installed for the target Python, pruned of what never runs there (Warp's CPU
compiler, examples and tests; headers, CMake files and static libraries; every robot but the
Panda), split into parts no larger than ``--part-mb`` (the device machine takes 64 MiB a call),
and ``unpack.sh`` beside them. On the GPU machine: ``sh unpack.sh DIR`` with the parts in DIR,
then ``. /tmp/dlo-site/env.sh`` and run the checkout's commands with ``python3 -m
workbench.cli ...``. The site is appended after the interpreter's own (``sitecustomize``), so
the machine's torch and numpy stay those it has; ours only fill the gaps.

The versions are those installed in this virtual environment (what the tests ran with), so the
GPU runs the code the tests checked.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import pathlib
import shutil
import subprocess
import sys
import tempfile

DISTRIBUTIONS = (
    "warp-lang",
    "stable-baselines3",
    "gymnasium",
    "farama-notifications",
    "cloudpickle",
    "tqdm",
    # SB3's TensorBoard logs (training) and matplotlib (curves, Table II's figures)
    "tensorboard",
    "tensorboard-data-server",
    "absl-py",
    "markdown",
    "werkzeug",
    "markupsafe",
    "grpcio",
    "protobuf",
    "matplotlib",
    "contourpy",
    "cycler",
    "fonttools",
    "kiwisolver",
    "pyparsing",
    "python-dateutil",
    "six",
    # the arm's planner (`dlo bench search` with the plan check, the bridge): Pinocchio's cmeel stack
    "pin",
    "libpinocchio",
    "eigenpy",
    "coal",
    "libcoal",
    "cmeel",
    "cmeel-boost",
    "cmeel-assimp",
    "cmeel-console-bridge",
    "cmeel-octomap",
    "cmeel-qhull",
    "cmeel-tinyxml2",
    "cmeel-urdfdom",
    "cmeel-zlib",
    "example-robot-data",
    "pyzmq",
)
PLATFORMS = ("manylinux_2_28_x86_64", "manylinux_2_27_x86_64", "manylinux_2_17_x86_64", "manylinux2014_x86_64")
PRUNED = (
    "warp/bin/warp-clang.so",  # the CPU compiler: the GPU machine compiles with NVRTC
    "warp/examples",
    "warp/tests",
    "cmeel.prefix/include",
    "cmeel.prefix/lib/cmake",
    "cmeel.prefix/lib/pkgconfig",
    "cmeel.prefix/share/doc",
)
KEPT_ROBOT = "panda_description"
UNPACK = """#!/bin/sh
# Unpack the dlo-site parts found in DIR (default: this script's folder) into /tmp/dlo-site and
# write /tmp/dlo-site/env.sh, which appends that site after the interpreter's own.
set -e
dir="${1:-$(dirname "$0")}"
mkdir -p /tmp/dlo-site/site /tmp/dlo-site/boot
cat "$dir"/dlo-site.part* | xz -d | tar x -C /tmp/dlo-site/site
echo 'import site; site.addsitedir("/tmp/dlo-site/site")' > /tmp/dlo-site/boot/sitecustomize.py
echo 'export PYTHONPATH=/tmp/dlo-site/boot:$(pwd)${PYTHONPATH:+:$PYTHONPATH}' > /tmp/dlo-site/env.sh
echo "dlo-site unpacked: . /tmp/dlo-site/env.sh in the checkout, then python3 -m workbench.cli ..."
"""


def pinned(names=DISTRIBUTIONS) -> list[str]:
    """``name==version`` of this environment's installed versions (unpinned where not installed)."""
    out = []
    for name in names:
        try:
            out.append(f"{name}=={importlib.metadata.version(name)}")
        except importlib.metadata.PackageNotFoundError:
            out.append(name)
    return out


def prune(site: pathlib.Path) -> int:
    """Delete what never runs on the GPU machine; the bytes removed."""
    removed = 0
    doomed = [site / rel for rel in PRUNED]
    robots = site / "cmeel.prefix/share/example-robot-data/robots"
    if robots.is_dir():
        doomed += [p for p in robots.iterdir() if p.name != KEPT_ROBOT]
    doomed += list(site.rglob("*.a")) + list(site.rglob("__pycache__"))
    for path in doomed:
        if not path.exists():
            continue
        files = [path] if path.is_file() else [f for f in path.rglob("*") if f.is_file()]
        removed += sum(f.stat().st_size for f in files)
        shutil.rmtree(path) if path.is_dir() else path.unlink()
    return removed


def build(out: pathlib.Path, python_version: str, part_mb: int) -> list[pathlib.Path]:
    """Download, install for ``python_version``, prune, pack and split; the parts written."""
    out.mkdir(parents=True, exist_ok=True)
    for old in out.glob("dlo-site.part*"):
        old.unlink()
    platform_flags = [flag for p in PLATFORMS for flag in ("--platform", p)]
    with tempfile.TemporaryDirectory(prefix="dlo-gpu-bundle-") as tmp:
        site = pathlib.Path(tmp) / "site"
        subprocess.run(
            [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--only-binary=:all:"]
            + ["--python-version", python_version, *platform_flags, "--target", str(site), *pinned()],
            check=True,
        )
        removed = prune(site)
        archive = pathlib.Path(tmp) / "dlo-site.tar.xz"
        tar = subprocess.Popen(["tar", "cf", "-", "-C", str(site), "."], stdout=subprocess.PIPE)
        with archive.open("wb") as f:
            subprocess.run(["xz", "-T0", "-9"], stdin=tar.stdout, stdout=f, check=True)
        if tar.wait() != 0:
            raise RuntimeError("tar failed while packing the site")
        data, size = archive.read_bytes(), part_mb * 1_000_000
        parts = []
        for k, start in enumerate(range(0, len(data), size)):
            part = out / f"dlo-site.part{k:02d}"
            part.write_bytes(data[start : start + size])
            parts.append(part)
    (out / "unpack.sh").write_text(UNPACK)
    print(
        f"{len(parts)} part(s), {len(data) / 1e6:.1f} MB in all ({removed / 1e6:.0f} MB pruned), and unpack.sh "
        f"in {out}: carry each part to the GPU machine, then `sh unpack.sh DIR` there"
    )
    return parts


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m workbench.gpu_bundle", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default=".gpu", help="folder of the parts and unpack.sh (default .gpu, git-ignored)")
    p.add_argument("--python-version", default="3.12", help="the GPU machine's Python (default 3.12)")
    p.add_argument("--part-mb", type=int, default=60, help="largest part [MB] (default 60)")
    args = p.parse_args(argv)
    build(pathlib.Path(args.out), args.python_version, args.part_mb)
    return 0


if __name__ == "__main__":
    sys.exit(main())
