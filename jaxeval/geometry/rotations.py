"""Rotations. Quaternions are (w, x, y, z), unit norm, active rotations of column vectors."""
from __future__ import annotations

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
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return xp.stack([xp.stack(r, axis=-1) for r in rows], axis=-2)


def rotation_angle(ra, rb):
    """Geodesic angle in radians between rotation matrices ra, rb: [..., 3, 3] (broadcasting)."""
    tr = jnp.sum(ra * rb, axis=(-2, -1))  # trace(ra^T rb)
    return jnp.arccos(jnp.clip((tr - 1.0) / 2.0, -1.0, 1.0))
