"""Rotations. Quaternions are (w, x, y, z), unit norm, active rotations of column vectors."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

# Root of psi^4 = psi + 4 (Alexa, "Super-Fibonacci Spirals", CVPR 2022).
PSI = 1.533751168755204288118041


def super_fibonacci(n: int) -> np.ndarray:
    """[n, 4] float64 unit quaternions (w, x, y, z) from the super-Fibonacci spiral (PROTOCOL.md 3.3).

    The protocol's tuple (r sin a, r cos a, R sin b, R cos b) is read as (w, x, y, z); any fixed
    reading gives the same near-uniform set up to a fixed reflection of S^3."""
    s = np.arange(n, dtype=np.float64) + 0.5
    r = np.sqrt(s / n)
    big_r = np.sqrt(1.0 - s / n)
    alpha = 2.0 * np.pi * s / np.sqrt(2.0)
    beta = 2.0 * np.pi * s / PSI
    return np.stack([r * np.sin(alpha), r * np.cos(alpha), big_r * np.sin(beta), big_r * np.cos(beta)], axis=-1)


def quat_to_matrix(q):
    """q: [..., 4] (w, x, y, z) -> [..., 3, 3] rotation matrices (normalises q; works on numpy or jax)."""
    xp = jnp if not isinstance(q, np.ndarray) else np
    q = q / xp.linalg.norm(q, axis=-1, keepdims=True)
    rows = _quat_entries(q[..., 0], q[..., 1], q[..., 2], q[..., 3])
    return xp.stack([xp.stack(r, axis=-1) for r in rows], axis=-2)


def _quat_entries(w, x, y, z):
    """The rotation matrix of the unit quaternion (w, x, y, z) as a 3 x 3 nested list of its entries
    (elementwise arithmetic only: numpy, jax or inside a Pallas kernel)."""
    return [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]


def rotation_angle(ra, rb):
    """Geodesic angle in radians between rotation matrices ra, rb: [..., 3, 3] (broadcasting)."""
    tr = jnp.sum(ra * rb, axis=(-2, -1))  # trace(ra^T rb)
    return jnp.arccos(jnp.clip((tr - 1.0) / 2.0, -1.0, 1.0))


# cyclic Jacobi sweeps of ``best_rotation``'s 4 x 4 eigenproblem: on 4,000 random float32 fits (anisotropic,
# noisy, mirrored) 4 sweeps reach the float32 SVD's accuracy and more change nothing, 3 leave errors of 2e-2
# (tests/test_geometry.py fails at 3); the fifth and sixth are margin (a few hundred flops per fit)
JACOBI_SWEEPS = 6


def _horn_matrix(s):
    """Horn's symmetric 4 x 4 matrix of h (h_ij = sum_n a_ni b_nj, given as its entries s[i][j], arrays of
    one shape) as its 10 upper entries {(i, j): array}: q^T N q = tr(R(q) h) for a unit quaternion
    q (w, x, y, z)."""
    (xx, xy, xz), (yx, yy, yz), (zx, zy, zz) = s
    return {(0, 0): xx + yy + zz, (0, 1): yz - zy, (0, 2): zx - xz, (0, 3): xy - yx,
            (1, 1): xx - yy - zz, (1, 2): xy + yx, (1, 3): zx + xz,
            (2, 2): -xx + yy - zz, (2, 3): yz + zy, (3, 3): -xx - yy + zz}


_UPPER = tuple((i, j) for i in range(4) for j in range(i, 4))


def rotation_entries(s, sweeps: int = JACOBI_SWEEPS, unroll: bool = True):
    """``best_rotation`` on entries: s[i][j] (arrays of one shape) -> R's entries, a 3 x 3 nested list of
    arrays of that shape. Only elementwise ops (no stacking, no reductions), so the same code runs as XLA
    ops on a batch and inside a Pallas kernel on a block of lanes (``rotation_pallas``). ``unroll``: the
    sweeps as straight-line code (the kernel's registers) or one sweep in a ``fori_loop`` (a sixth of the
    program for XLA to compile)."""
    a = _horn_matrix(s)
    one, zero = jnp.ones_like(a[0, 0]), jnp.zeros_like(a[0, 0])
    v = [[one if i == j else zero for j in range(4)] for i in range(4)]  # v[r][c]: row r of eigenvector c
    if unroll:
        for _ in range(sweeps):
            _sweep(a, v, zero)
    else:
        def body(_, carry):
            aa, vv = dict(zip(_UPPER, carry[0])), [list(row) for row in carry[1]]
            _sweep(aa, vv, zero)
            return tuple(aa[k] for k in _UPPER), tuple(tuple(row) for row in vv)

        flat_a, flat_v = jax.lax.fori_loop(0, sweeps, body, (tuple(a[k] for k in _UPPER), tuple(tuple(r) for r in v)))
        a, v = dict(zip(_UPPER, flat_a)), [list(row) for row in flat_v]
    return _rotation_of_top(a, v)


def _sweep(a, v, zero):
    """One cyclic Jacobi sweep over the 6 pairs, updating ``a`` (the 10 upper entries) and ``v`` (the
    eigenvector columns) in place."""

    def at(i, j):
        return a[(i, j) if i <= j else (j, i)]

    for p in range(3):
        for q in range(p + 1, 4):
            apq, app, aqq = a[p, q], a[p, p], a[q, q]
            d = aqq - app
            # t = tan(theta) of the rotation zeroing a_pq, the smaller root (|theta| <= pi/4):
            # sign(d) 2 a_pq / (|d| + hypot(d, 2 a_pq)), with t = 0 when a_pq = 0
            den = jnp.abs(d) + jnp.sqrt(d * d + 4.0 * apq * apq)
            t = jnp.where(den > 0, jnp.where(d < 0, -2.0, 2.0) * apq / jnp.where(den > 0, den, 1.0), 0.0)
            c = 1.0 / jnp.sqrt(1.0 + t * t)
            sn = t * c
            new = {(p, p): app - t * apq, (q, q): aqq + t * apq, (p, q): zero}
            for r in (r for r in range(4) if r not in (p, q)):
                arp, arq = at(r, p), at(r, q)
                new[(min(r, p), max(r, p))] = c * arp - sn * arq
                new[(min(r, q), max(r, q))] = sn * arp + c * arq
            a.update(new)
            for r in range(4):
                vrp, vrq = v[r][p], v[r][q]
                v[r][p], v[r][q] = c * vrp - sn * vrq, sn * vrp + c * vrq


def _rotation_of_top(a, v):
    """The rotation entries of the unit quaternion in the eigenvector column of the largest diagonal entry."""
    best, (w, x, y, z) = a[0, 0], [v[r][0] for r in range(4)]
    for j in range(1, 4):  # the largest eigenvalue's column; ties to the first
        take = a[j, j] > best
        best = jnp.where(take, a[j, j], best)
        w, x, y, z = (jnp.where(take, v[r][j], old) for r, old in zip(range(4), (w, x, y, z)))
    inv = 1.0 / jnp.sqrt(w * w + x * x + y * y + z * z)  # Jacobi's columns are unit up to rounding
    return _quat_entries(w * inv, x * inv, y * inv, z * inv)


def best_rotation(h, sweeps: int = JACOBI_SWEEPS):
    """The proper rotation R maximising tr(R h), i.e. argmin_R sum_n |R a_n - b_n|^2 for the
    cross-covariance h [..., 3, 3] = sum_n a_n b_n^T (Kabsch without an SVD), -> [..., 3, 3].

    Horn's closed form (J. Opt. Soc. Am. A 4(4), 1987): R is the rotation of the unit quaternion that is
    the top eigenvector of a symmetric 4 x 4 matrix built from h. The eigenvector comes from ``sweeps``
    cyclic Jacobi sweeps written as elementwise array ops on the batch (``rotation_entries``; no
    linear-algebra call). A reflection never comes out (a quaternion's rotation is proper), so no
    determinant fix is needed; where the top eigenvalue is repeated (a degenerate h, e.g. collinear
    points) any rotation of that eigenspace is optimal, as for the SVD; h = 0 gives the identity."""
    r = rotation_entries([[h[..., i, j] for j in range(3)] for i in range(3)], sweeps, unroll=False)
    return jnp.stack([jnp.stack(row, axis=-1) for row in r], axis=-2)
