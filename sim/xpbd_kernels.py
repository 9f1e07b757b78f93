"""Warp kernel of the batched XPBD rope: one thread, or a few threads of one CUDA warp (its lanes),
advance one environment through many frames.

Why a direct solve: small-step Gauss-Seidel XPBD propagates a correction one particle per sweep,
so a stiff rope on a long lever arm sags with a shape that depends on the step size. Here every
substep takes one exact Newton step of the XPBD dual system (Macklin et al. 2016, eq. 9)

    (J W J^T + alpha / dt^2) dlambda = -C(x*) - alpha / dt^2 lambda_0,   dx = W J^T dlambda

on *all* stretch and bending constraints of the chain at once. Grouping each segment's three rows
(stretch, bend_1, bend_2) into one block makes J W J^T block banded (3x3 blocks, each coupled to
the two before it), and a block Cholesky factors it in O(n) in one pass over the blocks, its
working blocks in registers. Because the solve is exact, the static shape is the discrete rod's
equilibrium whatever dt is (C = -alpha * force at the fixed point).

Three things make one linearisation per substep enough:
- warm start: lambda_0 is the previous step's multipliers (kept as forces, mu = lambda / dt^2)
  and J(x)^T mu is part of the prediction x*, so a rope at rest predicts itself;
- two nonlinear Gauss-Seidel sweeps over the stretch rows, continuing from the Newton multipliers
  (same fixed point), remove what the linearisation leaves when segments rotate quickly;
- error control: a substep whose stretch residual stays above RESIDUAL_TOLERANCE (fast folds of
  a soft rope), or whose iterate is not finite (a float32 breakdown of a near-singular system), is
  undone and retaken as two halves, recursively up to MAX_SPLIT. At MAX_SPLIT, a
  step that the trust region shortened (a stiff rope released far from equilibrium) is put back
  on its segment lengths by Newton iterations on the stretch rows alone before it is accepted,
  so that the stretch it would keep cannot turn into spurious velocity.

Contacts live inside the solve: a particle touching the table or the ring is projected to the
surface first, and its inverse mass in W loses the normal direction (W_p = w (I - n n^T)), so the
exact solve cannot push it back into the solid. A contact that the solve pulls away from its
surface is dropped and the solve repeated (an active set, at most ACTIVE_SET_PASSES solves).
Coulomb friction acts on the tangential travel with the normal load from the solve. The ring
collides through its exact signed distance (rounded edges); a particle whose centre ends inside
the wall leaves through the face its path entered by, never the far side.

Block layout: block i (segment i -> i+1) holds rows (stretch, bend_1, bend_2). Segments on the
clamp's right (i >= g, or every segment when unclamped) bend against their predecessor (joint i),
segments on the left (i < g) against their successor (joint i+1); the two segments touching the
clamped particle bend against the clamp's tangent with half a joint's length (compliance
l / (2 EI)). Each block touches three consecutive particles starting at ``block_base(i)``, so
blocks i and i - 3 share at most the clamped particle (which does not move): the block band has
half-width 2.

Lanes: on CUDA a rope may have up to 32 threads (``lanes``). Lane k owns particles and blocks k,
k + lanes, ...: the tangents and Jacobian blocks, the assembly of J W J^T's block rows, the J^T
products, prediction, correction, contacts and the residuals are split among the lanes; the block
Cholesky with its substitutions, the Gauss-Seidel sweeps and the Thomas solve (chains in which each
block needs the one before) run on lane 0. ``lane_barrier`` (``__syncwarp``) separates the stages,
and ``lanes_max`` / ``lanes_sum`` (warp shuffles) give every lane the same reduced value, so the
lanes take the same branches. The reductions are exact and every sum keeps its order, so any
number of lanes gives one lane's rollouts bit for bit. Why: one rope on one thread took 0.31 s
for a 4 s insertion rollout on an H100, 0.105 s on 32 lanes (README, GPU).

Code layout: ``simulate_frames`` (one lane group per environment) runs the error control over the
substeps of a frame; ``take_step`` is one substep and reads top-down as the physics does:
``warm_start``, ``predict``, then per Newton iteration ``build_jacobian``, ``solve_active_set``
(``solve_constraints``, ``release_pulling_contacts``), ``trust_region``, ``apply_correction``
(with ``coulomb_friction``), ``project_new_contacts``, ``stretch_sweeps`` and ``stretch_repair``. The
per-environment constants are a ``RopeModel``, what one substep derives from them a ``Substep``,
and its working arrays a ``StepScratch``.

Imports nothing from models/ or workbench/.
"""

from __future__ import annotations

import functools

import warp as wp

wp.set_module_options({"enable_backward": False, "optimization_level": 3})  # forward-only physics

STRETCH_SWEEPS = wp.constant(2)
"""Nonlinear Gauss-Seidel sweeps on the stretch rows after each exact Newton step."""
REPAIR_ITERATIONS = wp.constant(8)
"""Newton iterations on the stretch rows alone at most after a step the trust region shortened."""
RESIDUAL_TOLERANCE = wp.constant(0.005)
"""Largest stretch residual accepted after a substep, as a fraction of the segment length."""
MAX_SPLIT = wp.constant(32)
"""A substep is halved at most log2(MAX_SPLIT) times."""
ACTIVE_SET_PASSES = wp.constant(3)
"""Exact solves per Newton iteration at most: contacts that pull are dropped and the solve repeated
(a correction iteration takes one)."""
TRUST_REGION = wp.constant(0.5)
"""Largest displacement one Newton step may give a particle, in segment lengths."""
MAX_SPEED = wp.constant(3.0)
"""Per-particle speed cap [m/s] (with the ring's wall thickness it bounds a substep's travel)."""
SCHUR_PIVOT_FLOOR = wp.constant(1.0e-5)
"""Smallest Cholesky pivot, as a fraction of its row's own diagonal. The block Cholesky subtracts
from each diagonal entry what the rows before it explain; when contacts leave a row (nearly)
dependent on those rows, the difference is float32 rounding and can come out zero or negative.
Floored at 1e-30, such a pivot gave multipliers of 1e15, then inf - inf = NaN: the insertion
workload diverged in 2 of 8,192 environments on the CPU and 5 on an H100 (10 of 32,768). Below
this fraction the row is treated as dependent (its multiplier stays finite, as with a compliance of
that size), which changes nothing where a pivot is well above rounding (8,164 of those 8,192
rollouts are bit for bit the same). Where it is not enough (a row whose diagonal the contacts
almost removed, so that the rounding of its neighbours dominates), the step's iterate is not
finite and ``take_step`` reports it as a failed step, which the error control splits."""
NEWTON_ITERATIONS = wp.constant(3)
"""Newton iterations per substep with contacts at most: another is taken only while the stretch
residual is above tolerance and halves per iteration; what remains is split. Contact-free steps
take one (their residual comes from fast rotation, which splitting handles)."""

MAX_LANES = wp.constant(32)
"""Most threads one rope may use: they must share a hardware warp (a CUDA warp is 32 threads)."""

# A rope's lanes are the consecutive threads rope * lanes ... rope * lanes + lanes - 1 of one CUDA
# warp (block sizes are multiples of lanes, lanes divides 32), so this group's mask is its aligned
# run of bits. With lanes = 1, and on the CPU (where Warp runs threads one after another and a
# rope has one lane), the helpers do nothing.
_LANE_GROUP = """
    unsigned lane_in_warp = threadIdx.x & 31u;
    unsigned group = (lanes >= 32) ? 0xffffffffu
        : (((1u << lanes) - 1u) << (lane_in_warp & ~(unsigned)(lanes - 1)));
"""


@wp.func_native("#if defined(__CUDA_ARCH__)\nif (lanes > 1) {" + _LANE_GROUP + "__syncwarp(group);\n}\n#endif\n")
def lane_barrier(lanes: int):
    """Wait until every lane of this rope arrives here; what a lane wrote before is then visible
    to the others (``__syncwarp`` orders memory among the threads it synchronises)."""
    ...


@wp.func_native(
    "float out = value;\n#if defined(__CUDA_ARCH__)\nif (lanes > 1) {"
    + _LANE_GROUP
    + "for (int offset = lanes / 2; offset > 0; offset /= 2)\n"
    "    out = fmaxf(out, __shfl_xor_sync(group, out, offset, lanes));\n}\n#endif\nreturn out;\n"
)
def lanes_max(value: float, lanes: int) -> float:
    """The largest of this rope's lanes' values, on every lane (fmaxf, as ``wp.max`` of floats)."""
    ...


