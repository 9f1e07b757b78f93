"""Warp kernel of the batched XPBD rope: one thread advances one environment through many frames.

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
  a soft rope) is undone and retaken as two halves, recursively up to MAX_SPLIT. At MAX_SPLIT, a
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

Imports nothing from models/ or workbench/.
"""

from __future__ import annotations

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
"""Solves per substep at most: contacts that pull are dropped and the solve repeated."""
TRUST_REGION = wp.constant(0.5)
"""Largest displacement one Newton step may give a particle, in segment lengths."""
MAX_SPEED = wp.constant(3.0)
"""Per-particle speed cap [m/s] (with the ring's wall thickness it bounds a substep's travel)."""
NEWTON_ITERATIONS = wp.constant(3)
"""Newton iterations per substep with contacts at most: another is taken only while the stretch
residual is above tolerance and halves per iteration; what remains is split. Contact-free steps
take one (their residual comes from fast rotation, which splitting handles)."""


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


@wp.func
def particle_inv_mass(w_interior: float, g: int, clamped: int, p: int, n: int) -> float:
    if clamped != 0 and p == g:
        return 0.0
    if p == 0 or p == n - 1:
        return 2.0 * w_interior  # end particles carry half a segment
    return w_interior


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
def build_block(tangent: wp.array2d(dtype=wp.vec3), lengths: wp.array2d(dtype=wp.vec2),
                jac: wp.array2d(dtype=wp.mat33), cval: wp.array2d(dtype=wp.vec3), comp: wp.array2d(dtype=wp.vec3),
                e: int, i: int, g: int, clamped: int, rest_length: float, stretch_alpha: float,
                bend_alpha: float, tangent_clamp: wp.vec3):
    """Evaluate block i's rows (stretch, bend_1, bend_2) from the segments' unit tangents and
    (length, 1 / length): -C into cval, alpha / dt^2 into comp, and one gradient matrix per
    particle slot into jac (row r = dC_r / dx of particle base + slot)."""
    zero = wp.vec3(0.0)
    # stretch row: C = |x_{i+1} - x_i| - l
    t = tangent[e, i]
    length = lengths[e, i]
    s0 = zero
    s1 = -t
    s2 = t
    if block_base(i, g, clamped) == i:  # particle i sits in slot 0 left of the clamp, slot 1 right of it
        s0 = -t
        s1 = t
        s2 = zero
    # bending rows: C_k = d_k . (t_b - t_a) for the two directions d_k normal to the mean tangent
    kind = 0  # 0 inactive, 1 full joint, 2 half joint with the clamp behind, 3 half joint ahead
    j = i  # the joint's second segment (a full joint bends segment j - 1 against segment j)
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
        jac[e, 3 * i] = wp.matrix_from_rows(s0, zero, zero)
        jac[e, 3 * i + 1] = wp.matrix_from_rows(s1, zero, zero)
        jac[e, 3 * i + 2] = wp.matrix_from_rows(s2, zero, zero)
        cval[e, i] = wp.vec3(-(length[0] - rest_length), 0.0, 0.0)
        comp[e, i] = wp.vec3(stretch_alpha, 1.0, 1.0)
        return
    ta = tangent_clamp
    tb = tangent_clamp
    inv_a = 0.0
    inv_b = 0.0
    alpha = bend_alpha
    if kind == 1:
        ta = tangent[e, j - 1]
        tb = tangent[e, j]
        inv_a = lengths[e, j - 1][1]
        inv_b = lengths[e, j][1]
    elif kind == 2:
        inv_b = length[1]
        tb = t
        alpha = 0.5 * bend_alpha
    else:
        inv_a = length[1]
        ta = t
        alpha = 0.5 * bend_alpha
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
    jac[e, 3 * i] = wp.matrix_from_rows(s0, ga1, ga2)
    jac[e, 3 * i + 1] = wp.matrix_from_rows(s1, b11, b12)
    jac[e, 3 * i + 2] = wp.matrix_from_rows(s2, gb1, gb2)
    cval[e, i] = wp.vec3(-(length[0] - rest_length), -wp.dot(d1, tb - ta), -wp.dot(d2, tb - ta))
    comp[e, i] = wp.vec3(stretch_alpha, alpha, alpha)


