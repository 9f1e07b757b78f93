"""``make gpu-bundle`` (workbench.gpu_bundle): the pruning keeps what runs on a GPU machine and
drops what never does; the versions carried are the ones installed here."""

from __future__ import annotations

import importlib.metadata

from workbench.gpu_bundle import DISTRIBUTIONS, pinned, prune


def _touch(root, rel: str, size: int = 10) -> None:
    path = root / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"x" * size)


def test_prune_drops_the_cpu_compiler_headers_and_other_robots_and_keeps_the_panda(tmp_path):
    kept = [
        "warp/__init__.py",
        "warp/bin/warp.so",  # the runtime, which CUDA needs
        "cmeel.prefix/lib/libpinocchio_default.so",
        "cmeel.prefix/share/example-robot-data/robots/panda_description/urdf/panda.urdf",
        "example_robot_data-6.0.0.dist-info/RECORD",
    ]
    dropped = [
        "warp/bin/warp-clang.so",
        "warp/examples/a.py",
        "warp/tests/b.py",
        "cmeel.prefix/include/pinocchio/a.hpp",
        "cmeel.prefix/lib/cmake/x.cmake",
        "cmeel.prefix/lib/libboost_x.a",
        "cmeel.prefix/share/example-robot-data/robots/talos_data/urdf/talos.urdf",
        "warp/__pycache__/x.pyc",
    ]
    for rel in kept + dropped:
        _touch(tmp_path, rel)
    assert prune(tmp_path) == 10 * len(dropped)
    assert all((tmp_path / rel).is_file() for rel in kept)
    assert not any((tmp_path / rel).exists() for rel in dropped)


def test_the_bundle_carries_the_versions_the_tests_run_with():
    pins = dict(p.split("==") for p in pinned())
    assert pins["warp-lang"] == importlib.metadata.version("warp-lang")
    assert pins["stable-baselines3"] == importlib.metadata.version("stable-baselines3")
    assert "torch" not in DISTRIBUTIONS and "numpy" not in DISTRIBUTIONS  # the GPU machine's own stay
