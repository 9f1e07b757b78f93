"""``dlo perceive``: camera frames -> rope particles, flexibility and ring pose; ``render`` and ``eval``.

* ``dlo perceive --image F --camera C [--json]``: one frame (or every frame of a folder, whose
  ``camera.yml`` is used unless ``--camera`` is given). The gripper plane is read from the
  calibration file (``gripper_origin_m`` / ``gripper_normal``; defaults: ``sim.statics``' clamp).
* ``dlo perceive render --out DIR --count N [--seed S]``: synthetic frames with ground truth.
* ``dlo perceive eval [--json]``: renders held-out frames (seed ``HELD_OUT_SEED``, never used for
  tuning) or reads ``--frames DIR`` and reports particle RMS [mm], ring position [mm] and angle
  [deg] errors and the flexibility from images vs the GNN on clean particles; exit 1 if a bar fails.

Heavy imports (cv2, torch) happen inside the runners, so ``dlo --help`` stays instant. With
``--json`` exactly one JSON object goes to stdout.
"""

from __future__ import annotations

import json
import pathlib
import sys
import time

from workbench.cli._shared import command

HELP = "camera frames -> rope particles, flexibility and ring pose (also: render, eval)"


def register(sub) -> None:
    command(sub, "perceive", add_arguments, run, HELP)