@wp.func
def build_jacobian(x: wp.array2d(dtype=wp.vec3), tangent: wp.array2d(dtype=wp.vec3),
                   lengths: wp.array2d(dtype=wp.vec2), jac: wp.array2d(dtype=wp.mat33),
                   cval: wp.array2d(dtype=wp.vec3), comp: wp.array2d(dtype=wp.vec3), e: int, n: int, g: int,
                   clamped: int, rest_length: float, stretch_alpha: float, bend_alpha: float,
                   tangent_clamp: wp.vec3):
    """All blocks' rows at positions x; each segment's tangent and length are computed once."""
    for i in range(n - 1):
        seg = x[e, i + 1] - x[e, i]
        length = wp.length(seg)
        inv = 1.0 / wp.max(length, 1.0e-12)
        tangent[e, i] = seg * inv
        lengths[e, i] = wp.vec2(length, inv)
    for i in range(n - 1):
        build_block(tangent, lengths, jac, cval, comp, e, i, g, clamped, rest_length, stretch_alpha,
                    bend_alpha, tangent_clamp)


@wp.func
def jacobian_transpose_times(jac: wp.array2d(dtype=wp.mat33), values: wp.array2d(dtype=wp.vec3),
                             out: wp.array2d(dtype=wp.vec3), e: int, n: int, g: int, clamped: int):
    """out[p] = sum over blocks i of J_i(p)^T values[i]: per-particle J^T v."""
    for p in range(n):
        out[e, p] = wp.vec3(0.0)
    for i in range(n - 1):
        base = block_base(i, g, clamped)
        value = values[e, i]
        for slot in range(3):
            p = base + slot
            if p >= 0 and p < n:
                out[e, p] = out[e, p] + wp.transpose(jac[e, 3 * i + slot]) @ value


@wp.func
def weighted_rows(m: wp.mat33, w: float, n1: wp.vec3, n2: wp.vec3) -> wp.mat33:
    """Each row of m times W_p = w (I - n1 n1^T - n2 n2^T): gradients with contact normals removed."""
    if n1[0] == 0.0 and n1[1] == 0.0 and n1[2] == 0.0:  # a free particle (n2 is set only with n1)
        return m * w
    return (m - wp.outer(m @ n1, n1) - wp.outer(m @ n2, n2)) * w


@wp.func
def lower_cholesky_inverse(s: wp.mat33, floor: float) -> wp.mat33:
    """L^-1 for the lower Cholesky factor L of the symmetric 3x3 block s (pivots at least floor)."""
    l00 = wp.sqrt(wp.max(s[0, 0], floor))
    i00 = 1.0 / l00
    l10 = s[1, 0] * i00
    l20 = s[2, 0] * i00
    l11 = wp.sqrt(wp.max(s[1, 1] - l10 * l10, floor))
    i11 = 1.0 / l11
    l21 = (s[2, 1] - l20 * l10) * i11
    l22 = wp.sqrt(wp.max(s[2, 2] - l20 * l20 - l21 * l21, floor))
    i22 = 1.0 / l22
    i10 = -l10 * i00 * i11
    i21 = -l21 * i11 * i22
    i20 = -(l20 * i00 + l21 * i10) * i22
    return wp.mat33(i00, 0.0, 0.0, i10, i11, 0.0, i20, i21, i22)


