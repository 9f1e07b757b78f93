"""Warp kernel of the batched XPBD rope: one thread advances one environment through many frames.

Why a direct solve: small-step Gauss-Seidel XPBD propagates a correction one particle per sweep,
so a stiff rope on a long lever arm sags with a shape that depends on the step size. Here every
substep takes one exact Newton step of the XPBD dual system (Macklin et al. 2016, eq. 9)

    (J W J^T + alpha / dt^2) dlambda = -C(x*) - alpha / dt^2 lambda_0,   dx = W J^T dlambda

on *all* stretch and bending constraints of the chain at once. Ordering the rows outward from the
clamp gives a band matrix of half-bandwidth 7 that a banded Cholesky factors in O(n). Because the
solve is exact, the static shape is the discrete rod's equilibrium whatever dt is
(C = -alpha * force at the fixed point).

Three things make one linearisation per substep enough:
- warm start: lambda_0 is the previous step's multipliers (kept as forces, mu = lambda / dt^2)
  and J(x)^T mu is part of the prediction x*, so a rope at rest predicts itself;
- two nonlinear Gauss-Seidel sweeps over the stretch rows, continuing from the Newton multipliers
  (same fixed point), remove what the linearisation leaves when segments rotate quickly;
- error control: a substep whose stretch residual stays above RESIDUAL_TOLERANCE (fast folds of
  a soft rope) is undone and retaken as two halves, recursively up to MAX_SPLIT.

Contacts live inside the solve: a particle touching the table or the ring is projected to the
surface first, and its inverse mass in W loses the normal direction (W_p = w (I - n n^T)), so the
exact solve cannot push it back into the solid. A contact that the solve pulls away from its
surface is dropped and the solve repeated (an active set, at most ACTIVE_SET_PASSES solves).
Coulomb friction acts on the tangential travel with the normal load from the solve. The ring
collides through its exact signed distance (rounded edges); a particle whose centre ends inside
the wall leaves through the face its path entered by, never the far side.

Row layout: block i (segment i -> i+1) holds rows [bend_1, bend_2, stretch] right of the clamp
and [stretch, bend_1, bend_2] left of it. Segments on the clamp's right (i >= g, or every segment
when unclamped) bend against their predecessor (joint i), segments on the left (i < g) against
their successor (joint i+1); the two segments touching the clamped particle bend against the
clamp's tangent with half a joint's length (compliance l / (2 EI)). Each block touches three
consecutive particles starting at ``block_base(i)``.

Imports nothing from models/ or workbench/.
"""

from __future__ import annotations

import warp as wp

wp.set_module_options({"enable_backward": False, "optimization_level": 3})  # forward-only physics

BAND = wp.constant(7)
"""Half-bandwidth of J W J^T: rows [bend_1, bend_2, stretch] per segment, outward from the clamp."""
BAND1 = wp.constant(8)
"""BAND + 1, as a name so that Warp unrolls the loops over it."""
ROWS_PER_BLOCK = wp.constant(3)
BandRow = wp.types.vector(length=8, dtype=float)
"""One row of the band, entries (i, i - k) for k = 0..BAND."""
STRETCH_SWEEPS = wp.constant(2)
"""Nonlinear Gauss-Seidel sweeps on the stretch rows after each exact Newton step."""
RESIDUAL_TOLERANCE = wp.constant(0.005)
"""Largest stretch residual accepted after a substep, as a fraction of the segment length."""
MAX_SPLIT = wp.constant(32)
"""A substep is halved at most log2(MAX_SPLIT) times."""
ACTIVE_SET_PASSES = wp.constant(3)
"""Solves per substep at most: contacts that pull are dropped and the solve repeated."""
TRUST_REGION = wp.constant(0.5)
"""Largest displacement one Newton step may give a particle, in segment lengths."""
MAX_SPEED = wp.constant(3.0)
NEWTON_ITERATIONS = wp.constant(3)
"""Newton iterations per substep with contacts at most: another is taken only while the stretch
residual is above tolerance and halves per iteration; what remains is split. Contact-free steps
take one (their residual comes from fast rotation, which splitting handles)."""
LIFT_GUESS = wp.constant(0)
"""1 starts a particle that the last solve pulled off a surface free. Off: the warm start already
predicts such a particle off the surface, and the guess made resting contacts chatter."""

