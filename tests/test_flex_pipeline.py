"""Flexibility data, estimators, checkpoints and the `dlo flex` runners (tiny sizes)."""

import argparse
import json

import numpy as np
import pytest
import torch

from models import flex_data
from models.flex_data import augment, collect, load_dataset, save_dataset
from models.flex_estimators import AnalyticEstimator, load_checkpoint, load_estimator, validate_points
from models.flex_train import TrainConfig, train
from workbench.cli import flex as flex_cli


@pytest.fixture(scope="module")
def tiny_dataset():
    return collect(24, seed=3)


def _args(adder, argv):
    p = argparse.ArgumentParser()
    adder(p)
    return p.parse_args(argv)


def test_collection_is_deterministic_for_a_seed_and_labels_span_the_presets(tiny_dataset):
    again = collect(24, seed=3)
    np.testing.assert_array_equal(tiny_dataset.points_m, again.points_m)
    np.testing.assert_array_equal(tiny_dataset.flexibility, again.flexibility)
    assert tiny_dataset.points_m.shape == (24, 20, 2)
    lo, hi = tiny_dataset.meta["f_target_range_per_m"]
    assert lo < 2.0 < 100.0 < hi
    assert np.all((tiny_dataset.flexibility > lo - 1) & (tiny_dataset.flexibility < hi + 1))
    assert not np.array_equal(collect(24, seed=4).flexibility, tiny_dataset.flexibility)


def test_dataset_round_trip_keeps_arrays_and_metadata(tiny_dataset, tmp_path):
    npz, meta = save_dataset(tmp_path / "d.npz", tiny_dataset)
    back = load_dataset(npz)
    np.testing.assert_array_equal(back.points_m, tiny_dataset.points_m)
    assert json.loads(meta.read_text())["seed"] == 3 and back.meta["version"] == flex_data.DATASET_VERSION