def add_arguments(p) -> None:
    p.add_argument("--image", type=pathlib.Path, help="frame to perceive (PNG/JPEG), or a folder of frames")
    p.add_argument(
        "--camera",
        type=pathlib.Path,
        help="OpenCV FileStorage calibration (YAML/JSON); default: camera.yml beside the image",
    )
    p.add_argument("--background", type=pathlib.Path, help="empty-scene frame for --method background")
    p.add_argument("--method", choices=["color", "background"], default="color", help="segmentation (default color)")
    p.add_argument(
        "--hue-range",
        type=int,
        nargs=2,
        metavar=("LO", "HI"),
        default=None,
        help="rope hue interval, OpenCV 0..180, LO > HI wraps through red (default: any hue)",
    )
    p.add_argument("--estimator", default="gnn", help="flexibility estimator kind (default gnn)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    sub = p.add_subparsers(dest="perceive_command", required=False)
    r = sub.add_parser(
        "render",
        help="render synthetic frames with ground truth",
        description="Render frames of settled ropes, the ring and its markers with ground truth "
        "(frame_NNN.jpg + frame_NNN.json, camera.yml).",
    )
    r.add_argument("--out", type=pathlib.Path, required=True, help="output folder")
    r.add_argument("--count", type=int, default=8, help="frames (default 8)")
    r.add_argument("--seed", type=int, default=0, help="seed (default 0: the shipped frames)")
    r.add_argument("--quality", type=int, default=85, help="JPEG quality (default 85)")
    r.add_argument("--backgrounds", action="store_true", help="also write frame_NNN_background.jpg (no rope)")
    r.add_argument("--json", action="store_true", help="print one JSON object")
    e = sub.add_parser(
        "eval",
        help="accuracy on held-out rendered frames",
        description="Render held-out frames (or read --frames) and report particle, ring and "
        "flexibility errors against the ground truth; exit 1 if a bar of issue 7 fails.",
    )
    e.add_argument("--frames", type=pathlib.Path, help="folder of frames with ground truth (default: render them)")
    e.add_argument("--count", type=int, default=24, help="frames to render (default 24)")
    e.add_argument("--seed", type=int, default=None, help="render seed (default: the held-out seed)")
    e.add_argument("--out", type=pathlib.Path, help="keep the rendered frames here (default: a temporary folder)")
    e.add_argument("--json", action="store_true", help="print one JSON object")


def run(args) -> int:
    if args.perceive_command == "render":
        return _run_render(args)
    if args.perceive_command == "eval":
        return _run_eval(args)
    if args.image is None:
        print(
            "dlo perceive: error: give --image FILE_OR_FOLDER (and --camera FILE), or a subcommand "
            "(render, eval); see dlo perceive --help",
            file=sys.stderr,
        )
        return 2
    return _run_perceive(args)


def _config(args, camera_path):
    from workbench.perception.pipeline import PerceptionConfig
    from workbench.perception.segment import SegmentConfig
    from workbench.perception.unproject import GripperPlane

    seg = SegmentConfig(method=args.method, **({"hue_range": tuple(args.hue_range)} if args.hue_range else {}))
    return PerceptionConfig(segment=seg, grasp=GripperPlane.from_file(camera_path), estimator=args.estimator)


def _describe(name: str, result, wall_ms: float) -> list[str]:
    ring = result.ring_pose
    p = result.particles_m
    ring_line = (
        "ring: no ArUco marker of the layout seen"
        if ring is None
        else f"ring: centre ({ring.centre_m[0]:.4f}, {ring.centre_m[1]:.4f}, {ring.centre_m[2]:.4f}) m, angle "
        f"{ring.angle_rad:.4f} rad ({ring.angle_rad * 57.29578:.2f} deg), markers {ring.marker_ids}, "
        f"reprojection {ring.reprojection_px:.2f} px"
    )
    return [
        f"{name}: flexibility f = {result.flexibility_per_m:.3f} 1/m",
        f"  particles p_10..p_40 (world, m): first ({p[0, 0]:.4f}, {p[0, 1]:.4f}, {p[0, 2]:.4f}), last "
        f"({p[-1, 0]:.4f}, {p[-1, 1]:.4f}, {p[-1, 2]:.4f}); rope radius {1e3 * result.rope_radius_m:.1f} mm",
        f"  {ring_line}",
        f"  pipeline {result.timings_ms['total']:.1f} ms ("
        + ", ".join(f"{k} {v:.1f}" for k, v in result.timings_ms.items() if k != "total")
        + f"), with I/O {wall_ms:.1f} ms",
    ]


def _run_perceive(args) -> int:
    from workbench.perception.camera import load_camera
    from workbench.perception.pipeline import IMAGE_SUFFIXES, perceive, read_image, warm_up

    if not args.image.exists():  # before the calibration beside it is looked for
        raise FileNotFoundError(f"image {args.image} does not exist; give a PNG/JPEG frame or a folder of frames")
    if args.image.is_dir():
        images = sorted(
            p for p in args.image.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and not p.stem.endswith("_background")
        )
        if not images:
            print(f"dlo perceive: error: folder {args.image} has no images", file=sys.stderr)
            return 2
    else:
        images = [args.image]
    camera_path = args.camera or images[0].parent / "camera.yml"
    camera = load_camera(camera_path)
    config = _config(args, camera_path)
    t0 = time.perf_counter()
    warm_up(config)
    load_ms = 1e3 * (time.perf_counter() - t0)
    background = read_image(args.background, camera) if args.background else None
    results, lines, failed = [], [], 0
    for path in images:
        t0 = time.perf_counter()
        try:
            result = perceive(read_image(path, camera), camera, config, background)
        except ValueError as exc:
            if len(images) == 1:
                raise
            failed += 1
            results.append({"image": str(path), "error": f"{type(exc).__name__}: {exc}"})
            lines.append(f"{path.name}: {type(exc).__name__}: {exc}")
            continue
        wall_ms = 1e3 * (time.perf_counter() - t0)
        results.append({"image": str(path), **result.as_dict(), "wall_ms": round(wall_ms, 2)})
        lines += _describe(path.name, result, wall_ms)
    lines.append(f"(estimator and detector loaded in {load_ms:.0f} ms, once per process)")
    obj = results[0] if len(images) == 1 else {"frames": results, "failed": failed}
    obj = {**obj, "camera": str(camera_path), "load_ms": round(load_ms, 1)}
    print(json.dumps(obj) if args.json else "\n".join(lines))
    return 2 if failed else 0


def _run_render(args) -> int:
    from tqdm import tqdm

    from workbench.perception.render import render_dataset

    t0 = time.perf_counter()
    with tqdm(total=args.count, desc="rendering", unit="frame", disable=args.json, file=sys.stderr) as bar:
        paths = render_dataset(
            args.out, args.count, args.seed, args.quality, args.backgrounds, progress=lambda k: bar.update(1)
        )
    obj = {
        "out": str(args.out),
        "frames": [p.name for p in paths],
        "camera": str(args.out / "camera.yml"),
        "seed": args.seed,
        "wall_s": round(time.perf_counter() - t0, 2),
    }
    print(
        json.dumps(obj) if args.json else f"wrote {len(paths)} frames + ground truth to {args.out} in {obj['wall_s']} s"
    )
    return 0


def _run_eval(args) -> int:
    import tempfile

    from workbench.perception.evaluate import evaluate
    from workbench.perception.pipeline import PerceptionConfig, load_frames, warm_up
    from workbench.perception.render import HELD_OUT_SEED, TUNING_SEEDS, render_dataset

    seed = HELD_OUT_SEED if args.seed is None else args.seed
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.frames
        if folder is None:
            folder = args.out or pathlib.Path(tmp)
            render_dataset(folder, args.count, seed)
        warm_up(PerceptionConfig())
        report = evaluate(load_frames(folder))
    report = {
        "frames_from": str(args.frames) if args.frames else f"rendered, seed {seed}",
        "held_out": args.frames is None and seed not in TUNING_SEEDS,
        **report,
    }
    if args.json:
        print(json.dumps(report))
    else:
        flex = report["flexibility"]
        print(
            "\n".join(
                [
                    f"{report['perceived']}/{report['frames']} frames perceived ({report['frames_from']})",
                    f"particle RMS [mm]: mean {report['particle_rms_mm']['mean']}, max {report['particle_rms_mm']['max']} (bar 3)",
                    f"ring position [mm]: mean {report['ring_position_mm']['mean']}, max {report['ring_position_mm']['max']} (bar 2)",
                    f"ring angle [deg]: mean {report['ring_angle_deg']['mean']}, max {report['ring_angle_deg']['max']} (bar 1)",
                    f"flexibility MAE [1/m]: from images {flex['mae_image_per_m']}, GNN on clean particles "
                    f"{flex['mae_clean_per_m']} (bar: clean + {flex['margin_per_m']})",
                    f"pipeline [ms]: mean {report['pipeline_ms']['mean']}, max {report['pipeline_ms']['max']}",
                    *[f"failed {f['image']}: {f['error']}" for f in report["failures"]],
                    "PASSED" if report["passed"] else f"FAILED bars: {[k for k, v in report['bars'].items() if not v]}",
                ]
            )
        )
    return 0 if report["passed"] else 1