"""Per-particle speed cap [m/s] (with the ring's wall thickness it bounds a substep's travel)."""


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


@wp.func
def block_base(i: int, g: int, clamped: int) -> int:
    if clamped == 0 or i >= g:
        return i - 1
    return i


@wp.func
def stretch_row(i: int, g: int, clamped: int) -> int:
    """Row of segment i's stretch constraint: last in a right block, first in a left one, so that
    the rows sharing a particle with block i + 2 stay within BAND of it."""
    if clamped == 0 or i >= g:
        return 3 * i + 2
    return 3 * i


@wp.func
def bend_row(i: int, g: int, clamped: int) -> int:
    """First of segment i's two bending rows."""
    if clamped == 0 or i >= g:
        return 3 * i
    return 3 * i + 1


@wp.func
def bend_frame_1(ta: wp.vec3, tb: wp.vec3) -> wp.vec3:
    """First direction perpendicular to the mean tangent: in the x-z plane when the rope is."""
    m = ta + tb
    if wp.length(m) < 1.0e-6:
        m = wp.vec3(-ta[2], 0.0, ta[0])
    m = wp.normalize(m)
    d = wp.cross(wp.vec3(0.0, 1.0, 0.0), m)
    if wp.length(d) < 1.0e-4:
        d = wp.cross(wp.vec3(1.0, 0.0, 0.0), m)
    return wp.normalize(d)


@wp.func
def project_tangent(t: wp.vec3, d: wp.vec3, inv_len: float) -> wp.vec3:
    """(I - t t^T) d / |e|: derivative of d . t with respect to the segment's end."""
    return (d - t * wp.dot(t, d)) * inv_len


@wp.func
def apply_inverse_mass(w: float, n1: wp.vec3, n2: wp.vec3, v: wp.vec3) -> wp.vec3:
    """W_p v with contact normals removed: the solve cannot move a particle into a surface."""
    return (v - n1 * wp.dot(n1, v) - n2 * wp.dot(n2, v)) * w


@wp.func
def particle_inv_mass(w_interior: float, g: int, clamped: int, p: int, n: int) -> float:
    if clamped != 0 and p == g:
        return 0.0
    if p == 0 or p == n - 1:
        return 2.0 * w_interior  # end particles carry half a segment
    return w_interior


@wp.func
def band_at(row: int, k: int) -> int:
    """Flat index of entry (row, row - k) in an environment's band storage (BAND padding rows first)."""
    return (BAND + row) * (BAND + 1) + k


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
    u = wp.dot(d, a)
    radial = d - a * u
    rho = wp.length(radial)
    radial_dir = wp.normalize(wp.cross(a, wp.vec3(0.0, 1.0, 0.0)))
    if rho > 1.0e-9:
        radial_dir = radial / rho
    half = 0.5 * ring.depth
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
def build_block(x: wp.array2d(dtype=wp.vec3), jac: wp.array2d(dtype=wp.vec3), rhs: wp.array2d(dtype=float),
                comp: wp.array2d(dtype=float), e: int, i: int, g: int, clamped: int, rest_length: float,
                stretch_alpha: float, bend_alpha: float, tangent_clamp: wp.vec3):
    """Evaluate the three rows of block i: write -C, gradients (3 slots per row) and alpha / dt^2."""
    r0 = ROWS_PER_BLOCK * i
    zero = wp.vec3(0.0)
    for slot in range(9):
        jac[e, 3 * r0 + slot] = zero
    # stretch row: C = |x_{i+1} - x_i| - l
    seg = x[e, i + 1] - x[e, i]
    seg_len = wp.length(seg)
    t = seg / wp.max(seg_len, 1.0e-12)
    first = i - block_base(i, g, clamped)  # slot of particle i
    rs = stretch_row(i, g, clamped)
    rb = bend_row(i, g, clamped)
    jac[e, 3 * rs + first] = -t
    jac[e, 3 * rs + first + 1] = t
    rhs[e, BAND + rs] = -(seg_len - rest_length)
    comp[e, rs] = stretch_alpha
    # bending rows: C_k = d_k . (t_b - t_a) for the two directions d_k normal to the mean tangent
    kind = 0  # 0 inactive, 1 full joint, 2 half joint with the clamp behind, 3 half joint ahead
    j = i  # middle particle of a full joint
    if clamped != 0 and i == g:
        kind = 2
    elif clamped != 0 and i == g - 1:
        kind = 3
    elif clamped != 0 and i < g:
        kind = 1
        j = i + 1
    elif i >= 1:
        kind = 1
    if kind == 0:
        for row in range(2):
            rhs[e, BAND + rb + row] = 0.0
            comp[e, rb + row] = 1.0
        return
    ta = tangent_clamp
    tb = tangent_clamp
    inv_a = 0.0
    inv_b = 0.0
    alpha = bend_alpha
    if kind == 1:
        ea = x[e, j] - x[e, j - 1]
        eb = x[e, j + 1] - x[e, j]
        inv_a = 1.0 / wp.max(wp.length(ea), 1.0e-12)
        inv_b = 1.0 / wp.max(wp.length(eb), 1.0e-12)
        ta = ea * inv_a
        tb = eb * inv_b
    elif kind == 2:
        inv_b = 1.0 / wp.max(seg_len, 1.0e-12)
        tb = t
        alpha = 0.5 * bend_alpha
    else:
        inv_a = 1.0 / wp.max(seg_len, 1.0e-12)
        ta = t
        alpha = 0.5 * bend_alpha
    d1 = bend_frame_1(ta, tb)
    d2 = wp.normalize(wp.cross(wp.normalize(ta + tb + wp.vec3(1.0e-9)), d1))
    for row in range(2):
        d = d1
        if row == 1:
            d = d2
        ga = project_tangent(ta, d, inv_a)  # derivative of d . t_a wrt its segment's end
        gb = project_tangent(tb, d, inv_b)
        k0 = 3 * (rb + row)
        if kind == 1:
            jac[e, k0] = ga
            jac[e, k0 + 1] = -ga - gb
            jac[e, k0 + 2] = gb
        elif kind == 2:
            jac[e, k0 + 2] = gb
        else:
            jac[e, k0] = ga
        rhs[e, BAND + rb + row] = -wp.dot(d, tb - ta)
        comp[e, rb + row] = alpha


