"""``dlo sim hang``: settle a rope held by the clamp and print its static shape (``sim.statics``)."""

from __future__ import annotations

from sim.materials import SEGMENT_LENGTH_M
from workbench.cli._shared import command, group, print_json_or_table, warp_device_refusal

HANG_PARTICLES = (3, 80)
"""--particles of `dlo sim hang`: up to 80 every material of the valid ranges settles (default
segment length and substeps); 120 and more did not always, 400 hardly ever."""
HANG_SUBSTEPS = (1, 32)
"""--substeps of `dlo sim hang`: the settling runs at most 60 s of simulated time, so this bounds a run
(about half a minute for 80 particles at 32)."""
HANG_HELP = "settle a rope held by the clamp and print its static shape"
HANG_DESCRIPTION = (
    "Settle a rope held by the clamp at particle I (tangent along +x, tilted --clamp-angle below "
    "horizontal) to static equilibrium. Prints the [x, z] positions [m] of particles I..N-1 in the "
    "clamp's vertical plane, origin at particle I, x along the clamp direction, z up."
)


def register(sub) -> None:
    sim_sub = group(sub, "sim", "physics commands (the Warp XPBD rope)")
    command(sim_sub, "hang", add_arguments_hang, run_hang, HANG_HELP, HANG_DESCRIPTION)


def add_arguments_hang(hang) -> None:
    hang.add_argument(
        "--bend-stiffness",
        type=float,
        required=True,
        metavar="EI",
        help="bending stiffness EI [N m^2], e.g. 1e-2 (steel wire) to 1e-7 (silk)",
    )
    hang.add_argument("--linear-density", type=float, required=True, metavar="RHO", help="mass per length [kg/m]")
    hang.add_argument(
        "--segment-length",
        type=float,
        default=SEGMENT_LENGTH_M,
        metavar="L",
        help=f"segment rest length [m] (default {SEGMENT_LENGTH_M:g}, the paper's 1.2 cm)",
    )
    hang.add_argument(
        "--particles",
        type=int,
        default=40,
        metavar="N",
        help=f"particle count, {HANG_PARTICLES[0]} to {HANG_PARTICLES[1]} (longer ropes do not "
        "reliably settle; default 40)",
    )
    hang.add_argument("--grasp-index", type=int, default=10, metavar="I", help="clamped particle (default 10)")
    hang.add_argument(
        "--clamp-angle",
        type=float,
        default=0.0,
        metavar="RAD",
        help="clamp tangent below the horizontal [rad] (default 0)",
    )
    hang.add_argument(
        "--stretch-compliance",
        type=float,
        default=0.0,
        metavar="M_PER_N",
        help="segment stretch compliance l/EA [m/N] (default 0: inextensible); refused if the rope "
        "would stretch more than 10 %% under its own weight",
    )
    hang.add_argument(
        "--substeps",
        type=int,
        default=8,
        help=f"solver substeps per 1/60 s frame, {HANG_SUBSTEPS[0]} to {HANG_SUBSTEPS[1]} (default 8: "
        "at 2, ropes with EI / rho below about 1e-6 m^3/s^2 never come to rest)",
    )
    hang.add_argument("--device", default=None, help="Warp device (default cpu)")
    hang.add_argument("--json", action="store_true", help="print one JSON object")


def run_hang(args) -> int:
    from tqdm import tqdm

    from sim.materials import RopeMaterial, check_range
    from sim.rope_sim import SimulationDiverged, Timing
    from sim.statics import HangSpec, NotSettled, clamp_plane_points, settle_hanging

    refusal = warp_device_refusal(args.device)
    if refusal:
        raise ValueError(refusal)
    check_range("particles", args.particles, *HANG_PARTICLES, "")
    check_range("substeps", args.substeps, *HANG_SUBSTEPS, "")
    spec = HangSpec(
        RopeMaterial(args.bend_stiffness, args.linear_density, stretch_compliance_m_per_n=args.stretch_compliance),
        num_particles=args.particles,
        grasp_index=args.grasp_index,
        clamp_angle_rad=args.clamp_angle,
        segment_length_m=args.segment_length,
    ).validated()
    with tqdm(desc="settling", unit="sim s", disable=args.json, leave=False) as bar:

        def progress(elapsed_s, speed):
            bar.n = round(elapsed_s, 2)
            bar.set_postfix(max_speed=f"{speed:.1e} m/s")
            bar.refresh()

        try:
            positions = settle_hanging(
                [spec], timing=Timing(substeps=args.substeps), device=args.device, progress=progress
            )[0]
        except (NotSettled, SimulationDiverged) as exc:
            what = (
                f"did not come to rest in {exc.max_time_s:g} s of simulated time (still moving at "
                f"{exc.speed_m_per_s:.1e} m/s)"
                if isinstance(exc, NotSettled)
                else "diverged"
            )
            other = 16 if args.substeps <= 8 else 8
            raise ValueError(
                f"this rope {what} at --substeps {args.substeps}: the solver cannot settle it; try "
                f"--substeps {other}, fewer --particles or a shorter --segment-length"
            ) from None
    points = clamp_plane_points(positions, spec)
    obj = {
        "points": points.round(7).tolist(),
        "grasp_index": spec.grasp_index,
        "segment_length_m": spec.segment_length_m,
        "bend_stiffness_nm2": args.bend_stiffness,
        "linear_density_kg_per_m": args.linear_density,
    }
    lines = [f"particle {spec.grasp_index + k:3d}: x = {p[0]: .4f} m, z = {p[1]: .4f} m" for k, p in enumerate(points)]
    print_json_or_table(obj, args.json, lines)
    return 0