@wp.func
def solve_constraints(normal_1: wp.array2d(dtype=wp.vec3), normal_2: wp.array2d(dtype=wp.vec3),
                      force: wp.array2d(dtype=wp.vec3), jac: wp.array2d(dtype=wp.mat33),
                      cval: wp.array2d(dtype=wp.vec3), lower_1: wp.array2d(dtype=wp.mat33),
                      lower_2: wp.array2d(dtype=wp.mat33), diag_inv: wp.array2d(dtype=wp.mat33),
                      rhs: wp.array2d(dtype=wp.vec3), comp: wp.array2d(dtype=wp.vec3),
                      mu: wp.array2d(dtype=wp.vec3), e: int, n: int, g: int, clamped: int, w_interior: float,
                      dt2: float):
    """One exact Newton step on all constraints of env e (rows from ``build_jacobian``, contacts
    from the normals), starting from the warm multipliers lambda_0 = mu dt^2 (already applied in
    the prediction). Writes J^T dlambda into ``force`` and leaves the total multipliers
    lambda_0 + dlambda in ``rhs``.

    J W J^T + alpha / dt^2 is block banded: 3x3 blocks (one per segment), block i coupled to
    i - 1 and i - 2 only. One pass over the blocks assembles block row i, factors it (block
    Cholesky, L_ii kept as its inverse) and runs the forward substitution; the factor blocks of the
    two previous rows ride along in registers, and only what the back substitution needs is
    stored (lower_1 = L_{i,i-1}, lower_2 = L_{i,i-2}, diag_inv = L_ii^-1).
    """
    nb = n - 1
    floor = 1.0e-6 * w_interior  # keeps a row solvable when a contact removes its only free direction
    zero3 = wp.mat33(0.0)
    y_1 = wp.vec3(0.0)  # forward-substitution values of blocks i - 1 and i - 2
    y_2 = wp.vec3(0.0)
    lower_prev = zero3  # L_{i-1, i-2}
    inv_1 = zero3  # L_{i-1, i-1}^-1 and L_{i-2, i-2}^-1
    inv_2 = zero3
    for i in range(nb):
        base = block_base(i, g, clamped)
        base_1 = block_base(i - 1, g, clamped)
        base_2 = block_base(i - 2, g, clamped)
        c = comp[e, i]
        a0 = wp.mat33(c[0], 0.0, 0.0, 0.0, c[1], 0.0, 0.0, 0.0, c[2])  # block (i, i)
        a1 = zero3  # block (i, i - 1)
        a2 = zero3  # block (i, i - 2)
        for slot in range(3):
            p = base + slot
            if p >= 0 and p < n:
                w = particle_inv_mass(w_interior, g, clamped, p, n)
                if w > 0.0:
                    jp = jac[e, 3 * i + slot]
                    wj = weighted_rows(jp, w, normal_1[e, p], normal_2[e, p])
                    a0 = a0 + wj @ wp.transpose(jp)
                    s1 = p - base_1
                    if i >= 1 and s1 >= 0 and s1 <= 2:
                        a1 = a1 + wj @ wp.transpose(jac[e, 3 * (i - 1) + s1])
                    s2 = p - base_2
                    if i >= 2 and s2 >= 0 and s2 <= 2:
                        a2 = a2 + wj @ wp.transpose(jac[e, 3 * (i - 2) + s2])
        for k in range(3):
            a0[k, k] = wp.max(a0[k, k], floor)
        l2 = a2 @ wp.transpose(inv_2)  # L_{i, i-2}
        l1 = (a1 - l2 @ wp.transpose(lower_prev)) @ wp.transpose(inv_1)  # L_{i, i-1}
        schur = a0 - l2 @ wp.transpose(l2) - l1 @ wp.transpose(l1)
        inv_0 = lower_cholesky_inverse(schur, 1.0e-30)
        b = cval[e, i] - wp.cw_mul(c, mu[e, i]) * dt2  # -C - alpha~ lambda_0
        y = inv_0 @ (b - l1 @ y_1 - l2 @ y_2)
        lower_1[e, i] = l1
        lower_2[e, i] = l2
        diag_inv[e, i] = inv_0
        rhs[e, i] = y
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
        y = rhs[e, i]
        if i + 1 < nb:
            y = y - wp.transpose(lower_1[e, i + 1]) @ d_1
        if i + 2 < nb:
            y = y - wp.transpose(lower_2[e, i + 2]) @ d_2
        d_0 = wp.transpose(diag_inv[e, i]) @ y
        rhs[e, i] = d_0
        d_2 = d_1
        d_1 = d_0
    # J^T dlambda per particle
    jacobian_transpose_times(jac, rhs, force, e, n, g, clamped)
    for i in range(nb):
        rhs[e, i] = rhs[e, i] + mu[e, i] * dt2


@wp.func
def positions_finite(x: wp.array2d(dtype=wp.vec3), e: int, n: int) -> int:
    """1 while every particle is finite and within 100 m of the origin (the world's bound)."""
    for p in range(n):
        if not (wp.dot(x[e, p], x[e, p]) < 1.0e4):  # also true for NaN
            return 0
    return 1


@wp.func
def stretch_residual(x: wp.array2d(dtype=wp.vec3), rhs: wp.array2d(dtype=wp.vec3), e: int, n: int,
                     rest_length: float, stretch_alpha: float) -> float:
    """Largest |C + alpha lambda| of the stretch rows [m]."""
    residual = float(0.0)
    for i in range(n - 1):
        gap = rest_length - wp.length(x[e, i + 1] - x[e, i]) - stretch_alpha * rhs[e, i][0]
        residual = wp.max(residual, wp.abs(gap))
    return residual