@wp.func_native(
    "int out = value;\n#if defined(__CUDA_ARCH__)\nif (lanes > 1) {"
    + _LANE_GROUP
    + "for (int offset = lanes / 2; offset > 0; offset /= 2)\n"
    "    out += __shfl_xor_sync(group, out, offset, lanes);\n}\n#endif\nreturn out;\n"
)
def lanes_sum(value: int, lanes: int) -> int:
    """The sum of this rope's lanes' values, on every lane."""
    ...


@wp.struct
class RopeModel:
    """Per-environment constants; arrays indexed [env]."""

    rest_length: wp.array(dtype=float)  # l [m]
    inv_mass: wp.array(dtype=float)  # 1 / (rho l) of an interior particle [1/kg]
    bend_compliance: wp.array(dtype=float)  # l / EI of an interior joint [1/(N m)]
    stretch_compliance: wp.array(dtype=float)  # l / EA [m/N]
    radius: wp.array(dtype=float)  # rope radius [m]
    damping: wp.array(dtype=float)  # velocity drag [1/s]
    friction: wp.array(dtype=float)  # Coulomb coefficient [-]
    wall_step: wp.array(dtype=float)  # largest travel of a particle per substep, from the ring's wall [m]
    ring_centre: wp.array(dtype=wp.vec3)  # [m]
    ring_axis: wp.array(dtype=wp.vec3)  # unit insertion direction
    ring_inner: wp.array(dtype=float)  # r [m]
    ring_outer: wp.array(dtype=float)  # R [m]
    ring_depth: wp.array(dtype=float)  # h [m]
    ring_enabled: wp.array(dtype=int)  # 0 disables ring contact
    grasp_index: wp.array(dtype=int)  # clamped particle g
    clamped: wp.array(dtype=int)  # 1 while the gripper holds particle g
    gravity: wp.vec3  # [m/s^2]
    table_z: float  # table surface height [m]


@wp.struct
class StepScratch:
    """The substep's working arrays, for every environment; one thread uses row [e] of each.

    Shapes: E environments, n particles, n - 1 segments, each segment one constraint block of
    three rows (stretch, bend_1, bend_2). Only ``mu`` is carried from one substep to the next
    (the warm start); every other field is written before it is read within a substep, so a
    caller zeroes ``mu`` alone to forget the past. A row's multiplier lambda is in [N s^2] for
    stretch and [N m s^2] for bending (lambda / dt^2 is the row's force or moment).
    """

    x_start: wp.array2d(dtype=wp.vec3)
    """(E, n) positions at the substep's start [m]: the contact paths' origin, the velocity
    update's, and what a rejected substep returns to."""
    v_start: wp.array2d(dtype=wp.vec3)
    """(E, n) velocities at the substep's start [m/s], restored with x_start."""
    normal_1: wp.array2d(dtype=wp.vec3)
    """(E, n) unit normal of a particle's first contact (table or ring), zero when free."""
    normal_2: wp.array2d(dtype=wp.vec3)
    """(E, n) unit normal of a second contact, orthogonal to normal_1; zero unless normal_1 is set."""
    contact_depth: wp.array2d(dtype=float)
    """(E, n) how far the prediction was projected out of the surface [m]; zero when free, for a
    released contact, and in a correction iteration (whose iterate is on its surfaces)."""
    correction: wp.array2d(dtype=wp.vec3)
    """(E, n) J^T dlambda of the last solve [N s^2]; W times it is the particle's correction [m]."""
    warm_force: wp.array2d(dtype=wp.vec3)
    """(E, n) J^T mu, last substep's constraint forces at the current positions [N]."""
    x_kept: wp.array2d(dtype=wp.vec3)
    """(E, n) the iterate a correction Newton iteration starts from [m], restored if it does not
    improve it."""
    tangent: wp.array2d(dtype=wp.vec3)
    """(E, n - 1) unit tangent of each segment at the current iterate."""
    lengths: wp.array2d(dtype=wp.vec2)
    """(E, n - 1) (length [m], 1 / length [1/m]) of each segment at the current iterate."""
    jac: wp.array2d(dtype=wp.mat33)
    """(E, 3 (n - 1)) [e, 3 i + slot]: gradients of block i's rows with respect to particle
    block_base(i) + slot, one row per constraint (stretch [-], bend [1/m])."""
    minus_c: wp.array2d(dtype=wp.vec3)
    """(E, n - 1) -C of each block's rows (stretch [m], bend [-])."""
    compliance: wp.array2d(dtype=wp.vec3)
    """(E, n - 1) alpha / dt^2 of each block's rows (stretch [1/kg], bend [1/(kg m^2)])."""
    lower_1: wp.array2d(dtype=wp.mat33)
    """(E, n - 1) Cholesky factor block L_{i,i-1} of J W J^T + alpha / dt^2."""
    lower_2: wp.array2d(dtype=wp.mat33)
    """(E, n - 1) Cholesky factor block L_{i,i-2}."""
    diag_inv: wp.array2d(dtype=wp.mat33)
    """(E, n - 1) inverse of the diagonal factor block, L_ii^-1."""
    forward: wp.array2d(dtype=wp.vec3)
    """(E, n - 1) y = L^-1 b of the block solve's forward substitution, per row."""
    dlambda: wp.array2d(dtype=wp.vec3)
    """(E, n - 1) the Newton step of the multipliers, per row (stretch [N s^2], bend [N m s^2])."""
    lam: wp.array2d(dtype=wp.vec3)
    """(E, n - 1) the multipliers lambda reached, per row (stretch [N s^2], bend [N m s^2]):
    lambda_0 + dlambda after a solve, continued by the stretch sweeps and repair."""
    mu: wp.array2d(dtype=wp.vec3)
    """(E, n - 1) the multipliers the next solve starts from, / dt^2 (stretch [N], bend [N m]):
    last substep's at a substep's start (the warm start)."""
    thomas: wp.array2d(dtype=wp.vec2)
    """(E, n - 1) (c'_i, d'_i) of the stretch repair's forward elimination (Thomas algorithm):
    c' [-], d' [N s^2]."""
    stretch_dlambda: wp.array2d(dtype=float)
    """(E, n - 1) the stretch repair's Newton step of the stretch multipliers [N s^2]."""


@wp.struct
class Substep:
    """What one environment's substep needs besides its arrays, derived once per substep by
    ``substep_constants`` from the model, the step length and the gripper's pose."""

    e: int  # environment
    lane: int  # this thread's place among the rope's threads, 0 .. lanes - 1
    lanes: int  # threads that share the rope: lane k owns particles and blocks k, k + lanes, ...
    n: int  # particles
    g: int  # the clamped particle
    clamped: int  # 1 while the gripper holds particle g
    last_resort: int  # 1 when the caller cannot split the substep further
    w_interior: float  # inverse mass of an interior particle [1/kg]
    rest_length: float  # l [m]
    radius: float  # rope radius [m]
    friction: float  # Coulomb coefficient [-]
    dt: float  # substep length [s]
    dt2: float  # dt^2 [s^2]
    inv_dt: float  # [1/s]
    inv_dt2: float  # [1/s^2]
    stretch_alpha: float  # alpha / dt^2 of a stretch row [1/kg]
    bend_alpha: float  # alpha / dt^2 of an interior joint's bending rows [1/(kg m^2)]
    drag: float  # fraction of the velocity kept by the damping over one substep [-]
    max_speed: float  # speed cap of the prediction [m/s]
    gravity_dv: wp.vec3  # velocity gravity adds in one substep [m/s]
    floor_z: float  # lowest height of a particle's centre: the table plus the radius [m]
    pivot_floor: float  # smallest pivot [1/kg]: a row whose only free direction contacts removed stays solvable
    clamp_position: wp.vec3  # the gripper's position [m]
    clamp_tangent: wp.vec3  # the rope's direction in the jaws (the gripper's pitch, in the x-z plane)


