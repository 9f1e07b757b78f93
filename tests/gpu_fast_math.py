"""Does Warp's fast_math speed the XPBD kernel on a GPU, and how far does it move the results? Not a
pytest module (README, "GPU": measured once, left off).

    FM=0 OUT=DIR python tests/gpu_fast_math.py; FM=1 OUT=DIR python tests/gpu_fast_math.py
    OUT=DIR python tests/gpu_fast_math.py --compare

Each run appends rollouts/s, diverged counts and the largest stretch to DIR/fm.jsonl and saves the
first 1,024 ropes' final particles; --compare prints how far they moved between the two runs.
"""

import json
import os
import sys
import time

import numpy as np
import warp as wp

import sim.xpbd_kernels as K
from sim.benchmark import ROPE_START_M, make_insertion_batch, make_standard_batch
from sim.materials import SEGMENT_LENGTH_M
from sim.rope_sim import straight_rope

wp.config.quiet = True
FM = os.environ.get("FM") == "1"
if FM:  # before the first launch compiles the module
    wp.set_module_options({"fast_math": True}, module=K)

OUT = os.environ.get("OUT", "/tmp/out")
if "--compare" in sys.argv:
    for w in ["standard_8192", "standard_32768", "insertion_8192"]:
        if not all(os.path.exists(f"{OUT}/pos_{w}_fm{k}.npy") for k in (0, 1)):
            continue
        a, b = (np.load(f"{OUT}/pos_{w}_fm{k}.npy") for k in (0, 1))
        d = np.linalg.norm(a - b, axis=-1).max(axis=-1) * 1e3
        print(
            w,
            f"largest particle move per rope [mm]: median {np.median(d):.3f}, max {d.max():.1f}, over 1 mm {(d > 1).sum()}",
        )
    sys.exit(0)
dev = "cuda:0"
for workload, E in [("standard", 8192), ("standard", 32768), ("insertion", 8192)]:
    if workload == "standard":
        sim, traj = make_standard_batch(E, device=dev)
        start = straight_rope(ROPE_START_M, (1.0, 0.0, 0.0), 40, SEGMENT_LENGTH_M)
    else:
        sim, start, traj = make_insertion_batch(E, device=dev)
    sim.set_positions(start)
    sim.simulate(traj, on_divergence="report")
    wp.synchronize_device(dev)
    best = 1e9
    for _ in range(2):
        sim.set_positions(start)
        wp.synchronize_device(dev)
        t0 = time.perf_counter()
        r = sim.simulate(traj, on_divergence="report")
        wp.synchronize_device(dev)
        best = min(best, time.perf_counter() - t0)
    pos = sim.positions()
    np.save(os.path.join(OUT, f"pos_{workload}_{E}_fm{int(FM)}.npy"), pos[:1024].astype(np.float32))
    rec = dict(
        fast_math=FM,
        workload=workload,
        envs=E,
        rollouts_per_s=E / best,
        diverged=int(r.diverged.sum()),
        max_stretch=float(r.max_stretch_ratio.max()),
    )
    print(json.dumps(rec), flush=True)
    with open(os.path.join(OUT, "fm.jsonl"), "a") as f:
        f.write(json.dumps(rec) + "\n")