@wp.func
def jacobian_transpose_times(jac: wp.array2d(dtype=wp.vec3), values: wp.array2d(dtype=float), offset: int,
                             out: wp.array2d(dtype=wp.vec3), e: int, n: int, g: int, clamped: int):
    """out[p] = sum over rows r of J[r, p] * values[offset + r]: per-particle J^T v."""
    for p in range(n):
        out[e, p] = wp.vec3(0.0)
    for i in range(n - 1):
        base = block_base(i, g, clamped)
        for row in range(3):
            value = values[e, offset + 3 * i + row]
            for slot in range(3):
                p = base + slot
                if p >= 0 and p < n:
                    out[e, p] = out[e, p] + jac[e, 9 * i + 3 * row + slot] * value


@wp.func
def solve_constraints(x: wp.array2d(dtype=wp.vec3), normal_1: wp.array2d(dtype=wp.vec3),
                      normal_2: wp.array2d(dtype=wp.vec3), force: wp.array2d(dtype=wp.vec3),
                      jac: wp.array2d(dtype=wp.vec3), wjac: wp.array2d(dtype=wp.vec3),
                      band: wp.array2d(dtype=float), rhs: wp.array2d(dtype=float),
                      comp: wp.array2d(dtype=float), mu: wp.array2d(dtype=float), e: int, n: int, g: int,
                      clamped: int, w_interior: float, rest_length: float, stretch_alpha: float,
                      bend_alpha: float, tangent_clamp: wp.vec3, dt2: float):
    """One exact Newton step on all constraints of env e, starting from the warm multipliers
    lambda_0 = mu dt^2 (already applied in the prediction). Writes J^T dlambda into ``force`` and
    leaves the total multipliers lambda_0 + dlambda in ``rhs``."""
    m = ROWS_PER_BLOCK * (n - 1)
    for i in range(n - 1):
        build_block(x, jac, rhs, comp, e, i, g, clamped, rest_length, stretch_alpha, bend_alpha,
                    tangent_clamp)
    for r in range(m):
        rhs[e, BAND + r] = rhs[e, BAND + r] - comp[e, r] * mu[e, r] * dt2  # -C - alpha~ lambda_0
    # W J per row slot
    for i in range(n - 1):
        base = block_base(i, g, clamped)
        for slot in range(3):
            p = base + slot
            if p >= 0 and p < n:
                w = particle_inv_mass(w_interior, g, clamped, p, n)
                n1 = normal_1[e, p]
                n2 = normal_2[e, p]
                for row in range(3):
                    wjac[e, 9 * i + 3 * row + slot] = apply_inverse_mass(w, n1, n2, jac[e, 9 * i + 3 * row + slot])
            else:
                for row in range(3):
                    wjac[e, 9 * i + 3 * row + slot] = wp.vec3(0.0)
    # assemble the lower band of J W J^T + alpha / dt^2, block pair by block pair
    floor = 1.0e-6 * w_interior  # keeps a row solvable when a contact removes its only free direction
    for i2 in range(n - 1):
        base2 = block_base(i2, g, clamped)
        for di in range(4):
            i1 = i2 - di
            if i1 >= 0:
                off = block_base(i1, g, clamped) - base2  # slot a of block i1 is slot a + off of i2
                for row2 in range(3):
                    for row1 in range(3):
                        k = 3 * di + row2 - row1
                        if k >= 0 and k <= BAND:
                            value = float(0.0)
                            if di < 3:
                                for a in range(3):
                                    bslot = a + off
                                    if bslot >= 0 and bslot <= 2:
                                        value += wp.dot(jac[e, 9 * i1 + 3 * row1 + a],
                                                        wjac[e, 9 * i2 + 3 * row2 + bslot])
                            if k == 0:
                                value = wp.max(value + comp[e, 3 * i2 + row2], floor)
                            band[e, band_at(3 * i2 + row2, k)] = value
    # banded Cholesky, row by row (left-looking): row i's band lives in registers, earlier rows
    # are read back; the BAND rows above the matrix are zero padding
    for i in range(m):
        lrow = BandRow()
        for k in range(BAND1):
            lrow[k] = band[e, band_at(i, k)]
        for kk in range(BAND):
            k = BAND - kk  # column c = i - k, oldest first
            c = i - k
            if c >= 0:
                acc = lrow[k]
                for t in range(1, BAND1):
                    if t > k:
                        acc -= lrow[t] * band[e, band_at(c, t - k)]
                lrow[k] = acc / band[e, band_at(c, 0)]
        diag = lrow[0]
        for t in range(1, BAND1):
            diag -= lrow[t] * lrow[t]
        lrow[0] = wp.sqrt(wp.max(diag, 1.0e-30))
        for k in range(BAND1):
            band[e, band_at(i, k)] = lrow[k]
    # forward and back substitution, in place in rhs (its first BAND entries are zero padding)
    for j in range(m):
        s = rhs[e, BAND + j]
        for k in range(1, BAND1):
            s -= band[e, band_at(j, k)] * rhs[e, BAND + j - k]
        rhs[e, BAND + j] = s / band[e, band_at(j, 0)]
    for jj in range(m):
        j = m - 1 - jj
        s = rhs[e, BAND + j]
        for k in range(1, BAND1):
            if j + k < m:
                s -= band[e, band_at(j + k, k)] * rhs[e, BAND + j + k]
        rhs[e, BAND + j] = s / band[e, band_at(j, 0)]
    # J^T dlambda per particle
    jacobian_transpose_times(jac, rhs, BAND, force, e, n, g, clamped)
    for r in range(m):
        rhs[e, BAND + r] = rhs[e, BAND + r] + mu[e, r] * dt2