@wp.func
def substep_constants(
    model: RopeModel, e: int, lane: int, lanes: int, n: int, pose: wp.vec4, dt: float, last_resort: int
) -> Substep:
    """Environment e's Substep for a step of length dt [s] that ends with the gripper at ``pose``
    (x, y, z, pitch), seen from lane ``lane`` of ``lanes``; ``last_resort`` is 1 when the step
    cannot be split further."""
    sub = Substep()
    sub.e = e
    sub.lane = lane
    sub.lanes = lanes
    sub.n = n
    sub.g = model.grasp_index[e]
    sub.clamped = model.clamped[e]
    sub.last_resort = last_resort
    sub.w_interior = model.inv_mass[e]
    sub.rest_length = model.rest_length[e]
    sub.radius = model.radius[e]
    sub.friction = model.friction[e]
    sub.dt = dt
    sub.dt2 = dt * dt
    sub.inv_dt = 1.0 / dt
    sub.inv_dt2 = sub.inv_dt * sub.inv_dt
    # XPBD's compliance enters the dual system as alpha / dt^2
    sub.stretch_alpha = model.stretch_compliance[e] * sub.inv_dt2
    sub.bend_alpha = model.bend_compliance[e] * sub.inv_dt2
    sub.drag = wp.max(0.0, 1.0 - model.damping[e] * dt)
    sub.max_speed = wp.min(MAX_SPEED * dt, model.wall_step[e]) * sub.inv_dt  # never further than the wall is thick
    sub.gravity_dv = model.gravity * dt
    sub.floor_z = model.table_z + sub.radius
    sub.pivot_floor = 1.0e-6 * sub.w_interior
    sub.clamp_position = wp.vec3(pose[0], pose[1], pose[2])
    sub.clamp_tangent = wp.vec3(wp.cos(pose[3]), 0.0, -wp.sin(pose[3]))
    return sub


@wp.func
def block_base(sub: Substep, i: int) -> int:
    """First of the three consecutive particles that block i's rows touch."""
    if sub.clamped == 0 or i >= sub.g:
        return i - 1
    return i


@wp.func
def particle_inv_mass(sub: Substep, p: int) -> float:
    if sub.clamped != 0 and p == sub.g:
        return 0.0
    if p == 0 or p == sub.n - 1:
        return 2.0 * sub.w_interior  # end particles carry half a segment
    return sub.w_interior


@wp.func
def bend_frames(ta: wp.vec3, tb: wp.vec3):
    """Two unit directions perpendicular to the mean tangent (the first in the x-z plane when the
    rope is) and to each other: the axes of a joint's two bending rows."""
    m = ta + tb
    if wp.length(m) < 1.0e-6:
        m = wp.vec3(-ta[2], 0.0, ta[0])
    m = wp.normalize(m)
    d = wp.cross(wp.vec3(0.0, 1.0, 0.0), m)
    if wp.length(d) < 1.0e-4:
        d = wp.cross(wp.vec3(1.0, 0.0, 0.0), m)
    d1 = wp.normalize(d)
    return d1, wp.cross(m, d1)


@wp.func
def project_tangent(t: wp.vec3, d: wp.vec3, inv_len: float) -> wp.vec3:
    """(I - t t^T) d / |e|: derivative of d . t with respect to the segment's end."""
    return (d - t * wp.dot(t, d)) * inv_len


@wp.func
def apply_inverse_mass(w: float, n1: wp.vec3, n2: wp.vec3, v: wp.vec3) -> wp.vec3:
    """W_p v with contact normals removed: the solve cannot move a particle into a surface."""
    return (v - n1 * wp.dot(n1, v) - n2 * wp.dot(n2, v)) * w


@wp.struct
class RingGeom:
    """One environment's ring, loaded once per launch."""

    centre: wp.vec3
    axis: wp.vec3
    inner: float
    outer: float
    depth: float
    enabled: int


@wp.func
def load_ring(model: RopeModel, e: int) -> RingGeom:
    ring = RingGeom()
    ring.centre = model.ring_centre[e]
    ring.axis = model.ring_axis[e]
    ring.inner = model.ring_inner[e]
    ring.outer = model.ring_outer[e]
    ring.depth = model.ring_depth[e]
    ring.enabled = model.ring_enabled[e]
    return ring


@wp.func
def add_contact_normal(n1: wp.vec3, n2: wp.vec3, normal: wp.vec3):
    """Record a contact normal: in the first free slot, or orthogonalised into the second."""
    if wp.length(n1) == 0.0:
        return normal, n2
    o = normal - n1 * wp.dot(n1, normal)
    if wp.length(o) > 1.0e-6:
        return n1, wp.normalize(o)
    return n1, n2


@wp.func
def ring_contact(ring: RingGeom, x: wp.vec3, x_start: wp.vec3, radius: float):
    """Project a particle of the given radius out of the ring solid.

    Returns (projected x, outward normal, depth); depth 0 means no contact. The solid is a
    rectangle [inner, outer] x [-depth/2, depth/2] in (rho, u), revolved about the axis. A centre
    outside the solid but closer than ``radius`` is pushed along the exact distance gradient
    (rounded edges, smooth sliding). A centre inside the solid leaves through the face that the
    path x_start -> x crossed (continuous detection within one substep), never the far side.
    """
    if ring.enabled == 0:
        return x, wp.vec3(0.0), 0.0
    c = ring.centre
    a = ring.axis
    d = x - c
    half = 0.5 * ring.depth
    reach_rho = ring.outer + radius
    reach_u = half + radius
    if wp.dot(d, d) > reach_rho * reach_rho + reach_u * reach_u:  # outside the ring's bounding sphere
        return x, wp.vec3(0.0), 0.0
    u = wp.dot(d, a)
    radial = d - a * u
    rho = wp.length(radial)
    radial_dir = radial / wp.max(rho, 1.0e-9)
    if rho <= 1.0e-9:
        radial_dir = wp.normalize(wp.cross(a, wp.vec3(0.0, 1.0, 0.0)))
    mid = 0.5 * (ring.inner + ring.outer)
    half_wall = 0.5 * (ring.outer - ring.inner)
    # 2D box distance in (rho, u)
    qx = wp.abs(rho - mid) - half_wall
    qy = wp.abs(u) - half
    sx = wp.sign(rho - mid)
    sy = wp.sign(u)
    if qx > 0.0 or qy > 0.0:
        ox = wp.max(qx, 0.0)
        oy = wp.max(qy, 0.0)
        dist = wp.sqrt(ox * ox + oy * oy)
        if dist >= radius:
            return x, wp.vec3(0.0), 0.0
        normal = wp.normalize(radial_dir * (sx * ox) + a * (sy * oy))
        return x + normal * (radius - dist), normal, radius - dist
    # centre inside the solid: pick the face the substep's path entered through
    d0 = x_start - c
    u0 = wp.dot(d0, a)
    rho0 = wp.length(d0 - a * u0)
    p_in = rho - ring.inner
    p_out = ring.outer - rho
    p_ceil = u + half
    p_floor = half - u
    big = 1.0e6
    q_in = big
    q_out = big
    q_ceil = big
    q_floor = big
    if rho0 <= ring.inner:
        q_in = p_in
    if rho0 >= ring.outer:
        q_out = p_out
    if u0 <= -half:
        q_ceil = p_ceil
    if u0 >= half:
        q_floor = p_floor
    if wp.min(wp.min(q_in, q_out), wp.min(q_ceil, q_floor)) >= big:
        q_in = p_in  # started inside: fall back to the nearest face
        q_out = p_out
        q_ceil = p_ceil
        q_floor = p_floor
    best = wp.min(wp.min(q_in, q_out), wp.min(q_ceil, q_floor))
    if best == q_in:
        return c + a * u + radial_dir * (ring.inner - radius), -radial_dir, p_in + radius
    if best == q_out:
        return c + a * u + radial_dir * (ring.outer + radius), radial_dir, p_out + radius
    if best == q_ceil:
        return x - a * (p_ceil + radius), -a, p_ceil + radius
    return x + a * (p_floor + radius), a, p_floor + radius