@wp.func
def stretch_newton(x: wp.array2d(dtype=wp.vec3), normal_1: wp.array2d(dtype=wp.vec3),
                   normal_2: wp.array2d(dtype=wp.vec3), rhs: wp.array2d(dtype=wp.vec3),
                   tangent: wp.array2d(dtype=wp.vec3), tridiag: wp.array2d(dtype=wp.vec2), e: int, n: int,
                   g: int, clamped: int, w_interior: float, rest_length: float, stretch_alpha: float,
                   floor_gs: float):
    """One Newton iteration on the stretch rows alone: their J W J^T is tridiagonal (segments
    share one particle), solved exactly by the Thomas algorithm; the multipliers continue in rhs."""
    for i in range(n - 1):
        seg = x[e, i + 1] - x[e, i]
        length = wp.length(seg)
        tangent[e, i] = seg / wp.max(length, 1.0e-12)
        tridiag[e, i] = wp.vec2(length, 0.0)
    # forward elimination, tridiag[i] = (c'_i, d'_i)
    prev_c = float(0.0)
    prev_d = float(0.0)
    for i in range(n - 1):
        wa = particle_inv_mass(w_interior, g, clamped, i, n)
        wb = particle_inv_mass(w_interior, g, clamped, i + 1, n)
        t = tangent[e, i]
        wta = apply_inverse_mass(wa, normal_1[e, i], normal_2[e, i], t)
        wtb = apply_inverse_mass(wb, normal_1[e, i + 1], normal_2[e, i + 1], t)
        diag = wp.dot(t, wta) + wp.dot(t, wtb) + stretch_alpha + floor_gs
        sub = float(0.0)  # coupling with segment i - 1 through particle i
        if i > 0:
            sub = -wp.dot(tangent[e, i - 1], wta)
        sup = float(0.0)  # coupling with segment i + 1 through particle i + 1
        if i + 1 < n - 1:
            sup = -wp.dot(tangent[e, i + 1], wtb)
        gap = rest_length - tridiag[e, i][0] - stretch_alpha * rhs[e, i][0]
        pivot = diag - sub * prev_c
        prev_c = sup / pivot
        prev_d = (gap - sub * prev_d) / pivot
        tridiag[e, i] = wp.vec2(prev_c, prev_d)
    # back substitution (dlambda into tridiag[i][1]), then x_i -= W_i t_i dlambda_i and
    # x_{i+1} += W_{i+1} t_i dlambda_i with the tangents the system was built from
    dlam_next = float(0.0)
    for ii in range(n - 1):
        i = n - 2 - ii
        cd = tridiag[e, i]
        dlam_next = cd[1] - cd[0] * dlam_next
        tridiag[e, i] = wp.vec2(0.0, dlam_next)
    for i in range(n - 1):
        dlam = tridiag[e, i][1]
        t = tangent[e, i]
        wa = particle_inv_mass(w_interior, g, clamped, i, n)
        wb = particle_inv_mass(w_interior, g, clamped, i + 1, n)
        lam_block = rhs[e, i]
        rhs[e, i] = wp.vec3(lam_block[0] + dlam, lam_block[1], lam_block[2])
        x[e, i] = x[e, i] - apply_inverse_mass(wa, normal_1[e, i], normal_2[e, i], t) * dlam
        x[e, i + 1] = x[e, i + 1] + apply_inverse_mass(wb, normal_1[e, i + 1], normal_2[e, i + 1], t) * dlam


@wp.func
def gripper_pose(gripper: wp.array2d(dtype=wp.vec4), e: int, frame: int, alpha: float) -> wp.vec4:
    return gripper[e, frame] * (1.0 - alpha) + gripper[e, frame + 1] * alpha