@wp.func
def gripper_pose(gripper: wp.array2d(dtype=wp.vec4), e: int, frame: int, alpha: float) -> wp.vec4:
    return gripper[e, frame] * (1.0 - alpha) + gripper[e, frame + 1] * alpha


@wp.func
def take_step(
    x: wp.array2d(dtype=wp.vec3), v: wp.array2d(dtype=wp.vec3), x_prev: wp.array2d(dtype=wp.vec3),
    v_prev: wp.array2d(dtype=wp.vec3), normal_1: wp.array2d(dtype=wp.vec3),
    normal_2: wp.array2d(dtype=wp.vec3), depth: wp.array2d(dtype=float), force: wp.array2d(dtype=wp.vec3),
    jac: wp.array2d(dtype=wp.vec3), wjac: wp.array2d(dtype=wp.vec3), band: wp.array2d(dtype=float),
    rhs: wp.array2d(dtype=float), comp: wp.array2d(dtype=float), mu: wp.array2d(dtype=float),
    warm: wp.array2d(dtype=wp.vec3), lifting: wp.array2d(dtype=int), lift_normal: wp.array2d(dtype=wp.vec3),
    solves: wp.array(dtype=int), ring: RingGeom, e: int, n: int, g: int,
    clamped: int, pose: wp.vec4, dt: float, model: RopeModel, w_interior: float, rest_length: float,
    radius: float, friction: float, wall_step: float,
) -> float:
    """One XPBD substep of length dt: predict, contacts, exact solve, stretch sweeps, friction.

    Returns the largest remaining stretch-constraint residual |C + alpha lambda| [m] so that the
    caller can reject the step and retry with a shorter one.
    """
    inv_dt = 1.0 / dt
    inv_dt2 = inv_dt * inv_dt
    stretch_alpha = model.stretch_compliance[e] * inv_dt2
    bend_alpha = model.bend_compliance[e] * inv_dt2
    max_step = wp.min(MAX_SPEED * dt, wall_step)
    drag = wp.max(0.0, 1.0 - model.damping[e] * dt)
    max_speed = max_step * inv_dt
    floor_z = model.table_z + radius
    gravity_dv = model.gravity * dt
    floor_gs = 1.0e-6 * w_interior
    zero = wp.vec3(0.0)
    tangent_clamp = wp.vec3(wp.cos(pose[3]), 0.0, -wp.sin(pose[3]))
    residual = float(0.0)
    # warm start: last step's constraint forces J(x)^T mu, with J at the current positions, are
    # part of the prediction, so a rope at rest predicts itself and the Newton step is tiny
    for i in range(n - 1):
        build_block(x, jac, rhs, comp, e, i, g, clamped, rest_length, stretch_alpha, bend_alpha,
                    tangent_clamp)
    jacobian_transpose_times(jac, mu, 0, warm, e, n, g, clamped)
    # the warm start obeys the same trust region as the Newton step: far from equilibrium it is
    # shortened, so last step's large impulse is not replayed at full strength
    warm_largest = float(0.0)
    for p in range(n):
        w = particle_inv_mass(w_interior, g, clamped, p, n)
        warm_largest = wp.max(warm_largest, wp.length(warm[e, p]) * w * dt * dt)
    if warm_largest > TRUST_REGION * rest_length:
        shrink_warm = TRUST_REGION * rest_length / warm_largest
        for p in range(n):
            warm[e, p] = warm[e, p] * shrink_warm
        for r in range(ROWS_PER_BLOCK * (n - 1)):
            mu[e, r] = mu[e, r] * shrink_warm
    touching = int(0)  # 1 once a particle touched a surface this step
    # predict, then project contacts (the projection is part of x*)
    for p in range(n):
        xp = x[e, p]
        x_prev[e, p] = xp
        v_prev[e, p] = v[e, p]
        normal_1[e, p] = zero
        normal_2[e, p] = zero
        depth[e, p] = 0.0
        if clamped != 0 and p == g:
            x[e, p] = wp.vec3(pose[0], pose[1], pose[2])
            continue
        vp = v[e, p] * drag + gravity_dv  # drag acts on motion only, never on the static load
        speed = wp.length(vp)
        if speed > max_speed:
            vp = vp * (max_speed / speed)
        xs = xp + vp * dt + warm[e, p] * (particle_inv_mass(w_interior, g, clamped, p, n) * dt * dt)
        n1 = zero
        n2 = zero
        dep = float(0.0)
        if xs[2] < floor_z:
            dep = floor_z - xs[2]
            xs = wp.vec3(xs[0], xs[1], floor_z)
            n1 = wp.vec3(0.0, 0.0, 1.0)
        xr, nr, dr = ring_contact(ring, xs, xp, radius)
        if dr > 0.0:
            xs = xr
            n1, n2 = add_contact_normal(n1, n2, nr)
            dep = wp.max(dep, dr)
        x[e, p] = xs
        lift_normal[e, p] = zero
        if LIFT_GUESS != 0 and lifting[e, p] != 0 and dep > 0.0:
            # released last substep: start this solve free (the active set's best guess); the
            # projection above keeps it out of the surface, and it is re-examined after the solve
            lift_normal[e, p] = n1
            n1 = zero
            n2 = zero
            dep = 0.0
        lifting[e, p] = 0
        if dep > 0.0:
            touching = 1
        normal_1[e, p] = n1
        normal_2[e, p] = n2
        depth[e, p] = dep
    newton = int(0)
    previous_residual = float(1.0e9)
    while newton < NEWTON_ITERATIONS:
        if newton > 0:
            # the step's residual is too large: one more Newton iteration from here, continuing
            # from the multipliers reached (same fixed point), before the caller splits the step;
            # the iterate is kept (x in warm, lambda in mu) in case the iteration does not improve it
            for r in range(ROWS_PER_BLOCK * (n - 1)):
                mu[e, r] = rhs[e, BAND + r] * inv_dt2
            for p in range(n):
                depth[e, p] = 0.0
                warm[e, p] = x[e, p]
        # exact solve with the active contacts; a contact the solve pulls away from its surface is
        # dropped and the solve repeated (active set), so contacts stay unilateral and consistent
        attempt = int(0)
        if newton > 0:
            attempt = ACTIVE_SET_PASSES - 1  # a correction iteration keeps the contacts it starts with
        while attempt < ACTIVE_SET_PASSES:
            solve_constraints(x, normal_1, normal_2, force, jac, wjac, band, rhs, comp, mu, e, n, g, clamped,
                              w_interior, rest_length, stretch_alpha, bend_alpha, tangent_clamp, dt * dt)
            released = int(0)
            for p in range(n):
                n1 = normal_1[e, p]
                n2 = normal_2[e, p]
                fp = force[e, p]
                wpp = particle_inv_mass(w_interior, g, clamped, p, n)
                # released only when the solve pulls harder than the prediction pressed it in (its
                # total normal impulse turns negative): a resting contact whose small correction
                # points outwards keeps its contact instead of chattering
                thr = depth[e, p] / wp.max(wpp, 1.0e-20)
                pull2 = wp.dot(n2, fp) > thr
                pull1 = wp.dot(n1, fp) > thr
                if pull1 or pull2:
                    lifting[e, p] = 1  # the next substep starts this particle free
                if attempt < ACTIVE_SET_PASSES - 1:
                    if pull2:
                        normal_2[e, p] = zero
                        released = released + 1
                    if pull1:
                        normal_1[e, p] = normal_2[e, p]
                        normal_2[e, p] = zero
                        released = released + 1
                    if wp.length(normal_1[e, p]) == 0.0:
                        depth[e, p] = 0.0
            attempt = attempt + 1
            solves[e] = solves[e] + 1
            if released == 0:
                attempt = ACTIVE_SET_PASSES
        for p in range(n):
            ln = lift_normal[e, p]
            if wp.dot(ln, force[e, p]) > 0.0:
                lifting[e, p] = 1
        # trust region: a Newton step that would move a particle more than half a segment (a stiff
        # rope released far from equilibrium) is shortened as a whole; later substeps finish it
        largest = float(0.0)
        for p in range(n):
            w = particle_inv_mass(w_interior, g, clamped, p, n)
            largest = wp.max(largest, wp.length(apply_inverse_mass(w, normal_1[e, p], normal_2[e, p], force[e, p])))
        limit = TRUST_REGION * rest_length
        if largest > limit:
            shrink = limit / largest
            for p in range(n):
                force[e, p] = force[e, p] * shrink
            dt2 = dt * dt
            for r in range(ROWS_PER_BLOCK * (n - 1)):
                warm_lambda = mu[e, r] * dt2
                rhs[e, BAND + r] = warm_lambda + (rhs[e, BAND + r] - warm_lambda) * shrink
        # apply W J^T dlambda; the normal load each contact carries feeds friction
        for p in range(n):
            w = particle_inv_mass(w_interior, g, clamped, p, n)
            if w > 0.0:
                n1 = normal_1[e, p]
                n2 = normal_2[e, p]
                fp = force[e, p]
                x[e, p] = x[e, p] + apply_inverse_mass(w, n1, n2, fp)
                load = depth[e, p] - wp.min(wp.dot(n1, fp), 0.0) * w - wp.min(wp.dot(n2, fp), 0.0) * w
                depth[e, p] = load  # from here on: the normal load for friction [m]
        # Coulomb friction on the substep's tangential travel, with the normal load from the solve
        for p in range(n):
            load = depth[e, p]
            n1 = normal_1[e, p]
            if newton == 0 and load > 0.0 and wp.length(n1) > 0.0 and particle_inv_mass(w_interior, g, clamped, p, n) > 0.0:
                n2 = normal_2[e, p]
                xn = x[e, p]
                travel = xn - x_prev[e, p]
                tangential = travel - n1 * wp.dot(n1, travel) - n2 * wp.dot(n2, travel)
                tl = wp.length(tangential)
                limit = friction * load
                if tl <= limit:
                    x[e, p] = xn - tangential
                else:
                    x[e, p] = xn - tangential * (limit / tl)
        # particles the solve pulled into a surface they were not touching at prediction: project
        # them out and hold them there for the sweeps below
        for p in range(n):
            if particle_inv_mass(w_interior, g, clamped, p, n) > 0.0:
                xn = x[e, p]
                n1 = normal_1[e, p]
                if xn[2] < floor_z:
                    xn = wp.vec3(xn[0], xn[1], floor_z)
                    if wp.length(n1) == 0.0:
                        n1 = wp.vec3(0.0, 0.0, 1.0)
                xr, nr, dr = ring_contact(ring, xn, x_prev[e, p], radius)
                n2 = normal_2[e, p]
                if dr > 0.0:
                    xn = xr
                    n1, n2 = add_contact_normal(n1, n2, nr)
                if wp.length(n1) > 0.0:
                    touching = 1
                normal_1[e, p] = n1
                normal_2[e, p] = n2
                x[e, p] = xn
        # nonlinear Gauss-Seidel sweeps on the stretch rows, continuing from the Newton
        # multipliers: it removes what the linearisation left when segments rotate fast, and
        # has the same fixed point, so statics are untouched
        for sweep in range(STRETCH_SWEEPS):
            for ii in range(n - 1):
                i = ii
                if sweep % 2 == 1:
                    i = n - 2 - ii
                wa = particle_inv_mass(w_interior, g, clamped, i, n)
                wb = particle_inv_mass(w_interior, g, clamped, i + 1, n)
                seg = x[e, i + 1] - x[e, i]
                seg_len = wp.length(seg)
                t = seg / wp.max(seg_len, 1.0e-12)
                wta = apply_inverse_mass(wa, normal_1[e, i], normal_2[e, i], t)
                wtb = apply_inverse_mass(wb, normal_1[e, i + 1], normal_2[e, i + 1], t)
                lam = rhs[e, BAND + stretch_row(i, g, clamped)]
                gap = rest_length - seg_len - stretch_alpha * lam
                dlam = gap / (wp.dot(t, wta) + wp.dot(t, wtb) + stretch_alpha + floor_gs)
                rhs[e, BAND + stretch_row(i, g, clamped)] = lam + dlam
                x[e, i] = x[e, i] - wta * dlam
                x[e, i + 1] = x[e, i + 1] + wtb * dlam
        residual = float(0.0)
        for i in range(n - 1):
            gap = rest_length - wp.length(x[e, i + 1] - x[e, i]) - stretch_alpha * rhs[e, BAND + stretch_row(i, g, clamped)]
            residual = wp.max(residual, wp.abs(gap))
        if newton > 0:
            finite = int(1)
            for p in range(n):
                if not (wp.length(x[e, p]) < 100.0):  # also true for NaN
                    finite = 0
            if finite == 0 or not (residual < previous_residual):
                # no improvement (or float32 breakdown of a near-singular system): keep the iterate
                for p in range(n):
                    x[e, p] = warm[e, p]
                for r in range(ROWS_PER_BLOCK * (n - 1)):
                    rhs[e, BAND + r] = mu[e, r] * dt * dt
                residual = previous_residual
                newton = NEWTON_ITERATIONS
        newton = newton + 1
        if touching == 0 or residual <= RESIDUAL_TOLERANCE * rest_length:
            newton = NEWTON_ITERATIONS
        if newton > 1 and residual > 0.5 * previous_residual:
            newton = NEWTON_ITERATIONS
        previous_residual = residual
    for p in range(n):
        v[e, p] = (x[e, p] - x_prev[e, p]) * inv_dt
    # keep the multipliers as forces for the next step's warm start
    m = ROWS_PER_BLOCK * (n - 1)
    for r in range(m):
        mu[e, r] = rhs[e, BAND + r] * inv_dt2
    return residual