def test_dataset_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.npz"):
        load_dataset(tmp_path / "nope.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="bad.npz.*unreadable"):
        load_dataset(bad)


def test_augmentation_statistics():
    rng = np.random.default_rng(0)
    p = np.ones((4000, 20, 2))
    out = augment(np.zeros_like(p), rng)
    assert abs(out.std() - 0.003 * np.sqrt(np.mean(np.linspace(0.85, 1, 1001) ** 2))) < 1e-4
    scaled = augment(p, rng, noise_std_m=0.0)
    lam = scaled[:, 0, 0]
    assert lam.min() >= 0.85 and lam.max() <= 1.0 and abs(lam.mean() - 0.925) < 0.005
    assert np.allclose(scaled, lam[:, None, None])  # one lambda per rope


def test_input_points_are_paper_p21_to_p40_relative_to_the_grasp(tiny_dataset):
    # p_21 is 11 segments from the grasp p_10: within 11 * 1.2 cm of the clamp
    dist = np.linalg.norm(tiny_dataset.points_m[:, 0], axis=-1)
    assert np.all(dist <= 11 * 0.012 + 1e-4) and np.all(dist > 0.05)


def test_short_training_lowers_the_loss_and_checkpoint_round_trips(tiny_dataset, tmp_path):
    res = train(tiny_dataset, TrainConfig(kind="gnn", epochs=15, batch_size=8))
    assert res.train_loss[-1] < res.train_loss[0]
    path = res.estimator.save(tmp_path / "g.pt")
    back = load_checkpoint(path, expected_kind="gnn")
    x = tiny_dataset.points_m[:5]
    np.testing.assert_allclose(back.predict(x), res.estimator.predict(x), rtol=1e-6)
    assert back.meta["config"]["hidden"] == 32 and back.meta["dataset_version"] == flex_data.DATASET_VERSION


def test_checkpoint_errors_name_file_and_problem(tiny_dataset, tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        load_checkpoint(tmp_path / "missing.pt")
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"\x00garbage")
    with pytest.raises(ValueError, match="corrupt.pt.*corrupt"):
        load_checkpoint(corrupt)
    est = train(tiny_dataset, TrainConfig(kind="mlp", epochs=1)).estimator
    path = est.save(tmp_path / "m.pt")
    with pytest.raises(ValueError, match="m.pt.*'mlp'.*expected 'gnn'"):
        load_checkpoint(path, expected_kind="gnn")
    ckpt = torch.load(path, weights_only=True)
    ckpt["meta"]["dataset_version"] = 999
    torch.save(ckpt, tmp_path / "old.pt")
    with pytest.raises(ValueError, match="old.pt.*dataset version 999"):
        load_checkpoint(tmp_path / "old.pt")
    ckpt["meta"]["dataset_version"] = flex_data.DATASET_VERSION
    ckpt["meta"]["config"]["hidden"] = 16
    torch.save(ckpt, tmp_path / "shape.pt")
    with pytest.raises(ValueError, match="shape.pt.*does not match"):
        load_checkpoint(tmp_path / "shape.pt")
    with pytest.raises(ValueError, match="unknown estimator"):
        load_estimator("cnn")


def test_point_validation_says_what_is_wrong():
    with pytest.raises(ValueError, match=r"need 20 points \(paper p_21..p_40\) or 31 \(p_10..p_40, grasp first\)"):
        validate_points(np.zeros((12, 2)))
    tip_first = np.zeros((31, 2))
    tip_first[0] = [0.05, -0.3]  # the 31 points given tip first: the first is not the grasp
    with pytest.raises(ValueError, match="first of 31 points must be the grasp p_10 at the origin"):
        validate_points(tip_first)
    with pytest.raises(ValueError, match="shape"):
        validate_points(np.zeros((20, 3)))
    bad = np.zeros((20, 2))
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        validate_points(bad)


def test_estimate_command_reports_bad_files(tmp_path, capsys):
    cases = {
        "short.json": {"points": [[0.1, -0.1]] * 5},
        "nan.json": {"points": [[0.1, float("nan")]] * 20},
        "nokey.json": {"pts": []},
        "ragged.json": {"points": [[0.1], [0.2, 0.3]]},
    }
    for name, obj in cases.items():
        (tmp_path / name).write_text(json.dumps(obj))
        rc = flex_cli.run_estimate(
            _args(flex_cli.add_arguments_estimate, ["--points", str(tmp_path / name), "--model", "analytic", "--json"])
        )
        assert rc == 2
        assert name in capsys.readouterr().err
    rc = flex_cli.run_estimate(_args(flex_cli.add_arguments_estimate, ["--points", str(tmp_path / "x.json")]))
    assert rc == 2 and "does not exist" in capsys.readouterr().err


def test_estimate_refuses_points_outside_a_physical_range_and_too_deep_json(tmp_path, capsys):
    """Coordinates beyond +-1 m (1e30 gave -Infinity, 1e308 NaN, both with exit 0) and a 100,000-deep
    array (a RecursionError) are one error line and exit 2; what is printed is strict JSON."""
    for name, text in {
        "far.json": json.dumps({"points": [[1e30, -1e30]] * 20}),
        "farther.json": json.dumps({"points": [[1e308, -1e308]] * 20}),
        "mm.json": json.dumps({"points": [[120.0, -40.0]] * 20}),
        "deep.json": '{"points": ' + "[" * 100_000 + "]" * 100_000 + "}",
    }.items():
        (tmp_path / name).write_text(text)
        for model in ("gnn", "analytic"):
            rc = flex_cli.run_estimate(
                _args(flex_cli.add_arguments_estimate, ["--points", str(tmp_path / name), "--model", model, "--json"])
            )
            out = capsys.readouterr()
            assert rc == 2 and out.out == "", (name, model, out.out)
            assert name in out.err and len(out.err.strip().splitlines()) == 1
            assert "1 m" in out.err or "too deeply" in out.err
    (tmp_path / "ok.json").write_text(json.dumps({"points": [[0.01 * k, -0.001 * k * k] for k in range(31)]}))
    assert (
        flex_cli.run_estimate(
            _args(
                flex_cli.add_arguments_estimate,
                ["--points", str(tmp_path / "ok.json"), "--model", "analytic", "--json"],
            )
        )
        == 0
    )
    json.loads(capsys.readouterr().out, parse_constant=lambda c: pytest.fail(f"not strict JSON: {c}"))


def test_shipped_gnn_estimates_a_settled_rope(tmp_path, capsys):
    from models.flex_estimators import shipped_checkpoint

    if not shipped_checkpoint("gnn").exists():
        pytest.skip("no shipped checkpoint yet")
    from sim.materials import PRESETS

    pts = flex_data.observed_points([PRESETS["thin_nylon"]])[0]
    (tmp_path / "p.json").write_text(json.dumps({"points": pts.tolist()}))
    rc = flex_cli.run_estimate(_args(flex_cli.add_arguments_estimate, ["--points", str(tmp_path / "p.json"), "--json"]))
    out = json.loads(capsys.readouterr().out)
    true_f = float(flex_data.label_flexibility([PRESETS["thin_nylon"]])[0])
    assert rc == 0 and out["model"] == "gnn" and out["flexibility"] == pytest.approx(true_f, rel=0.15)


def test_analytic_estimator_on_clean_simulated_points_recovers_the_label_of_their_rope_within_5_percent():
    """Eq. (2) at the grasp of the clean n = 40 rope, mapped through the default bank (48 ropes of
    density 1e-2 kg/m), gives the n = 20 rope's label; these ratios lie between the bank's ropes and
    the density differs, so the test would fail on a lookup that ignored the grasp (eq. (2) at p_21
    was 194 mm of d_pp off on clean points) or on a bank that confused n = 40 with n = 20."""
    from sim.materials import PRESETS, RopeMaterial

    density = 3.3e-3
    ratios = [1.3e-4, 7e-4, 4.1e-3, 3.3e-2, 0.27, 1.4]
    mats = [RopeMaterial(r * density, density) for r in ratios] + [PRESETS["thin_nylon"], PRESETS["wire_rope"]]
    est = load_estimator("analytic")
    bank = est.bank
    assert np.all(np.diff(bank.grasp_flexibility) < 0) and np.all(np.diff(bank.flexibility) < 0)
    f = est.predict(flex_data.grasp_side_points(mats))
    label = flex_data.label_flexibility(mats)
    np.testing.assert_allclose(f, label, rtol=0.05)
    assert np.all(est.grasp_flexibility(flex_data.grasp_side_points(mats[:1])) > 1.3 * label[:1])  # n = 40 != n = 20


def test_the_learned_estimators_read_p21_to_p40_of_the_31_points():
    from models.flex_estimators import shipped_checkpoint

    if not shipped_checkpoint("gnn").exists():
        pytest.skip("no shipped checkpoint yet")
    from sim.materials import PRESETS

    side = flex_data.grasp_side_points([PRESETS["thin_nylon"], PRESETS["wire_rope"]])
    assert side.shape == (2, 31, 2) and np.allclose(side[:, 0], 0.0)
    np.testing.assert_array_equal(
        side[:, flex_data.OBSERVED_OFFSET :], flex_data.observed_points([PRESETS["thin_nylon"], PRESETS["wire_rope"]])
    )
    for kind in ("gnn", "mlp"):
        est = load_estimator(kind)
        np.testing.assert_array_equal(est.predict(side), est.predict(side[:, flex_data.OBSERVED_OFFSET :]))


def test_estimate_analytic_given_20_points_says_it_needs_the_31_with_the_grasp_first(tmp_path, capsys):
    from sim.materials import PRESETS

    side = flex_data.grasp_side_points([PRESETS["thin_nylon"]])[0]
    (tmp_path / "p20.json").write_text(json.dumps({"points": side[flex_data.OBSERVED_OFFSET :].tolist()}))
    rc = flex_cli.run_estimate(
        _args(
            flex_cli.add_arguments_estimate, ["--points", str(tmp_path / "p20.json"), "--model", "analytic", "--json"]
        )
    )
    out = capsys.readouterr()
    assert rc == 2 and out.out == "" and len(out.err.strip().splitlines()) == 1
    assert "p20.json" in out.err and "needs the 31 points p_10..p_40 with the grasp first" in out.err
    (tmp_path / "p31.json").write_text(json.dumps({"points": side.tolist()}))
    rc = flex_cli.run_estimate(
        _args(
            flex_cli.add_arguments_estimate, ["--points", str(tmp_path / "p31.json"), "--model", "analytic", "--json"]
        )
    )
    obj = json.loads(capsys.readouterr().out)
    label = float(flex_data.label_flexibility([PRESETS["thin_nylon"]])[0])
    assert rc == 0 and obj["points"] == "p_10..p_40" and obj["flexibility"] == pytest.approx(label, rel=0.05)
    assert obj["grasp_flexibility_per_m"] > obj["flexibility"]


def test_analytic_maps_noise_beyond_the_bank_to_its_end_ropes_and_undefined_eq2_to_nan():
    est = AnalyticEstimator()
    bank = est.bank
    pts = np.repeat(bank.grasp_side_m[20:21], 3, axis=0).copy()
    pts[0, 1], pts[0, 3] = [0.012, 0.004], [0.014, -0.02]  # a kink sharper than the floppiest rope's
    pts[1, 1], pts[1, 3] = [0.012, -0.004], [0.036, 0.0]  # bending up after p_11: f < 0, stiffer than any
    pts[2, 1] = [0.0, -0.012]  # p_11 straight below the grasp: a vertical chord, eq. (2) undefined
    pts[2, 3] = [0.0, -0.036]
    f = est.predict(pts)
    g = est.grasp_flexibility(pts)
    assert g[0] > bank.grasp_flexibility.max() and g[1] < 0
    assert f[0] == pytest.approx(bank.flexibility.max()) and f[1] == pytest.approx(bank.flexibility.min())
    assert np.isnan(f[2])


def test_eval_set_keeps_the_grasp_side_and_its_noise_sweep_rescales_the_same_draws(tmp_path):
    from models.flex_eval import load_eval_set, make_eval_set, save_eval_set, table_one

    es = make_eval_set(seed=1, bank_size=24)
    back = load_eval_set(save_eval_set(tmp_path / "e.npz", es))
    assert back.grasp_side_m.shape == (31, 31, 2) and back.bank.grasp_side_m.shape == (24, 31, 2)
    np.testing.assert_array_equal(back.grasp_side_m[:, 0], 0.0)  # the grasp is the gripper's position
    np.testing.assert_allclose(back.with_noise(0.002), back.grasp_side_m)
    np.testing.assert_allclose(back.with_noise(0.0), back.clean_grasp_side_m)
    noise = back.with_noise(0.0005) - back.clean_grasp_side_m
    assert noise[:, 1:].std() == pytest.approx(0.0005, rel=0.1)
    est = {"analytic": AnalyticEstimator(back.bank)}
    res = table_one(est, back, [0.0, 0.002])
    clean, noisy = (s["rows"][0]["d_pp_mm_mean"] for s in res["noise_sweep"])
    assert res["noise_sweep"][1]["rows"][0]["d_pp_mm_mean"] == res["rows"][0]["d_pp_mm_mean"]
    assert clean < noisy and res["rows"][0]["paper_d_pp_mm_mean"] == 11.80
    old = tmp_path / "old.npz"
    np.savez(old, meta=np.array(json.dumps({"version": 1})))
    with pytest.raises(ValueError, match="version 1.*dlo flex eval --make-set"):
        load_eval_set(old)


def test_closest_reference_sends_minus_infinity_to_the_stiffest_rope():
    from models.flex_data import ReferenceBank
    from models.flex_eval import closest_reference

    bank = ReferenceBank(np.zeros((3, 31, 2)), np.array([9.0, 3.0, 1.0]))
    assert closest_reference(np.array([-np.inf, np.inf, np.nan, 2.9]), bank).tolist() == [2, 0, 0, 1]


@pytest.mark.slow
def test_collect_train_eval_end_to_end(tmp_path, capsys):
    data = tmp_path / "d.npz"
    assert (
        flex_cli.run_collect(_args(flex_cli.add_arguments_collect, ["--samples", "16", "--out", str(data), "--json"]))
        == 0
    )
    assert json.loads(capsys.readouterr().out)["samples"] == 16
    assert (
        flex_cli.run_train(
            _args(
                flex_cli.add_arguments_train,
                ["--model", "all", "--dataset", str(data), "--epochs", "3", "--out-dir", str(tmp_path), "--json"],
            )
        )
        == 0
    )
    trained = json.loads(capsys.readouterr().out)["models"]
    assert set(trained) == {"gnn", "mlp", "gnn-noaug"} and (tmp_path / "flex_gnn_curve.png").exists()
    assert (
        flex_cli.run_eval(
            _args(
                flex_cli.add_arguments_eval,
                [
                    "--eval-set",
                    str(tmp_path / "e.npz"),
                    "--bank-size",
                    "20",
                    "--checkpoint-dir",
                    str(tmp_path),
                    "--out-dir",
                    str(tmp_path),
                    "--json",
                ],
            )
        )
        == 0
    )
    out = json.loads(capsys.readouterr().out)
    assert [r["model"] for r in out["rows"]] == ["analytic", "mlp", "gnn", "gnn-noaug"]
    assert all(np.isfinite(r["d_pp_mm_mean"]) for r in out["rows"]) and out["frames"] == 31
    assert [s["noise_mm"] for s in out["noise_sweep"]] == [0.0, 0.5, 2.0] and out["noise_mm"] == 2.0
    assert (tmp_path / "table1.md").exists() and (tmp_path / "table1.png").exists()