@wp.func
def take_step(
    x: wp.array2d(dtype=wp.vec3), v: wp.array2d(dtype=wp.vec3), x_prev: wp.array2d(dtype=wp.vec3),
    v_prev: wp.array2d(dtype=wp.vec3), normal_1: wp.array2d(dtype=wp.vec3),
    normal_2: wp.array2d(dtype=wp.vec3), depth: wp.array2d(dtype=float), force: wp.array2d(dtype=wp.vec3),
    tangent: wp.array2d(dtype=wp.vec3), lengths: wp.array2d(dtype=wp.vec2), jac: wp.array2d(dtype=wp.mat33),
    cval: wp.array2d(dtype=wp.vec3), lower_1: wp.array2d(dtype=wp.mat33), lower_2: wp.array2d(dtype=wp.mat33),
    diag_inv: wp.array2d(dtype=wp.mat33), rhs: wp.array2d(dtype=wp.vec3), comp: wp.array2d(dtype=wp.vec3),
    mu: wp.array2d(dtype=wp.vec3), warm: wp.array2d(dtype=wp.vec3), solves: wp.array(dtype=int), ring: RingGeom, e: int, n: int, g: int,
    clamped: int, pose: wp.vec4, dt: float, model: RopeModel, w_interior: float, rest_length: float,
    radius: float, friction: float, wall_step: float, last_resort: int,
) -> float:
    """One XPBD substep of length dt: predict, contacts, exact solve, stretch sweeps, friction.

    Returns the largest remaining stretch-constraint residual |C + alpha lambda| [m] so that the
    caller can reject the step and retry with a shorter one. ``last_resort`` is 1 when the caller
    cannot split any further: a step the trust region shortened then gets the stretch repair.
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
    build_jacobian(x, tangent, lengths, jac, cval, comp, e, n, g, clamped, rest_length, stretch_alpha,
                   bend_alpha, tangent_clamp)
    jacobian_transpose_times(jac, mu, warm, e, n, g, clamped)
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
        for i in range(n - 1):
            mu[e, i] = mu[e, i] * shrink_warm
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
            for i in range(n - 1):
                mu[e, i] = rhs[e, i] * inv_dt2
            for p in range(n):
                depth[e, p] = 0.0
                warm[e, p] = x[e, p]
        # exact solve with the active contacts; a contact the solve pulls away from its surface is
        # dropped and the solve repeated (active set), so contacts stay unilateral and consistent
        attempt = int(0)
        if newton > 0:
            attempt = ACTIVE_SET_PASSES - 1  # a correction iteration keeps the contacts it starts with
        # the rows are linearised once at x; the active-set passes change only W
        build_jacobian(x, tangent, lengths, jac, cval, comp, e, n, g, clamped, rest_length, stretch_alpha,
                       bend_alpha, tangent_clamp)
        while attempt < ACTIVE_SET_PASSES:
            solve_constraints(normal_1, normal_2, force, jac, cval, lower_1, lower_2, diag_inv, rhs, comp, mu, e, n, g,
                              clamped, w_interior, dt * dt)
            released = int(0)
            for p in range(n):
                n1 = normal_1[e, p]
                n2 = normal_2[e, p]
                fp = force[e, p]
                wpp = particle_inv_mass(w_interior, g, clamped, p, n)
                # released only when the solve pulls harder than the prediction pressed it in (its
                # total normal impulse turns negative): a resting contact whose small correction
                # points outwards keeps its contact instead of chattering. A released particle is
                # not remembered: the warm start predicts it off the surface next substep (starting
                # it free there as well made resting contacts chatter)
                thr = depth[e, p] / wp.max(wpp, 1.0e-20)
                pull2 = wp.dot(n2, fp) > thr
                pull1 = wp.dot(n1, fp) > thr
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
        # trust region: a Newton step that would move a particle more than half a segment (a stiff
        # rope released far from equilibrium) is shortened as a whole; later substeps finish it
        largest = float(0.0)
        for p in range(n):
            w = particle_inv_mass(w_interior, g, clamped, p, n)
            largest = wp.max(largest, wp.length(apply_inverse_mass(w, normal_1[e, p], normal_2[e, p], force[e, p])))
        limit = TRUST_REGION * rest_length
        shortened = int(0)
        if largest > limit:
            shortened = 1
            shrink = limit / largest
            for p in range(n):
                force[e, p] = force[e, p] * shrink
            dt2 = dt * dt
            for i in range(n - 1):
                warm_lambda = mu[e, i] * dt2
                rhs[e, i] = warm_lambda + (rhs[e, i] - warm_lambda) * shrink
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
                lam_block = rhs[e, i]
                lam = lam_block[0]
                gap = rest_length - seg_len - stretch_alpha * lam
                dlam = gap / (wp.dot(t, wta) + wp.dot(t, wtb) + stretch_alpha + floor_gs)
                rhs[e, i] = wp.vec3(lam + dlam, lam_block[1], lam_block[2])
                x[e, i] = x[e, i] - wta * dlam
                x[e, i + 1] = x[e, i + 1] + wtb * dlam
        residual = stretch_residual(x, rhs, e, n, rest_length, stretch_alpha)
        # A step the trust region shortened is a linearised rotation cut short, which stretches
        # the rope: Newton iterations on the stretch rows alone put it back on its lengths, so it
        # is accepted as the partial progress it is (instead of being split into steps that the
        # trust region would shorten again, whose corrections would become spurious velocity)
        repair = int(0)
        while (shortened != 0 and last_resort != 0 and repair < REPAIR_ITERATIONS
               and residual > RESIDUAL_TOLERANCE * rest_length):
            stretch_newton(x, normal_1, normal_2, rhs, tangent, lengths, e, n, g, clamped, w_interior,
                           rest_length, stretch_alpha, floor_gs)
            residual = stretch_residual(x, rhs, e, n, rest_length, stretch_alpha)
            repair = repair + 1
        if newton > 0:
            if positions_finite(x, e, n) == 0 or not (residual < previous_residual):
                # no improvement (or float32 breakdown of a near-singular system): keep the iterate
                for p in range(n):
                    x[e, p] = warm[e, p]
                for i in range(n - 1):
                    rhs[e, i] = mu[e, i] * dt * dt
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
    for i in range(n - 1):
        mu[e, i] = rhs[e, i] * inv_dt2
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
    tangent: wp.array2d(dtype=wp.vec3),  # [env, segment] unit tangent and (length, 1 / length); also
    # stretch_newton's scratch (tangent, elimination coefficients) once the solve no longer needs them
    lengths: wp.array2d(dtype=wp.vec2),
    jac: wp.array2d(dtype=wp.mat33),  # [env, 3 * block + slot] gradients of the block's rows
    cval: wp.array2d(dtype=wp.vec3),  # [env, block] -C of the block's rows
    lower_1: wp.array2d(dtype=wp.mat33),  # [env, block] factor blocks L_{i,i-1}, L_{i,i-2}, L_ii^-1
    lower_2: wp.array2d(dtype=wp.mat33),
    diag_inv: wp.array2d(dtype=wp.mat33),
    rhs: wp.array2d(dtype=wp.vec3),  # [env, block] -C, then lambda, per row (stretch, bend_1, bend_2)
    comp: wp.array2d(dtype=wp.vec3),  # [env, block] alpha / dt^2
    mu: wp.array2d(dtype=wp.vec3),  # [env, block] last step's multipliers / dt^2 (warm start)
    warm: wp.array2d(dtype=wp.vec3),  # [env, particle] J^T mu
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
                residual = take_step(x, v, x_prev, v_prev, normal_1, normal_2, depth, force, tangent, lengths,
                                     jac, cval, lower_1, lower_2, diag_inv, rhs, comp, mu, warm, solves, ring, e, n,
                                     g, clamped, pose, h, model, w_interior, rest_length, radius, friction, wall_step, int(split >= MAX_SPLIT))
                if residual > tolerance and split < MAX_SPLIT:
                    for p in range(n):
                        x[e, p] = x_prev[e, p]
                        v[e, p] = v_prev[e, p]
                    for i in range(n - 1):
                        mu[e, i] = wp.vec3(0.0)  # the rejected step's multipliers are no warm start
                    split = split * 2
                    k = k * 2
                    splits[e] = splits[e] + 1
                else:
                    k = k + 1
                    worst = float(0.0)  # longest segment, squared
                    for i in range(n - 1):
                        seg = x[e, i + 1] - x[e, i]
                        worst = wp.max(worst, wp.dot(seg, seg))
                    max_stretch[e] = wp.max(max_stretch[e], wp.sqrt(worst) / rest_length)
                    if positions_finite(x, e, n) == 0:
                        diverged[e] = 1
        if record_every > 0:
            done = frame + 1
            if done % record_every == 0:
                kk = done // record_every - 1
                if kk < record.shape[1]:
                    for p in range(n):
                        record[e, kk, p] = x[e, p]
