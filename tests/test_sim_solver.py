"""The hand-written block Cholesky of ``sim.xpbd_kernels.solve_constraints`` against numpy's dense
solve of the same system, for a bent rope with contacts, clamped in the middle and unclamped."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from sim import xpbd_kernels as K

N = 12
DT2 = (1.0 / 120.0) ** 2
W_INTERIOR = 1.0 / (0.01 * 0.012)
REST_LENGTH_M = 0.012


@wp.kernel
def _solve_once(x: wp.array2d(dtype=wp.vec3), normal_1: wp.array2d(dtype=wp.vec3),
                normal_2: wp.array2d(dtype=wp.vec3), force: wp.array2d(dtype=wp.vec3),
                tangent: wp.array2d(dtype=wp.vec3), lengths: wp.array2d(dtype=wp.vec2),
                jac: wp.array2d(dtype=wp.mat33), cval: wp.array2d(dtype=wp.vec3),
                lower_1: wp.array2d(dtype=wp.mat33), lower_2: wp.array2d(dtype=wp.mat33),
                diag_inv: wp.array2d(dtype=wp.mat33), rhs: wp.array2d(dtype=wp.vec3),
                comp: wp.array2d(dtype=wp.vec3), mu: wp.array2d(dtype=wp.vec3), n: int, g: int, clamped: int,
                stretch_alpha: float, bend_alpha: float, w_interior: float, rest_length: float, dt2: float):
    e = wp.tid()
    K.build_jacobian(x, tangent, lengths, jac, cval, comp, e, n, g, clamped, rest_length, stretch_alpha,
                     bend_alpha, wp.vec3(1.0, 0.0, 0.0))
    K.solve_constraints(normal_1, normal_2, force, jac, cval, lower_1, lower_2, diag_inv, rhs, comp, mu, e, n, g,
                        clamped, w_interior, dt2)


def _run(g: int, clamped: int):
    rng = np.random.default_rng(3 + g + clamped)
    angles = np.cumsum(rng.normal(0.0, 0.4, N - 1))  # a bent rope in the x-z plane, with a little y
    steps = np.stack([np.cos(angles), 0.1 * rng.normal(size=N - 1), np.sin(angles)], axis=1)
    steps *= REST_LENGTH_M * rng.uniform(0.97, 1.03, (N - 1, 1)) / np.linalg.norm(steps, axis=1, keepdims=True)
    x = np.concatenate([np.zeros((1, 3)), np.cumsum(steps, axis=0)])
    n1 = np.zeros((N, 3))
    n2 = np.zeros((N, 3))
    n1[[2, 7]] = (0.0, 0.0, 1.0)  # two particles on a floor, one of them also against a wall
    n2[7] = (1.0, 0.0, 0.0)
    mu = rng.normal(0.0, 50.0, (N - 1, 3))
    nb = N - 1
    f32 = lambda a, dtype=wp.vec3: wp.array(np.asarray(a, np.float32)[None], dtype=dtype)  # noqa: E731
    zeros = lambda shape, dtype: wp.zeros((1,) + shape, dtype=dtype)  # noqa: E731
    arrays = dict(x=f32(x), normal_1=f32(n1), normal_2=f32(n2), force=zeros((N,), wp.vec3),
                  tangent=zeros((nb,), wp.vec3), lengths=zeros((nb,), wp.vec2), jac=zeros((3 * nb,), wp.mat33),
                  cval=zeros((nb,), wp.vec3), lower_1=zeros((nb,), wp.mat33), lower_2=zeros((nb,), wp.mat33),
                  diag_inv=zeros((nb,), wp.mat33), rhs=zeros((nb,), wp.vec3), comp=zeros((nb,), wp.vec3),
                  mu=f32(mu))
    stretch_alpha, bend_alpha = 1e-6 / DT2, 0.012 / 1e-4 / DT2
    wp.launch(_solve_once, dim=1, inputs=[*arrays.values(), N, g, clamped, stretch_alpha, bend_alpha, W_INTERIOR,
                                           REST_LENGTH_M, DT2], device="cpu")
    out = {k: v.numpy()[0].astype(np.float64) for k, v in arrays.items()}
    # the same system, dense: rows (block, row), columns (particle, xyz)
    jac = out["jac"].reshape(nb, 3, 3, 3)  # [block, slot, row, xyz]
    J = np.zeros((3 * nb, 3 * N))
    for i in range(nb):
        base = i - 1 if (clamped == 0 or i >= g) else i
        for slot in range(3):
            p = base + slot
            if 0 <= p < N:
                J[3 * i:3 * i + 3, 3 * p:3 * p + 3] += jac[i, slot]
    W = np.zeros((3 * N, 3 * N))
    for p in range(N):
        w = 0.0 if (clamped and p == g) else (2.0 if p in (0, N - 1) else 1.0) * W_INTERIOR
        W[3 * p:3 * p + 3, 3 * p:3 * p + 3] = w * (np.eye(3) - np.outer(n1[p], n1[p]) - np.outer(n2[p], n2[p]))
    A = J @ W @ J.T + np.diag(out["comp"].ravel())
    A[np.diag_indices_from(A)] = np.maximum(np.diag(A), 1e-6 * W_INTERIOR)
    b = out["cval"].ravel() - out["comp"].ravel() * mu.ravel().astype(np.float32) * DT2
    dlam = np.linalg.solve(A, b)
    return out, J, dlam, mu


@pytest.mark.parametrize("g, clamped", [(5, 1), (0, 0)])
def test_block_cholesky_solves_the_same_system_as_a_dense_solve(g, clamped):
    out, J, dlam, mu = _run(g, clamped)
    lam = out["rhs"].ravel()  # lambda_0 + dlambda
    got = lam - mu.ravel() * DT2
    scale = np.abs(dlam).max()
    assert scale > 0.0
    np.testing.assert_allclose(got, dlam, atol=2e-4 * scale)
    np.testing.assert_allclose(out["force"].ravel(), J.T @ got, atol=2e-4 * np.abs(J.T @ dlam).max())
