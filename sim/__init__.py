"""Physics only: the batched Warp XPBD rope, the ring, the gripper trajectory and statics, and the
insertion task built on them.

Data flow: ``materials`` and ``ring`` (static parameters, SI units) -> ``rope_sim.BatchedRopeSim``
(E environments, kernels in ``xpbd_kernels``) driven by gripper poses per frame (``trajectory``'s
waypoints, or ``primitive``'s 7-D action decoded into the PD-tracked primitive) -> positions ->
``insertion`` (metrics and the reward of eq. (3)) and ``flexibility`` (eqs. (1)-(2) on a held
rope). ``env`` is the task (random scenes, ``Flexibility`` input, observation) as a gymnasium env;
``statics`` settles held ropes; ``benchmark`` times the standard rollout and the task's.

May import numpy, scipy, warp, gymnasium (``env``) and trimesh; never torch, viser, ``models`` or
``workbench``.
"""

import warp as _wp

_wp.config.log_level = _wp.LOG_WARNING  # Warp's start-up banner would corrupt --json output