@wp.func
def build_block(scratch: StepScratch, sub: Substep, i: int):
    """Evaluate block i's rows (stretch, bend_1, bend_2) from the segments' unit tangents and
    (length, 1 / length): -C into minus_c, alpha / dt^2 into compliance, and one gradient matrix
    per particle slot into jac (row r = dC_r / dx of particle base + slot)."""
    e = sub.e
    zero = wp.vec3(0.0)
    # stretch row: C = |x_{i+1} - x_i| - l
    t = scratch.tangent[e, i]
    length = scratch.lengths[e, i]
    s0 = zero
    s1 = -t
    s2 = t
    if block_base(sub, i) == i:  # particle i sits in slot 0 left of the clamp, slot 1 right of it
        s0 = -t
        s1 = t
        s2 = zero
    # bending rows: C_k = d_k . (t_b - t_a) for the two directions d_k normal to the mean tangent
    kind = 0  # 0 inactive, 1 full joint, 2 half joint with the clamp behind, 3 half joint ahead
    j = i  # the joint's second segment (a full joint bends segment j - 1 against segment j)
    if sub.clamped != 0 and i == sub.g:
        kind = 2
    elif sub.clamped != 0 and i == sub.g - 1:
        kind = 3
    elif sub.clamped != 0 and i < sub.g:
        kind = 1
        j = i + 1
    elif i >= 1:
        kind = 1
    if kind == 0:
        scratch.jac[e, 3 * i] = wp.matrix_from_rows(s0, zero, zero)
        scratch.jac[e, 3 * i + 1] = wp.matrix_from_rows(s1, zero, zero)
        scratch.jac[e, 3 * i + 2] = wp.matrix_from_rows(s2, zero, zero)
        scratch.minus_c[e, i] = wp.vec3(-(length[0] - sub.rest_length), 0.0, 0.0)
        scratch.compliance[e, i] = wp.vec3(sub.stretch_alpha, 1.0, 1.0)
        return
    ta = sub.clamp_tangent
    tb = sub.clamp_tangent
    inv_a = 0.0
    inv_b = 0.0
    alpha = sub.bend_alpha
    if kind == 1:
        ta = scratch.tangent[e, j - 1]
        tb = scratch.tangent[e, j]
        inv_a = scratch.lengths[e, j - 1][1]
        inv_b = scratch.lengths[e, j][1]
    elif kind == 2:
        inv_b = length[1]
        tb = t
        alpha = 0.5 * sub.bend_alpha
    else:
        inv_a = length[1]
        ta = t
        alpha = 0.5 * sub.bend_alpha
    d1, d2 = bend_frames(ta, tb)
    ga1 = project_tangent(ta, d1, inv_a)  # derivative of d . t_a wrt its segment's end
    gb1 = project_tangent(tb, d1, inv_b)
    ga2 = project_tangent(ta, d2, inv_a)
    gb2 = project_tangent(tb, d2, inv_b)
    b11 = -ga1 - gb1
    b12 = -ga2 - gb2
    if kind != 1:  # a half joint moves only its free end (slot 2 ahead of the clamp, 0 behind it)
        b11 = zero
        b12 = zero
    scratch.jac[e, 3 * i] = wp.matrix_from_rows(s0, ga1, ga2)
    scratch.jac[e, 3 * i + 1] = wp.matrix_from_rows(s1, b11, b12)
    scratch.jac[e, 3 * i + 2] = wp.matrix_from_rows(s2, gb1, gb2)
    scratch.minus_c[e, i] = wp.vec3(-(length[0] - sub.rest_length), -wp.dot(d1, tb - ta), -wp.dot(d2, tb - ta))
    scratch.compliance[e, i] = wp.vec3(sub.stretch_alpha, alpha, alpha)


@wp.func
def build_jacobian(x: wp.array2d(dtype=wp.vec3), scratch: StepScratch, sub: Substep):
    """All blocks' rows at positions x; each segment's tangent and length are computed once."""
    e = sub.e
    for i in range(sub.lane, sub.n - 1, sub.lanes):
        seg = x[e, i + 1] - x[e, i]
        length = wp.length(seg)
        inv = 1.0 / wp.max(length, 1.0e-12)
        scratch.tangent[e, i] = seg * inv
        scratch.lengths[e, i] = wp.vec2(length, inv)
    lane_barrier(sub.lanes)  # a block reads its neighbours' tangents
    for i in range(sub.lane, sub.n - 1, sub.lanes):
        build_block(scratch, sub, i)
    lane_barrier(sub.lanes)


@wp.func
def jacobian_transpose_times(
    jac: wp.array2d(dtype=wp.mat33), values: wp.array2d(dtype=wp.vec3), out: wp.array2d(dtype=wp.vec3), sub: Substep
):
    """out[p] = sum over blocks i of J_i(p)^T values[i]: per-particle J^T v. A particle is touched
    by blocks p - 2 .. p + 1 at most (a block's three particles start at i - 1 or i); they are
    summed in increasing i, whichever lane owns the particle."""
    e = sub.e
    n = sub.n
    for p in range(sub.lane, n, sub.lanes):
        total = wp.vec3(0.0)
        for k in range(4):
            i = p - 2 + k
            if i >= 0 and i < n - 1:
                slot = p - block_base(sub, i)
                if slot >= 0 and slot <= 2:
                    total = total + wp.transpose(jac[e, 3 * i + slot]) @ values[e, i]
        out[e, p] = total
    lane_barrier(sub.lanes)


@wp.func
def weighted_rows(m: wp.mat33, w: float, n1: wp.vec3, n2: wp.vec3) -> wp.mat33:
    """Each row of m times W_p = w (I - n1 n1^T - n2 n2^T): gradients with contact normals removed."""
    if n1[0] == 0.0 and n1[1] == 0.0 and n1[2] == 0.0:  # a free particle (n2 is set only with n1)
        return m * w
    return (m - wp.outer(m @ n1, n1) - wp.outer(m @ n2, n2)) * w


@wp.func
def lower_cholesky_inverse(s: wp.mat33, floor: wp.vec3) -> wp.mat33:
    """L^-1 for the lower Cholesky factor L of the symmetric 3x3 block s (pivot k at least floor[k])."""
    l00 = wp.sqrt(wp.max(s[0, 0], floor[0]))
    i00 = 1.0 / l00
    l10 = s[1, 0] * i00
    l20 = s[2, 0] * i00
    l11 = wp.sqrt(wp.max(s[1, 1] - l10 * l10, floor[1]))
    i11 = 1.0 / l11
    l21 = (s[2, 1] - l20 * l10) * i11
    l22 = wp.sqrt(wp.max(s[2, 2] - l20 * l20 - l21 * l21, floor[2]))
    i22 = 1.0 / l22
    i10 = -l10 * i00 * i11
    i21 = -l21 * i11 * i22
    i20 = -(l20 * i00 + l21 * i10) * i22
    return wp.mat33(i00, 0.0, 0.0, i10, i11, 0.0, i20, i21, i22)


@wp.func
def assemble_block_row(scratch: StepScratch, sub: Substep, i: int):
    """Block row i of J W J^T + alpha / dt^2: the blocks (i, i), (i, i - 1) and (i, i - 2).

    Block i couples to block k through every particle both touch; W_p = w (I - n n^T) of a
    particle in contact removes its normal direction. The diagonal is kept at least
    ``pivot_floor`` so that a row whose only free direction a contact removed stays solvable.
    """
    e = sub.e
    n = sub.n
    zero3 = wp.mat33(0.0)
    base = block_base(sub, i)
    base_1 = block_base(sub, i - 1)
    base_2 = block_base(sub, i - 2)
    c = scratch.compliance[e, i]
    a0 = wp.mat33(c[0], 0.0, 0.0, 0.0, c[1], 0.0, 0.0, 0.0, c[2])  # block (i, i)
    a1 = zero3  # block (i, i - 1)
    a2 = zero3  # block (i, i - 2)
    for slot in range(3):
        p = base + slot
        if p >= 0 and p < n:
            w = particle_inv_mass(sub, p)
            if w > 0.0:
                jp = scratch.jac[e, 3 * i + slot]
                wj = weighted_rows(jp, w, scratch.normal_1[e, p], scratch.normal_2[e, p])
                a0 = a0 + wj @ wp.transpose(jp)
                s1 = p - base_1
                if i >= 1 and s1 >= 0 and s1 <= 2:
                    a1 = a1 + wj @ wp.transpose(scratch.jac[e, 3 * (i - 1) + s1])
                s2 = p - base_2
                if i >= 2 and s2 >= 0 and s2 <= 2:
                    a2 = a2 + wj @ wp.transpose(scratch.jac[e, 3 * (i - 2) + s2])
    for k in range(3):
        a0[k, k] = wp.max(a0[k, k], sub.pivot_floor)
    return a0, a1, a2


