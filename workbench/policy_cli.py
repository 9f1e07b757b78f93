"""`dlo policy train|eval`: SAC on the insertion task (models.insertion_policy)."""

from __future__ import annotations

import argparse
import json
import pathlib
import sys


def add_arguments_train(p: argparse.ArgumentParser) -> None:
    p.add_argument("--theta", choices=["fix", "rand"], default="rand", help="ring angle pi/2 or random in [0, 3pi/4]")
    p.add_argument("--flex", choices=["true", "false"], default="true", help="observe the flexibility f")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episodes", type=int, default=20000, help="training episodes (one primitive each)")
    p.add_argument("--envs", type=int, default=32, help="scenes simulated per batched step")
    p.add_argument("--eval-every", type=int, default=2000, help="episodes between evaluations")
    p.add_argument("--eval-episodes", type=int, default=256)
    p.add_argument("--out", default="runs/policy", help="output folder (model, TensorBoard logs, curve)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def run_train(args) -> int:
    from tqdm import tqdm

    from models.insertion_policy import TrainConfig, train

    config = TrainConfig(theta=args.theta, flex="true" if args.flex == "true" else "none", seed=args.seed,
                         episodes=args.episodes, num_envs=args.envs, eval_every_episodes=args.eval_every,
                         eval_episodes=args.eval_episodes, out_dir=args.out)
    with tqdm(total=args.episodes, desc="SAC episodes", disable=args.json) as bar:
        result = train(config, progress=lambda k: bar.update(k - bar.n))
    if args.json:
        print(json.dumps(result))
    else:
        for h in result["history"]:
            print(f"{h['episodes_trained']:7d} episodes: success {100 * h['success_rate']:5.1f} %, "
                  f"avg. distance {h['avg_distance_cm']:6.2f} cm")
        print(f"model, logs and training_curve.png in {result['out_dir']}")
    return 0


def add_arguments_eval(p: argparse.ArgumentParser) -> None:
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--model", action="append", metavar="PATH",
                     help="SAC checkpoint(s) (.zip) written by `dlo policy train`; repeat for seeds")
    who.add_argument("--baseline", choices=["vb-wo-f", "vb-w-f"],
                     help="a visual baseline instead of a trained policy")
    p.add_argument("--theta", choices=["fix", "rand"], default="rand")
    p.add_argument("--flex", choices=["true", "false", "random"], default="true",
                   help="flexibility shown to the policy: true, none (false) or random (the Random f baseline)")
    p.add_argument("--episodes", type=int, default=500)
    p.add_argument("--seed", type=int, default=12345)
    p.add_argument("--ring-radius", type=float, default=0.01, help="ring inner radius [m] (paper: 1 cm)")
    p.add_argument("--json", action="store_true")


def run_eval(args) -> int:
    import numpy as np
    from stable_baselines3 import SAC

    from models.insertion_policy import evaluate

    flex = {"true": "true", "false": "none", "random": "random"}[args.flex]
    if args.baseline:
        from models.visual_baselines import visual_baseline_actions

        with_f = args.baseline == "vb-w-f"
        r = evaluate(None, args.theta, "true" if with_f else flex, args.episodes, args.seed, args.ring_radius,
                     policy=lambda obs, env: visual_baseline_actions(env, with_f))
        row = {"method": "VB w/ f" if with_f else "VB w/o f", "theta": args.theta, **r,
               "ring_radius_m": args.ring_radius}
        print(json.dumps({"rows": [row]}) if args.json else
              f"{row['method']}: success {100 * r['success_rate']:.1f} %, avg. distance {r['avg_distance_cm']:.2f} cm")
        return 0
    rows = []
    for path in args.model:
        if not pathlib.Path(path).is_file():
            print(f"dlo policy eval: error: checkpoint {path} does not exist", file=sys.stderr)
            return 2
        try:
            model = SAC.load(path, device="cpu")
        except Exception as exc:  # corrupt or foreign zip: say which file
            print(f"dlo policy eval: error: cannot load {path}: {exc}", file=sys.stderr)
            return 2
        rows.append(evaluate(model, args.theta, flex, args.episodes, args.seed, args.ring_radius))
    sr = np.array([r["success_rate"] for r in rows])
    dist = np.array([r["avg_distance_cm"] for r in rows])
    method = {"true": "Ours w/ f", "none": "Ours w/o f", "random": "Random f"}[flex]
    out = {"rows": [{"method": method,
                     "theta": args.theta, "success_rate": float(sr.mean()), "success_rate_std": float(sr.std()),
                     "avg_distance_cm": float(dist.mean()), "avg_distance_cm_std": float(dist.std()),
                     "seeds": len(rows), "episodes": args.episodes, "ring_radius_m": args.ring_radius}]}
    print(json.dumps(out) if args.json else
          f"success {100 * sr.mean():.1f} +- {100 * sr.std():.1f} %, avg. distance {dist.mean():.2f} cm")
    return 0
