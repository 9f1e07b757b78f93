"""``dlo flex collect|train|eval|estimate|bench``: the flexibility dataset, the estimators and Table I.

Implementations live in models.flex_data / models.flex_estimators / models.flex_train /
models.flex_eval. With ``--json`` a command prints exactly one JSON object on stdout (progress bars
go to stderr and are hidden).
"""

from __future__ import annotations

import json
import math
import pathlib
import sys
import time

from workbench.cli._shared import at_least, command, group, positive_ints, print_json_or_table


def register(sub) -> None:
    flex_sub = group(sub, "flex", "flexibility: data, estimators and Table I")
    command(
        flex_sub,
        "collect",
        add_arguments_collect,
        run_collect,
        "simulate the flexibility dataset (labels from settled ropes, augmented inputs)",
    )
    command(
        flex_sub,
        "train",
        add_arguments_train,
        run_train,
        "train the GNN, MLP or GNN without augmentation; checkpoint plus training curve",
    )
    command(
        flex_sub,
        "eval",
        add_arguments_eval,
        run_eval,
        "Table I: d_pp of every estimator on the held-out real-like set, table and figure",
    )
    command(
        flex_sub,
        "estimate",
        add_arguments_estimate,
        run_estimate,
        "estimate the flexibility of one observed rope from a JSON file of points",
    )
    command(flex_sub, "bench", add_arguments_bench, run_bench, "estimator inference latency")


DEFAULT_DIR = pathlib.Path("runs/flex")
DEFAULT_DATASET = DEFAULT_DIR / "flex_dataset.npz"
DEFAULT_EVAL_SET = DEFAULT_DIR / "flex_eval_set.npz"


def _fail(message: str) -> int:
    print(f"error: {message}", file=sys.stderr)
    return 2