@wp.func
def solve_constraints(scratch: StepScratch, sub: Substep):
    """One exact Newton step on all constraints of env e (rows from ``build_jacobian``, contacts
    from the normals), starting from the multipliers lambda_0 = mu dt^2 (already applied in the
    prediction). Writes dlambda, J^T dlambda into ``correction`` and the total multipliers
    lambda_0 + dlambda into ``lam``.

    J W J^T + alpha / dt^2 is block banded: 3x3 blocks (one per segment), block i coupled to
    i - 1 and i - 2 only. One pass over the blocks assembles block row i, factors it (block
    Cholesky, L_ii kept as its inverse) and runs the forward substitution; the factor blocks of the
    two previous rows ride along in registers, and only what the back substitution needs is
    stored (lower_1 = L_{i,i-1}, lower_2 = L_{i,i-2}, diag_inv = L_ii^-1).

    With several lanes, the block rows are assembled in parallel first (into the factor's own
    arrays, which the factorisation reads before it overwrites them); the factorisation and the
    substitutions, a chain of dependent blocks, run on lane 0.
    """
    e = sub.e
    nb = sub.n - 1
    dt2 = sub.dt2
    if sub.lanes > 1:
        for i in range(sub.lane, nb, sub.lanes):
            b0, b1, b2 = assemble_block_row(scratch, sub, i)
            scratch.diag_inv[e, i] = b0
            scratch.lower_1[e, i] = b1
            scratch.lower_2[e, i] = b2
        lane_barrier(sub.lanes)
    if sub.lane == 0:
        factor_and_substitute(scratch, sub)
    lane_barrier(sub.lanes)
    # J^T dlambda per particle
    jacobian_transpose_times(scratch.jac, scratch.dlambda, scratch.correction, sub)
    for i in range(sub.lane, nb, sub.lanes):
        scratch.lam[e, i] = scratch.dlambda[e, i] + scratch.mu[e, i] * dt2
    lane_barrier(sub.lanes)


@wp.func
def factor_and_substitute(scratch: StepScratch, sub: Substep):
    """The block Cholesky factorisation of J W J^T + alpha / dt^2 with its forward substitution,
    then the back substitution into dlambda (one thread: each block needs the two before it)."""
    e = sub.e
    nb = sub.n - 1
    dt2 = sub.dt2
    zero3 = wp.mat33(0.0)
    y_1 = wp.vec3(0.0)  # forward-substitution values of blocks i - 1 and i - 2
    y_2 = wp.vec3(0.0)
    lower_prev = zero3  # L_{i-1, i-2}
    inv_1 = zero3  # L_{i-1, i-1}^-1 and L_{i-2, i-2}^-1
    inv_2 = zero3
    for i in range(nb):
        a0 = zero3
        a1 = zero3
        a2 = zero3
        if sub.lanes > 1:  # assembled by the lanes
            a0 = scratch.diag_inv[e, i]
            a1 = scratch.lower_1[e, i]
            a2 = scratch.lower_2[e, i]
        else:
            a0, a1, a2 = assemble_block_row(scratch, sub, i)
        l2 = a2 @ wp.transpose(inv_2)  # L_{i, i-2}
        l1 = (a1 - l2 @ wp.transpose(lower_prev)) @ wp.transpose(inv_1)  # L_{i, i-1}
        schur = a0 - l2 @ wp.transpose(l2) - l1 @ wp.transpose(l1)
        # a pivot below float32's rounding of its own diagonal is a dependent row, not a value
        floor = wp.vec3(a0[0, 0], a0[1, 1], a0[2, 2]) * SCHUR_PIVOT_FLOOR
        inv_0 = lower_cholesky_inverse(schur, floor)
        b = scratch.minus_c[e, i] - wp.cw_mul(scratch.compliance[e, i], scratch.mu[e, i]) * dt2  # -C - alpha~ lambda_0
        y = inv_0 @ (b - l1 @ y_1 - l2 @ y_2)
        scratch.lower_1[e, i] = l1
        scratch.lower_2[e, i] = l2
        scratch.diag_inv[e, i] = inv_0
        scratch.forward[e, i] = y
        lower_prev = l1
        inv_2 = inv_1
        inv_1 = inv_0
        y_2 = y_1
        y_1 = y
    # back substitution: dlambda_i = L_ii^-T (y_i - L_{i+1,i}^T dlambda_{i+1} - L_{i+2,i}^T dlambda_{i+2})
    d_1 = wp.vec3(0.0)
    d_2 = wp.vec3(0.0)
    for ii in range(nb):
        i = nb - 1 - ii
        y = scratch.forward[e, i]
        if i + 1 < nb:
            y = y - wp.transpose(scratch.lower_1[e, i + 1]) @ d_1
        if i + 2 < nb:
            y = y - wp.transpose(scratch.lower_2[e, i + 2]) @ d_2
        d_0 = wp.transpose(scratch.diag_inv[e, i]) @ y
        scratch.dlambda[e, i] = d_0
        d_2 = d_1
        d_1 = d_0


@wp.func
def positions_finite(x: wp.array2d(dtype=wp.vec3), e: int, n: int, lane: int, lanes: int) -> int:
    """1 while every particle is finite and within 100 m of the origin (the world's bound)."""
    outside = int(0)
    for p in range(lane, n, lanes):
        if not (wp.dot(x[e, p], x[e, p]) < 1.0e4):  # also true for NaN
            outside = 1
            break
    if lanes_sum(outside, lanes) > 0:
        return 0
    return 1


@wp.func
def stretch_residual(x: wp.array2d(dtype=wp.vec3), scratch: StepScratch, sub: Substep) -> float:
    """Largest |C + alpha lambda| of the stretch rows [m]."""
    e = sub.e
    residual = float(0.0)
    for i in range(sub.lane, sub.n - 1, sub.lanes):
        gap = sub.rest_length - wp.length(x[e, i + 1] - x[e, i]) - sub.stretch_alpha * scratch.lam[e, i][0]
        residual = wp.max(residual, wp.abs(gap))
    return lanes_max(residual, sub.lanes)


@wp.func
def stretch_newton(x: wp.array2d(dtype=wp.vec3), scratch: StepScratch, sub: Substep):
    """One Newton iteration on the stretch rows alone: their J W J^T is tridiagonal (segments
    share one particle), solved exactly by the Thomas algorithm (on lane 0); the multipliers
    continue in lam."""
    e = sub.e
    n = sub.n
    for i in range(sub.lane, n - 1, sub.lanes):
        seg = x[e, i + 1] - x[e, i]
        length = wp.length(seg)
        scratch.tangent[e, i] = seg / wp.max(length, 1.0e-12)
        scratch.lengths[e, i] = wp.vec2(length, 1.0 / wp.max(length, 1.0e-12))
    lane_barrier(sub.lanes)
    if sub.lane == 0:
        thomas_solve(x, scratch, sub)
    lane_barrier(sub.lanes)


