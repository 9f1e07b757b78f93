"""The `dlo` commands a researcher scripts against: one JSON object on stdout, clear errors."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

DLO = [sys.executable, "-m", "workbench.cli"]


def _dlo(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(DLO + list(args), capture_output=True, text=True, timeout=600)


def test_sim_hang_prints_the_static_shape_as_json():
    out = _dlo(
        "sim",
        "hang",
        "--bend-stiffness",
        "1e-4",
        "--linear-density",
        "0.01",
        "--particles",
        "30",
        "--grasp-index",
        "5",
        "--clamp-angle",
        "0.3",
        "--json",
    )
    assert out.returncode == 0, out.stderr
    points = np.array(json.loads(out.stdout)["points"])
    assert points.shape == (25, 2)
    np.testing.assert_allclose(points[0], [0.0, 0.0], atol=1e-7)
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    np.testing.assert_allclose(seg, 0.012, rtol=0.01)  # inextensible, and in the clamp's plane
    assert points[1, 1] < 0 and points[1, 0] > 0  # leaves the clamp tilted down along +x
    assert points[-1, 1] < points[1, 1]  # and sags under gravity


def test_sim_hang_refuses_bad_parameters_with_the_range():
    out = _dlo("sim", "hang", "--bend-stiffness", "-1", "--linear-density", "0.01", "--json")
    assert out.returncode == 2
    assert "bend_stiffness_nm2" in out.stderr and "valid range" in out.stderr
    assert out.stdout == ""


@pytest.mark.parametrize(
    "args, words",
    [
        (["--particles", "400"], "particles = 400 is outside the valid range [3, 80]"),
        (["--substeps", "1000000000"], "substeps = 1000000000 is outside the valid range [1, 32]"),
        (["--linear-density", "1", "--stretch-compliance", "1"], "stretch_compliance_m_per_n = 1 m/N would stretch"),
    ],
)
def test_sim_hang_refuses_what_cannot_settle_in_one_line_at_once(args, words):
    """400 particles and a rubber band of 1 m/N gave RuntimeError tracebacks, 1e9 substeps ran forever."""
    out = subprocess.run(
        DLO + ["sim", "hang", "--bend-stiffness", "1e-9", "--linear-density", "0.01", *args],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert out.returncode == 2 and words in out.stderr, out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and out.stdout == ""


def test_sim_hang_settles_a_chain_like_rope_by_default():
    """EI 1e-9 N m^2 on 1 kg/m never came to rest at the former default of 2 substeps."""
    out = _dlo("sim", "hang", "--bend-stiffness", "1e-9", "--linear-density", "1", "--json")
    assert out.returncode == 0, out.stderr
    points = np.array(json.loads(out.stdout)["points"])
    assert np.abs(points[-1, 0]) < 0.02 and points[-1, 1] < -0.3  # hangs straight down from the clamp


@pytest.mark.slow
def test_bench_sim_reports_one_entry_per_configuration():
    out = _dlo("bench", "sim", "--envs", "1,2", "--device", "cpu", "--repeats", "1", "--json")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert [r["envs"] for r in result["results"]] == [1, 2]
    for r in result["results"]:
        assert r["device"] == "cpu" and r["rollouts_per_s"] > 0 and r["sim_seconds_per_s"] > 0
        assert r["diverged"] == 0 and r["max_stretch_ratio"] < 1.02


def test_every_command_group_is_one_module_of_workbench_cli_registered_the_same_way():
    """One package, one module per group, each with register(subparsers); no CLI module elsewhere."""
    import pathlib
    import pkgutil

    import workbench.cli as cli

    modules = {m.name for m in pkgutil.iter_modules(cli.__path__) if not m.name.startswith("_")}
    assert modules == {g.__name__.rsplit(".", 1)[1] for g in cli.GROUPS}
    assert all(callable(g.register) for g in cli.GROUPS)
    top = pathlib.Path(cli.__file__).resolve().parent.parent
    assert not sorted(top.glob("*_cli.py")) and not (top / "reproduce.py").exists()


def test_every_command_has_a_runner_and_a_help():
    import argparse

    from workbench.cli import build_parser

    def leaves(parser, path, func=None):
        """(command, parser, runner) of every command; `dlo perceive render` runs `dlo perceive`'s."""
        func = parser.get_default("func") or func
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs or not subs[0].required:  # `dlo perceive` runs without a subcommand too
            yield " ".join(path), parser, func
        for a in subs:
            for name, child in a.choices.items():
                yield from leaves(child, path + [name], func)

    found = {name: (parser, func) for name, parser, func in leaves(build_parser(), [])}
    assert {
        "workbench",
        "sim hang",
        "flex train",
        "policy reach",
        "reproduce",
        "perceive",
        "perceive render",
        "bench sim",
        "bench workbench",
        "bridge",
        "trial",
    } <= set(found)
    for name, (parser, func) in found.items():
        assert callable(func), name
        assert parser.format_help().startswith(f"usage: dlo {name}"), name


