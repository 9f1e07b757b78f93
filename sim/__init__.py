"""Physics only: the batched Warp XPBD rope, the ring, the gripper trajectory and statics.

Data flow: ``materials`` and ``ring`` (static parameters, SI units) -> ``rope_sim.BatchedRopeSim``
(E environments, kernels in ``xpbd_kernels``) driven by ``trajectory`` (gripper poses per frame)
-> positions. ``statics`` settles held ropes; ``benchmark`` times the standard rollout.

May import numpy, scipy, warp and trimesh; never torch, viser, ``models`` or ``workbench``.
"""

import warp as _wp

_wp.config.log_level = _wp.LOG_WARNING  # Warp's start-up banner would corrupt --json output