@wp.func
def thomas_solve(x: wp.array2d(dtype=wp.vec3), scratch: StepScratch, sub: Substep):
    """The tridiagonal stretch system of ``stretch_newton`` solved and applied (one thread)."""
    e = sub.e
    n = sub.n
    # forward elimination of the rows sub_diag dlambda_{i-1} + diag dlambda_i + sup dlambda_{i+1} = gap_i
    prev_c = float(0.0)
    prev_d = float(0.0)
    for i in range(n - 1):
        wa = particle_inv_mass(sub, i)
        wb = particle_inv_mass(sub, i + 1)
        t = scratch.tangent[e, i]
        wta = apply_inverse_mass(wa, scratch.normal_1[e, i], scratch.normal_2[e, i], t)
        wtb = apply_inverse_mass(wb, scratch.normal_1[e, i + 1], scratch.normal_2[e, i + 1], t)
        diag = wp.dot(t, wta) + wp.dot(t, wtb) + sub.stretch_alpha + sub.pivot_floor
        sub_diag = float(0.0)  # coupling with segment i - 1 through particle i
        if i > 0:
            sub_diag = -wp.dot(scratch.tangent[e, i - 1], wta)
        sup = float(0.0)  # coupling with segment i + 1 through particle i + 1
        if i + 1 < n - 1:
            sup = -wp.dot(scratch.tangent[e, i + 1], wtb)
        gap = sub.rest_length - scratch.lengths[e, i][0] - sub.stretch_alpha * scratch.lam[e, i][0]
        pivot = diag - sub_diag * prev_c
        prev_c = sup / pivot
        prev_d = (gap - sub_diag * prev_d) / pivot
        scratch.thomas[e, i] = wp.vec2(prev_c, prev_d)
    # back substitution, then x_i -= W_i t_i dlambda_i and x_{i+1} += W_{i+1} t_i dlambda_i with the
    # tangents the system was built from
    dlam_next = float(0.0)
    for ii in range(n - 1):
        i = n - 2 - ii
        cd = scratch.thomas[e, i]
        dlam_next = cd[1] - cd[0] * dlam_next
        scratch.stretch_dlambda[e, i] = dlam_next
    for i in range(n - 1):
        dlam = scratch.stretch_dlambda[e, i]
        t = scratch.tangent[e, i]
        wa = particle_inv_mass(sub, i)
        wb = particle_inv_mass(sub, i + 1)
        lam_block = scratch.lam[e, i]
        scratch.lam[e, i] = wp.vec3(lam_block[0] + dlam, lam_block[1], lam_block[2])
        x[e, i] = x[e, i] - apply_inverse_mass(wa, scratch.normal_1[e, i], scratch.normal_2[e, i], t) * dlam
        wtb = apply_inverse_mass(wb, scratch.normal_1[e, i + 1], scratch.normal_2[e, i + 1], t)
        x[e, i + 1] = x[e, i + 1] + wtb * dlam


@wp.func
def gripper_pose(gripper: wp.array2d(dtype=wp.vec4), e: int, frame: int, alpha: float) -> wp.vec4:
    return gripper[e, frame] * (1.0 - alpha) + gripper[e, frame + 1] * alpha


@wp.func
def warm_start(x: wp.array2d(dtype=wp.vec3), scratch: StepScratch, sub: Substep):
    """Last substep's constraint forces J(x)^T mu, with J at the current positions, into
    ``warm_force``: they are part of the prediction, so a rope at rest predicts itself and the
    Newton step is tiny. The warm start obeys the same trust region as the Newton step: far from
    equilibrium it is shortened, so last substep's large impulse is not replayed at full strength."""
    e = sub.e
    n = sub.n
    build_jacobian(x, scratch, sub)
    jacobian_transpose_times(scratch.jac, scratch.mu, scratch.warm_force, sub)
    warm_largest = float(0.0)
    for p in range(sub.lane, n, sub.lanes):
        w = particle_inv_mass(sub, p)
        warm_largest = wp.max(warm_largest, wp.length(scratch.warm_force[e, p]) * w * sub.dt * sub.dt)
    warm_largest = lanes_max(warm_largest, sub.lanes)
    if warm_largest > TRUST_REGION * sub.rest_length:
        shrink_warm = TRUST_REGION * sub.rest_length / warm_largest
        for p in range(sub.lane, n, sub.lanes):
            scratch.warm_force[e, p] = scratch.warm_force[e, p] * shrink_warm
        for i in range(sub.lane, n - 1, sub.lanes):
            scratch.mu[e, i] = scratch.mu[e, i] * shrink_warm
        lane_barrier(sub.lanes)


@wp.func
def predict(
    x: wp.array2d(dtype=wp.vec3), v: wp.array2d(dtype=wp.vec3), scratch: StepScratch, ring: RingGeom, sub: Substep
) -> int:
    """The prediction x* = x + dt v' + dt^2 W J^T mu, with v' the damped velocity plus gravity's
    (capped at ``max_speed``), then every particle projected out of the table and the ring: the
    projection is part of x*, and its normal and depth set up the solve's contacts. The clamped
    particle goes to the gripper. Saves the substep's start in x_start, v_start; returns 1 when a
    particle touches a surface."""
    e = sub.e
    zero = wp.vec3(0.0)
    touching = int(0)
    for p in range(sub.lane, sub.n, sub.lanes):
        xp = x[e, p]
        scratch.x_start[e, p] = xp
        scratch.v_start[e, p] = v[e, p]
        scratch.normal_1[e, p] = zero
        scratch.normal_2[e, p] = zero
        scratch.contact_depth[e, p] = 0.0
        if sub.clamped != 0 and p == sub.g:
            x[e, p] = sub.clamp_position
            continue
        vp = v[e, p] * sub.drag + sub.gravity_dv  # drag acts on motion only, never on the static load
        speed = wp.length(vp)
        if speed > sub.max_speed:
            vp = vp * (sub.max_speed / speed)
        xs = xp + vp * sub.dt + scratch.warm_force[e, p] * (particle_inv_mass(sub, p) * sub.dt * sub.dt)
        n1 = zero
        n2 = zero
        dep = float(0.0)
        if xs[2] < sub.floor_z:
            dep = sub.floor_z - xs[2]
            xs = wp.vec3(xs[0], xs[1], sub.floor_z)
            n1 = wp.vec3(0.0, 0.0, 1.0)
        xr, nr, dr = ring_contact(ring, xs, xp, sub.radius)
        if dr > 0.0:
            xs = xr
            n1, n2 = add_contact_normal(n1, n2, nr)
            dep = wp.max(dep, dr)
        x[e, p] = xs
        if dep > 0.0:
            touching = 1
        scratch.normal_1[e, p] = n1
        scratch.normal_2[e, p] = n2
        scratch.contact_depth[e, p] = dep
    lane_barrier(sub.lanes)
    return int(lanes_sum(touching, sub.lanes) > 0)


@wp.func
def release_pulling_contacts(scratch: StepScratch, sub: Substep) -> int:
    """Drop the contacts that the last solve pulls away from their surface; returns how many.

    n . J^T dlambda is the solve's normal impulse on the particle (W^-1 times its normal
    correction [N s^2]), and contact_depth / w the impulse with which the projection pressed it out. A
    contact is released only when the solve pulls harder than the projection pressed (its total
    normal impulse turns negative): a resting contact whose small correction points outwards keeps
    its contact instead of chattering. A released particle is not remembered: the warm start
    predicts it off the surface next substep (starting it free there as well made resting
    contacts chatter)."""
    e = sub.e
    zero = wp.vec3(0.0)
    released = int(0)
    for p in range(sub.lane, sub.n, sub.lanes):
        n1 = scratch.normal_1[e, p]
        n2 = scratch.normal_2[e, p]
        fp = scratch.correction[e, p]
        thr = scratch.contact_depth[e, p] / wp.max(particle_inv_mass(sub, p), 1.0e-20)
        pull2 = wp.dot(n2, fp) > thr
        pull1 = wp.dot(n1, fp) > thr
        if pull2:
            scratch.normal_2[e, p] = zero
            released = released + 1
        if pull1:
            scratch.normal_1[e, p] = scratch.normal_2[e, p]
            scratch.normal_2[e, p] = zero
            released = released + 1
        if wp.length(scratch.normal_1[e, p]) == 0.0:
            scratch.contact_depth[e, p] = 0.0
    lane_barrier(sub.lanes)
    return lanes_sum(released, sub.lanes)


@wp.func
def solve_active_set(scratch: StepScratch, sub: Substep, first_pass: int, solves: wp.array(dtype=int)):
    """Exact solves with the active contacts: a contact the solve pulls away from its surface is
    dropped and the solve repeated, so contacts stay unilateral and consistent. Passes
    ``first_pass`` to ACTIVE_SET_PASSES - 1; the last keeps the contacts it has."""
    for attempt in range(first_pass, ACTIVE_SET_PASSES):
        solve_constraints(scratch, sub)
        if sub.lane == 0:
            solves[sub.e] = solves[sub.e] + 1
        if attempt == ACTIVE_SET_PASSES - 1:
            break
        if release_pulling_contacts(scratch, sub) == 0:
            break