# ---- collect ---------------------------------------------------------------------------------
def add_arguments_collect(p) -> None:
    p.add_argument("--samples", type=at_least(1), default=2000, help="ropes to simulate (default 2000)")
    p.add_argument("--seed", type=int, default=0, help="seed of the flexibility/density draws (default 0)")
    p.add_argument("--batch-size", type=at_least(1), default=256, help="ropes per batched simulation (default 256)")
    p.add_argument(
        "--out",
        type=pathlib.Path,
        default=DEFAULT_DATASET,
        help=f"dataset file (.npz, metadata in .json beside it; default {DEFAULT_DATASET})",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")


def run_collect(args) -> int:
    from tqdm import tqdm

    from models.flex_data import collect, save_dataset

    t0 = time.perf_counter()
    with tqdm(total=2 * args.samples, desc="settling ropes", unit="rope", disable=args.json) as bar:
        ds = collect(args.samples, args.seed, args.batch_size, progress=bar.update)
    npz, meta = save_dataset(args.out, ds)
    obj = {
        "dataset": str(npz),
        "metadata": str(meta),
        "samples": len(ds.flexibility),
        "seed": args.seed,
        "version": ds.meta["version"],
        "f_range_per_m": [float(ds.flexibility.min()), float(ds.flexibility.max())],
        "wall_s": round(time.perf_counter() - t0, 2),
    }
    print_json_or_table(
        obj,
        args.json,
        [
            f"wrote {npz} ({obj['samples']} ropes, f {obj['f_range_per_m'][0]:.2f}.."
            f"{obj['f_range_per_m'][1]:.1f} 1/m) in {obj['wall_s']} s"
        ],
    )
    return 0


# ---- train -----------------------------------------------------------------------------------
def add_arguments_train(p) -> None:
    p.add_argument(
        "--model",
        choices=["gnn", "mlp", "gnn-noaug", "all"],
        default="gnn",
        help="estimator to train; all = the three trainable ones (default gnn)",
    )
    p.add_argument("--dataset", type=pathlib.Path, default=DEFAULT_DATASET, help=f"default {DEFAULT_DATASET}")
    p.add_argument("--epochs", type=at_least(1), default=150)
    p.add_argument("--batch-size", type=at_least(1), default=64)
    p.add_argument("--lr", type=float, default=3e-3, help="Adam learning rate (default 3e-3)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--out-dir",
        type=pathlib.Path,
        default=DEFAULT_DIR,
        help=f"checkpoints, loss logs and curves (default {DEFAULT_DIR})",
    )
    p.add_argument(
        "--ship",
        action="store_true",
        help="also copy the checkpoints to static/models/ (the ones load_estimator() loads)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")


def run_train(args) -> int:
    import shutil

    from tqdm import tqdm

    from models.flex_data import load_dataset
    from models.flex_estimators import TRAINED_KINDS, shipped_checkpoint
    from models.flex_train import TrainConfig, train, write_training_outputs

    try:
        ds = load_dataset(args.dataset)
    except (FileNotFoundError, ValueError) as exc:
        return _fail(str(exc))
    kinds = TRAINED_KINDS if args.model == "all" else (args.model,)
    results = {}
    for kind in kinds:
        config = TrainConfig(
            kind=kind, epochs=args.epochs, batch_size=args.batch_size, learning_rate=args.lr, seed=args.seed
        )
        t0 = time.perf_counter()
        with tqdm(total=args.epochs, desc=f"training {kind}", unit="epoch", disable=args.json) as bar:

            def progress(epoch, train_loss, val_loss):
                bar.update(1)
                bar.set_postfix(train=f"{train_loss:.2e}", val=f"{val_loss:.2e}")

            result = train(ds, config, progress)
        paths = write_training_outputs(result, args.out_dir)
        if args.ship:
            shipped_checkpoint(kind).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(paths["checkpoint"], shipped_checkpoint(kind))
            paths["shipped"] = str(shipped_checkpoint(kind))
        results[kind] = {
            **paths,
            "final_train_loss": result.train_loss[-1],
            "final_val_loss": result.val_loss[-1],
            "first_train_loss": result.train_loss[0],
            "wall_s": round(time.perf_counter() - t0, 2),
        }
    print_json_or_table(
        {"models": results},
        args.json,
        [
            f"{k}: val loss {r['final_val_loss']:.3e}, checkpoint {r['checkpoint']}, curve {r['curve']} "
            f"({r['wall_s']} s)"
            for k, r in results.items()
        ],
    )
    return 0


# ---- eval ------------------------------------------------------------------------------------
def add_arguments_eval(p) -> None:
    p.add_argument(
        "--eval-set",
        type=pathlib.Path,
        default=DEFAULT_EVAL_SET,
        help=f"held-out real-like set (default {DEFAULT_EVAL_SET}); simulated and saved there first when the "
        "file does not exist (or with --make-set)",
    )
    p.add_argument("--make-set", action="store_true", help="(re)simulate the evaluation set first")
    p.add_argument("--seed", type=int, default=0, help="seed of the evaluation set (with --make-set)")
    p.add_argument(
        "--bank-size",
        type=int,
        default=400,
        help="simulated reference ropes for the closest-f lookup (with --make-set; default 400)",
    )
    p.add_argument(
        "--checkpoint-dir",
        type=pathlib.Path,
        default=None,
        help="read flex_<model>.pt from here (default: the shipped static/models/)",
    )
    p.add_argument(
        "--noise-levels-mm",
        default="0,0.5,2",
        help="observation noise levels of the sweep [mm]: the set's noise draws rescaled (default 0,0.5,2)",
    )
    p.add_argument("--out-dir", type=pathlib.Path, default=DEFAULT_DIR, help="table (.md) and figure (.png)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _noise_levels_m(text: str) -> list[float]:
    try:
        levels = [float(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise ValueError(
            f"--noise-levels-mm {text!r} is not a comma-separated list of numbers (e.g. 0,0.5,2)"
        ) from None
    if not all(math.isfinite(v) and 0 <= v <= 20 for v in levels):
        raise ValueError(f"--noise-levels-mm {text!r}: each level must be within 0..20 mm")
    return [1e-3 * v for v in levels]


def run_eval(args) -> int:
    from models.flex_estimators import KINDS, AnalyticEstimator, load_estimator
    from models.flex_eval import load_eval_set, make_eval_set, markdown_table, plot_table_one, save_eval_set, table_one

    try:
        levels = _noise_levels_m(args.noise_levels_mm)
    except ValueError as exc:
        return _fail(str(exc))
    if args.make_set or not args.eval_set.exists():
        save_eval_set(args.eval_set, make_eval_set(args.seed, args.bank_size))
    try:
        es = load_eval_set(args.eval_set)
        # the analytic estimator maps eq. (2) at the grasp to a label through the set's own bank
        estimators = {
            k: AnalyticEstimator(es.bank)
            if k == "analytic"
            else load_estimator(k, None if args.checkpoint_dir is None else args.checkpoint_dir / f"flex_{k}.pt")
            for k in KINDS
        }
    except (FileNotFoundError, ValueError) as exc:
        return _fail(str(exc))
    result = table_one(estimators, es, levels)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    md = args.out_dir / "table1.md"
    md.write_text(markdown_table(result))
    fig = plot_table_one(result, es, args.out_dir / "table1.png")
    obj = {
        "rows": result["rows"],
        "oracle_true_f": result["oracle_true_f"],
        "noise_mm": result["noise_mm"],
        "noise_sweep": result["noise_sweep"],
        "frames": result["frames"],
        "materials": result["materials"],
        "bank": result["bank"],
        "eval_set": str(args.eval_set),
        "table": str(md),
        "figure": str(fig),
    }
    print_json_or_table(obj, args.json, [markdown_table(result), f"wrote {md} and {fig}"])
    return 0


# ---- estimate --------------------------------------------------------------------------------
def add_arguments_estimate(p) -> None:
    p.add_argument(
        "--points",
        type=pathlib.Path,
        required=True,
        help='JSON file {"points": [[x, z], ...]} in the gripper plane [m], origin at the grasp, x along '
        "the clamp, z up; finite, each coordinate within +-1 m: either paper p_21..p_40 (20 points, "
        "enough for the learned models) or p_10..p_40 (31 points, the grasp first at (0, 0); "
        "the analytic model needs these)",
    )
    p.add_argument("--model", choices=["gnn", "mlp", "analytic", "gnn-noaug"], default="gnn")
    p.add_argument("--checkpoint", type=pathlib.Path, default=None, help="default: the shipped one")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def run_estimate(args) -> int:
    from models.flex_estimators import load_estimator, validate_points

    try:
        obj = json.loads(args.points.read_text())
    except FileNotFoundError:
        return _fail(f"points file {args.points} does not exist")
    except (OSError, json.JSONDecodeError) as exc:
        return _fail(f"points file {args.points} is not valid JSON ({exc})")
    except RecursionError:
        return _fail(f'points file {args.points} nests JSON arrays too deeply; give {{"points": [[x, z], ...]}}')
    if not isinstance(obj, dict) or "points" not in obj:
        return _fail(f'points file {args.points} must hold a JSON object with a "points" list')
    try:
        points = validate_points(obj["points"])
        estimator = load_estimator(args.model, args.checkpoint)
        extra = {}
        if args.model == "analytic":  # before the bank is simulated: 20 points are refused at once
            extra["grasp_flexibility_per_m"] = float(estimator.grasp_flexibility(points)[0])
        f = float(estimator.predict(points)[0])
    except (FileNotFoundError, ValueError, TypeError, RecursionError) as exc:
        return _fail(f"{args.points}: {exc}")
    given = "p_21..p_40" if points.shape[1] == 20 else "p_10..p_40"
    if not math.isfinite(f):
        return _fail(
            f"{args.points}: the {args.model} estimator gave f = {f} for these points; check that they "
            f"are {given} of a hanging rope"
        )
    lines = [f"flexibility f = {f:.4f} 1/m ({args.model}, from {given})"]
    if extra:
        lines.append(
            f"(eq. (2) at the grasp of the observed n = 40 rope: {extra['grasp_flexibility_per_m']:.4f} 1/m, "
            "mapped to the label through the simulated reference bank)"
        )
    print_json_or_table({"flexibility": f, "model": args.model, "points": given, **extra}, args.json, lines)
    return 0


# ---- bench -----------------------------------------------------------------------------------
def add_arguments_bench(p) -> None:
    p.add_argument("--model", choices=["gnn", "mlp", "gnn-noaug"], default="gnn")
    p.add_argument(
        "--batches", type=positive_ints, default=[1, 1024], help="comma-separated batch sizes (default 1,1024)"
    )
    p.add_argument("--repeats", type=at_least(1), default=200, help="timed calls per batch size (median kept)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def run_bench(args) -> int:
    import numpy as np

    from models.flex_estimators import load_estimator

    try:
        est = load_estimator(args.model)
    except (FileNotFoundError, ValueError) as exc:
        return _fail(str(exc))
    rng = np.random.default_rng(0)
    rows = []
    for b in args.batches:
        x = rng.normal(0.0, 0.1, (b, 20, 2))
        est.predict(x)
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            est.predict(x)
            times.append(time.perf_counter() - t0)
        rows.append({"batch": b, "median_ms": round(1e3 * float(np.median(times)), 4)})
    print_json_or_table(
        {"model": args.model, "rows": rows},
        args.json,
        [f"{args.model} batch {r['batch']}: {r['median_ms']} ms per call (median)" for r in rows],
    )
    return 0