@pytest.mark.slow
@pytest.mark.parametrize(
    "args, message",
    [  # each once ended in a traceback, or ran on with a meaningless value (QA of session 18)
        (["bench", "sim", "--envs", "1", "--repeats", "0"], "--repeats: 0 is below 1"),
        (["bench", "sim", "--envs", ","], "names no number"),
        (["flex", "train", "--epochs", "0"], "--epochs: 0 is below 1"),
        (["flex", "train", "--batch-size", "0"], "--batch-size: 0 is below 1"),
        (["flex", "bench", "--batches", "0"], "--batches: 0 is below 1"),
        (["policy", "train", "--episodes", "0"], "--episodes) = 0"),
        (["policy", "train", "--eval-episodes", "0"], "--eval-episodes) = 0"),
        (["policy", "train", "--updates-per-episode", "-1"], "updates_per_episode = -1"),
        (["reproduce", "--quick", "--parallel", "0"], "--parallel: 0 is below 1"),
        (["bench", "search", "--budget-s", "-1"], "--budget-s: -1 is not above zero"),
        (["policy", "eval", "--from-log", "x.jsonl"], "--from-log summarises a twin-search log"),
        (["policy", "reach", "--uniform", "--policy", "x.pt"], "one of them"),
        (
            ["policy", "export", "static/models/policies/arm_theta-rand_flex-true_seed-1.pt"],
            "already an exported policy",
        ),
        (["policy", "ceiling", "--model", "static/models/policies/paper_theta-rand_flex-true_seed-1.pt"], "layout"),
        (["bridge", "--port", "-1"], "--port -1 is not a port"),
        (["bridge", "--state-rate", "0"], "--state-rate 0.0 must be a positive number"),
        (["bridge", "--workspace", "1", "1", "1", "0", "0", "0"], "each minimum must lie below its maximum"),
    ],
)
def test_bad_numbers_options_and_files_get_one_clear_line_and_no_traceback(args, message):
    out = _dlo(*args)
    assert out.returncode == 2, (out.returncode, out.stderr[-2000:])
    assert message in out.stderr and "Traceback" not in out.stderr, out.stderr[-2000:]


@pytest.mark.parametrize("command", ["perceive render --out {file}", "flex collect --samples 4 --out {file}/set.npz"])
def test_an_output_folder_that_is_a_file_is_a_clear_error(tmp_path, command):
    taken = tmp_path / "taken"
    taken.write_text("x")
    out = _dlo(*command.format(file=taken).split())
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr[-2000:]
    assert "choose another path" in out.stderr and str(taken) in out.stderr
    assert taken.read_text() == "x"  # and it is left as it was


@pytest.mark.parametrize(
    "args",
    [
        ["bench", "search", "--device", "cuda:0"],
        ["sim", "hang", "--bend-stiffness", "1e-4", "--linear-density", "0.01", "--device", "cuda:0"],
    ],
)
def test_a_gpu_device_on_a_machine_without_one_names_the_fix(args):
    import warp as wp

    wp.config.quiet = True
    if wp.is_cuda_available():
        pytest.skip("this machine has a CUDA GPU")
    out = _dlo(*args)
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr[-2000:]
    assert "finds no CUDA GPU on this machine: use --device cpu" in out.stderr