@wp.func
def trust_region(scratch: StepScratch, sub: Substep) -> int:
    """A Newton step that would move a particle more than TRUST_REGION segments (a stiff rope
    released far from equilibrium) is shortened as a whole, multipliers with it; later substeps
    finish it. Returns 1 when it shortened the step."""
    e = sub.e
    n = sub.n
    largest = float(0.0)
    for p in range(sub.lane, n, sub.lanes):
        w = particle_inv_mass(sub, p)
        step = apply_inverse_mass(w, scratch.normal_1[e, p], scratch.normal_2[e, p], scratch.correction[e, p])
        largest = wp.max(largest, wp.length(step))
    largest = lanes_max(largest, sub.lanes)
    limit = TRUST_REGION * sub.rest_length
    if largest > limit:
        shrink = limit / largest
        for p in range(sub.lane, n, sub.lanes):
            scratch.correction[e, p] = scratch.correction[e, p] * shrink
        for i in range(sub.lane, n - 1, sub.lanes):
            warm_lambda = scratch.mu[e, i] * sub.dt2
            scratch.lam[e, i] = warm_lambda + (scratch.lam[e, i] - warm_lambda) * shrink
        lane_barrier(sub.lanes)
        return 1
    return 0


@wp.func
def coulomb_friction(x: wp.vec3, x_start: wp.vec3, n1: wp.vec3, n2: wp.vec3, load: float, friction: float) -> wp.vec3:
    """Coulomb friction on a particle's tangential travel over the substep, with its normal load
    [m]: travel up to friction * load is cancelled (sticking), longer travel shortened by that
    much (sliding)."""
    travel = x - x_start
    tangential = travel - n1 * wp.dot(n1, travel) - n2 * wp.dot(n2, travel)
    tl = wp.length(tangential)
    limit = friction * load
    if tl <= limit:
        return x - tangential
    return x - tangential * (limit / tl)


@wp.func
def apply_correction(x: wp.array2d(dtype=wp.vec3), scratch: StepScratch, sub: Substep, with_friction: int):
    """x += W J^T dlambda, then (``with_friction``: in the first Newton iteration) Coulomb
    friction at each contact. A contact's normal load [m] is its projection depth plus the normal
    correction with which the solve pressed the particle against the surface, both distances."""
    e = sub.e
    for p in range(sub.lane, sub.n, sub.lanes):
        w = particle_inv_mass(sub, p)
        if w > 0.0:
            n1 = scratch.normal_1[e, p]
            n2 = scratch.normal_2[e, p]
            fp = scratch.correction[e, p]
            xn = x[e, p] + apply_inverse_mass(w, n1, n2, fp)
            if with_friction != 0:
                load = scratch.contact_depth[e, p] - wp.min(wp.dot(n1, fp), 0.0) * w - wp.min(wp.dot(n2, fp), 0.0) * w
                if load > 0.0 and wp.length(n1) > 0.0:
                    xn = coulomb_friction(xn, scratch.x_start[e, p], n1, n2, load, sub.friction)
            x[e, p] = xn
    lane_barrier(sub.lanes)


@wp.func
def project_new_contacts(x: wp.array2d(dtype=wp.vec3), scratch: StepScratch, ring: RingGeom, sub: Substep) -> int:
    """Particles the solve pulled into a surface they were not touching at prediction: project them
    out and hold them there (a new contact normal) for the sweeps that follow. Returns 1 when a
    particle is in contact."""
    e = sub.e
    touching = int(0)
    for p in range(sub.lane, sub.n, sub.lanes):
        if particle_inv_mass(sub, p) > 0.0:
            xn = x[e, p]
            n1 = scratch.normal_1[e, p]
            if xn[2] < sub.floor_z:
                xn = wp.vec3(xn[0], xn[1], sub.floor_z)
                if wp.length(n1) == 0.0:
                    n1 = wp.vec3(0.0, 0.0, 1.0)
            xr, nr, dr = ring_contact(ring, xn, scratch.x_start[e, p], sub.radius)
            n2 = scratch.normal_2[e, p]
            if dr > 0.0:
                xn = xr
                n1, n2 = add_contact_normal(n1, n2, nr)
            if wp.length(n1) > 0.0:
                touching = 1
            scratch.normal_1[e, p] = n1
            scratch.normal_2[e, p] = n2
            x[e, p] = xn
    lane_barrier(sub.lanes)
    return int(lanes_sum(touching, sub.lanes) > 0)


@wp.func
def stretch_sweeps(x: wp.array2d(dtype=wp.vec3), scratch: StepScratch, sub: Substep):
    """Nonlinear Gauss-Seidel sweeps on the stretch rows, continuing from the Newton multipliers
    (alternating direction): they remove what the linearisation left when segments rotate fast,
    and have the same fixed point, so statics are untouched. Gauss-Seidel is sequential: lane 0
    sweeps."""
    if sub.lane == 0:
        gauss_seidel_stretch(x, scratch, sub)
    lane_barrier(sub.lanes)


@wp.func
def gauss_seidel_stretch(x: wp.array2d(dtype=wp.vec3), scratch: StepScratch, sub: Substep):
    """The sweeps of ``stretch_sweeps`` (one thread)."""
    e = sub.e
    n = sub.n
    for sweep in range(STRETCH_SWEEPS):
        for ii in range(n - 1):
            i = ii
            if sweep % 2 == 1:
                i = n - 2 - ii
            wa = particle_inv_mass(sub, i)
            wb = particle_inv_mass(sub, i + 1)
            seg = x[e, i + 1] - x[e, i]
            seg_len = wp.length(seg)
            t = seg / wp.max(seg_len, 1.0e-12)
            wta = apply_inverse_mass(wa, scratch.normal_1[e, i], scratch.normal_2[e, i], t)
            wtb = apply_inverse_mass(wb, scratch.normal_1[e, i + 1], scratch.normal_2[e, i + 1], t)
            lam_block = scratch.lam[e, i]
            lam = lam_block[0]
            gap = sub.rest_length - seg_len - sub.stretch_alpha * lam
            dlam = gap / (wp.dot(t, wta) + wp.dot(t, wtb) + sub.stretch_alpha + sub.pivot_floor)
            scratch.lam[e, i] = wp.vec3(lam + dlam, lam_block[1], lam_block[2])
            x[e, i] = x[e, i] - wta * dlam
            x[e, i + 1] = x[e, i + 1] + wtb * dlam


@wp.func
def stretch_repair(x: wp.array2d(dtype=wp.vec3), scratch: StepScratch, sub: Substep, residual: float) -> float:
    """A step the trust region shortened is a linearised rotation cut short, which stretches the
    rope: Newton iterations on the stretch rows alone put it back on its lengths, so it is
    accepted as the partial progress it is (instead of being split into steps that the trust
    region would shorten again, whose corrections would become spurious velocity). Returns the
    stretch residual [m] reached."""
    tolerance = RESIDUAL_TOLERANCE * sub.rest_length
    for _repair in range(REPAIR_ITERATIONS):
        if not (residual > tolerance):
            break
        stretch_newton(x, scratch, sub)
        residual = stretch_residual(x, scratch, sub)
    return residual


@wp.func
def keep_iterate(x: wp.array2d(dtype=wp.vec3), scratch: StepScratch, sub: Substep):
    """Start a correction Newton iteration from here: its solve continues from the multipliers
    reached (mu), and the iterate is kept in case the iteration does not improve it. The iterate
    is on its surfaces, so no contact has a projection depth."""
    e = sub.e
    for i in range(sub.lane, sub.n - 1, sub.lanes):
        scratch.mu[e, i] = scratch.lam[e, i] * sub.inv_dt2
    for p in range(sub.lane, sub.n, sub.lanes):
        scratch.contact_depth[e, p] = 0.0
        scratch.x_kept[e, p] = x[e, p]
    lane_barrier(sub.lanes)


@wp.func
def restore_iterate(x: wp.array2d(dtype=wp.vec3), scratch: StepScratch, sub: Substep):
    """Undo a correction iteration that did not improve the iterate."""
    e = sub.e
    for p in range(sub.lane, sub.n, sub.lanes):
        x[e, p] = scratch.x_kept[e, p]
    for i in range(sub.lane, sub.n - 1, sub.lanes):
        scratch.lam[e, i] = scratch.mu[e, i] * sub.dt * sub.dt
    lane_barrier(sub.lanes)