@wp.kernel
def simulate_frames(
    model: RopeModel,
    gripper: wp.array2d(dtype=wp.vec4),  # [env, frame] (x, y, z, pitch) at frame boundaries
    frame_begin: int,
    frame_count: int,
    substeps: int,
    dt: float,
    n: int,
    env_offset: int,
    x: wp.array2d(dtype=wp.vec3),  # [env, particle] positions [m], updated in place
    v: wp.array2d(dtype=wp.vec3),  # velocities [m/s], updated in place
    x_prev: wp.array2d(dtype=wp.vec3),  # scratch from here: state at substep start
    v_prev: wp.array2d(dtype=wp.vec3),
    normal_1: wp.array2d(dtype=wp.vec3),  # contact normals, zero when free
    normal_2: wp.array2d(dtype=wp.vec3),
    depth: wp.array2d(dtype=float),  # contact projection depth, then normal load [m]
    force: wp.array2d(dtype=wp.vec3),  # J^T dlambda
    jac: wp.array2d(dtype=wp.vec3),  # [env, 3 * row + slot] constraint gradients
    wjac: wp.array2d(dtype=wp.vec3),  # W times jac
    band: wp.array2d(dtype=float),  # [env, band_at(row, k)] entry (row, row - k), Cholesky in place
    rhs: wp.array2d(dtype=float),  # [env, BAND + row] -C, then lambda
    comp: wp.array2d(dtype=float),  # [env, row] alpha / dt^2
    mu: wp.array2d(dtype=float),  # [env, row] last step's multipliers / dt^2 (warm start)
    warm: wp.array2d(dtype=wp.vec3),  # [env, particle] J^T mu
    lifting: wp.array2d(dtype=int),  # [env, particle] 1 if the last solve pulled it off a surface
    lift_normal: wp.array2d(dtype=wp.vec3),  # that surface's normal while it starts a solve free
    record: wp.array3d(dtype=wp.vec3),  # [env, k, particle] state after frame (k + 1) * record_every
    record_every: int,
    max_stretch: wp.array(dtype=float),  # running max of |segment| / l
    diverged: wp.array(dtype=int),  # 1 once any particle left the finite, bounded world
    splits: wp.array(dtype=int),  # substeps that had to be split (a health statistic)
    solves: wp.array(dtype=int),  # exact solves taken (active-set passes included)
):
    e = wp.tid() + env_offset
    g = model.grasp_index[e]
    clamped = model.clamped[e]
    radius = model.radius[e]
    rest_length = model.rest_length[e]
    w_interior = model.inv_mass[e]
    friction = model.friction[e]
    wall_step = model.wall_step[e]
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
            while k < split and diverged[e] == 0:
                h = dt / float(split)
                alpha = (float(s) + float(k + 1) / float(split)) / float(substeps)
                pose = gripper_pose(gripper, e, frame, alpha)
                residual = take_step(x, v, x_prev, v_prev, normal_1, normal_2, depth, force, jac, wjac, band,
                                     rhs, comp, mu, warm, lifting, lift_normal, solves, ring, e, n, g, clamped, pose, h, model, w_interior,
                                     rest_length, radius, friction, wall_step)
                if residual > tolerance and split < MAX_SPLIT:
                    for p in range(n):
                        x[e, p] = x_prev[e, p]
                        v[e, p] = v_prev[e, p]
                    for r in range(ROWS_PER_BLOCK * (n - 1)):
                        mu[e, r] = 0.0  # the rejected step's multipliers are no warm start
                    split = split * 2
                    k = k * 2
                    splits[e] = splits[e] + 1
                else:
                    k = k + 1
                    worst = float(0.0)
                    for i in range(n - 1):
                        worst = wp.max(worst, wp.length(x[e, i + 1] - x[e, i]))
                    max_stretch[e] = wp.max(max_stretch[e], worst / rest_length)
                    for p in range(n):
                        if not (wp.length(x[e, p]) < 100.0):  # also true for NaN
                            diverged[e] = 1
        if record_every > 0:
            done = frame + 1
            if done % record_every == 0:
                kk = done // record_every - 1
                if kk < record.shape[1]:
                    for p in range(n):
                        record[e, kk, p] = x[e, p]