@wp.func
def take_step(
    x: wp.array2d(dtype=wp.vec3),
    v: wp.array2d(dtype=wp.vec3),
    scratch: StepScratch,
    ring: RingGeom,
    sub: Substep,
    solves: wp.array(dtype=int),
) -> float:
    """One XPBD substep of length dt: warm start, prediction with contacts, then Newton iterations
    of (exact solve with an active set, trust region, correction and friction, new contacts,
    stretch sweeps, stretch repair), and the velocity update.

    Returns the largest remaining stretch-constraint residual |C + alpha lambda| [m] (1e30 when
    the iterate is not finite) so that the caller can reject the step and retry with a shorter one.
    ``sub.last_resort`` is 1 when the caller cannot split any further: a step the trust region
    shortened then gets the stretch repair.
    """
    e = sub.e
    tolerance = RESIDUAL_TOLERANCE * sub.rest_length
    warm_start(x, scratch, sub)
    touching = predict(x, v, scratch, ring, sub)
    residual = float(0.0)
    previous_residual = float(1.0e9)
    for newton in range(NEWTON_ITERATIONS):
        first_pass = int(0)
        if newton > 0:
            # the step's residual is too large: one more Newton iteration from here, before the
            # caller splits the step; it keeps the contacts it starts with (one solve)
            keep_iterate(x, scratch, sub)
            first_pass = ACTIVE_SET_PASSES - 1
        # the rows are linearised once at x; the active-set passes change only W
        build_jacobian(x, scratch, sub)
        solve_active_set(scratch, sub, first_pass, solves)
        shortened = trust_region(scratch, sub)
        apply_correction(x, scratch, sub, int(newton == 0))
        if project_new_contacts(x, scratch, ring, sub) != 0:
            touching = 1
        stretch_sweeps(x, scratch, sub)
        residual = stretch_residual(x, scratch, sub)
        if shortened != 0 and sub.last_resort != 0:
            residual = stretch_repair(x, scratch, sub, residual)
        if newton > 0:
            if positions_finite(x, e, sub.n, sub.lane, sub.lanes) == 0 or not (residual < previous_residual):
                # no improvement (or float32 breakdown of a near-singular system): back to the kept iterate
                restore_iterate(x, scratch, sub)
                residual = previous_residual
                break
        if touching == 0 or residual <= tolerance:
            break  # converged, or contact-free (its residual is fast rotation, which splitting handles)
        if newton > 0 and residual > 0.5 * previous_residual:
            break  # not converging fast enough: splitting does better
        previous_residual = residual
    if positions_finite(x, e, sub.n, sub.lane, sub.lanes) == 0:
        return 1.0e30  # a non-finite first iterate (float32 breakdown) is a failed step: split it
    for p in range(sub.lane, sub.n, sub.lanes):
        v[e, p] = (x[e, p] - scratch.x_start[e, p]) * sub.inv_dt
    # keep the multipliers as forces for the next step's warm start
    for i in range(sub.lane, sub.n - 1, sub.lanes):
        scratch.mu[e, i] = scratch.lam[e, i] * sub.inv_dt2
    lane_barrier(sub.lanes)
    return residual


@wp.func
def reject_step(x: wp.array2d(dtype=wp.vec3), v: wp.array2d(dtype=wp.vec3), scratch: StepScratch, sub: Substep):
    """Return to the substep's start; the rejected step's multipliers are no warm start."""
    e = sub.e
    for p in range(sub.lane, sub.n, sub.lanes):
        x[e, p] = scratch.x_start[e, p]
        v[e, p] = scratch.v_start[e, p]
    for i in range(sub.lane, sub.n - 1, sub.lanes):
        scratch.mu[e, i] = wp.vec3(0.0)
    lane_barrier(sub.lanes)


@wp.func
def longest_segment(x: wp.array2d(dtype=wp.vec3), e: int, n: int, lane: int, lanes: int) -> float:
    """Length of the longest segment [m]."""
    worst = float(0.0)  # squared
    for i in range(lane, n - 1, lanes):
        seg = x[e, i + 1] - x[e, i]
        worst = wp.max(worst, wp.dot(seg, seg))
    return wp.sqrt(lanes_max(worst, lanes))


@wp.kernel
def simulate_frames(
    model: RopeModel,
    scratch: StepScratch,
    gripper: wp.array2d(dtype=wp.vec4),  # [env, frame] (x, y, z, pitch) at frame boundaries
    frame_begin: int,
    frame_count: int,
    substeps: int,
    dt: float,  # nominal substep [s]
    n: int,
    lanes: int,  # threads per rope: thread tid is lane tid % lanes of rope tid // lanes
    env_offset: int,
    env_stride: int,  # a rope's threads advance envs tid // lanes + env_offset, + env_stride, ... below env_end
    env_end: int,
    x: wp.array2d(dtype=wp.vec3),  # [env, particle] positions [m], updated in place
    v: wp.array2d(dtype=wp.vec3),  # velocities [m/s], updated in place
    record: wp.array3d(dtype=wp.vec3),  # [env, k, particle] positions after frame (k + 1) * record_every
    record_every: int,
    max_stretch: wp.array(dtype=float),  # running max of |segment| / l
    diverged: wp.array(dtype=int),  # 1 once any particle left the finite, bounded world
    splits: wp.array(dtype=int),  # substeps that had to be split (a health statistic)
    solves: wp.array(dtype=int),  # exact solves taken (active-set passes included)
):
    tid = wp.tid()
    lane = tid % lanes
    e = tid // lanes + env_offset
    while e < env_end:
        # what steers the control flow is the same on every lane of a rope (reduced values), so
        # the lanes stay together through every barrier; lane 0 writes the rope's statistics
        rope_diverged = diverged[e]
        rest_length = model.rest_length[e]
        ring = load_ring(model, e)
        tolerance = RESIDUAL_TOLERANCE * rest_length
        split = int(1)
        for f in range(frame_count):
            frame = frame_begin + f
            for s in range(substeps):
                # Error-controlled step: a substep whose stretch residual stays above tolerance (fast
                # folds of a soft rope rotate segments too far for one linearisation) is undone and
                # retaken as two halves. Statics never split, so the static shape is unaffected.
                split = wp.max(split // 2, 1)
                k = int(0)
                while k < split and rope_diverged == 0:
                    h = dt / float(split)
                    alpha = (float(s) + float(k + 1) / float(split)) / float(substeps)
                    sub = substep_constants(
                        model,
                        e,
                        lane,
                        lanes,
                        n,
                        gripper_pose(gripper, e, frame, alpha),
                        h,
                        int(split >= MAX_SPLIT),
                    )
                    residual = take_step(x, v, scratch, ring, sub, solves)
                    if residual > tolerance and split < MAX_SPLIT:
                        reject_step(x, v, scratch, sub)
                        split = split * 2
                        k = k * 2
                        if lane == 0:
                            splits[e] = splits[e] + 1
                    else:
                        k = k + 1
                        stretch = longest_segment(x, e, n, lane, lanes) / rest_length
                        if lane == 0:
                            max_stretch[e] = wp.max(max_stretch[e], stretch)
                        if positions_finite(x, e, n, lane, lanes) == 0:
                            rope_diverged = 1
                            if lane == 0:
                                diverged[e] = 1
            if record_every > 0:
                done = frame + 1
                if done % record_every == 0:
                    kk = done // record_every - 1
                    if kk < record.shape[1]:
                        for p in range(lane, n, lanes):
                            record[e, kk, p] = x[e, p]
        lane_barrier(lanes)  # the next environment's lanes start together
        e = e + env_stride


@functools.cache
def simulate_frames_capped(max_registers: int) -> wp.Kernel:
    """``simulate_frames`` compiled with at most ``max_registers`` registers per CUDA thread, its
    spills going to shared memory first (a benchmark knob, `dlo bench sim --max-registers`; the CPU
    ignores both). Why: the kernel takes 255 registers (sm_90), which holds a multiprocessor to
    8 warps; a cap trades spills (ptxas: 128 registers spill about 0.5-11 KB per thread) for more
    warps in flight. Its own module, so the default kernel is untouched."""
    return wp.kernel(
        simulate_frames.func,
        name=f"simulate_frames_r{int(max_registers)}",
        cuda_max_registers=int(max_registers),
        enable_cuda_smem_spilling=True,
        module="unique",
    )
