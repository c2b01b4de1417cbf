"""Resting-pose candidates over padded convex hulls (PROTOCOL.md 5.2-5.3), batched JAX.

A hull facet ``f`` (outward unit normal ``n_f``, plane ``n_f . x = d_f``) is a candidate resting face
when the centre of mass ``c`` projected onto its plane, ``p_f = c + (d_f - n_f . c) n_f``, lies inside
the facet. For a convex polytope this is the same as ``p_f`` lying inside every other facet's
half-space, ``n_g . p_f <= d_g``: no polygon ordering is needed. Near-coplanar facets are merged:
facets whose normals are within ``merge_deg`` are linked and the connected components of that graph
are groups (a scanned, slightly curved base of 0.5-1 degree facets is one group); members of a group
are ignored in each other's inside test, and a group yields at most one candidate, its member with
the COM projection deepest inside (the facet the object actually rests on).

The candidate's up axis in the object frame is ``-n_f``. Its tilt to the scene pose is the angle
between ``up_obj`` (world up expressed in the object frame at the scene pose) and ``-n_f``.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from ..types import to_device

HI = jax.lax.Precision.HIGHEST


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class HullBatch:
    """Padded hull planes: normals [B, F, 3] outward unit, offsets [B, F] metres, mask [B, F],
    com [B, 3] metres (object frame)."""

    normals: jax.Array
    offsets: jax.Array
    mask: jax.Array
    com: jax.Array


def hull_batch(normals: Sequence[np.ndarray], offsets: Sequence[np.ndarray], coms: Sequence[np.ndarray],
               f_size: int, b_size: int | None = None) -> HullBatch:
    """Host: stack per-object planes into a HullBatch padded to ``f_size`` facets and ``b_size`` items
    (padded facets get normal +z, offset 0 and are masked; padded items repeat nothing and are masked)."""
    b = len(normals)
    b_size = b_size or b
    N = np.zeros((b_size, f_size, 3), np.float32)
    N[..., 2] = 1.0
    D = np.zeros((b_size, f_size), np.float32)
    M = np.zeros((b_size, f_size), bool)
    C = np.zeros((b_size, 3), np.float32)
    for i, (n, d, c) in enumerate(zip(normals, offsets, coms)):
        if len(n) > f_size:
            raise ValueError(f"hull with {len(n)} facets exceeds f_size={f_size}")
        N[i, : len(n)] = n
        D[i, : len(n)] = d
        M[i, : len(n)] = True
        C[i] = c
    return HullBatch(to_device(N), to_device(D), to_device(M), to_device(C))


def coplanar_groups(normals, mask, merge_cos):
    """Group label [F] per facet: the smallest index of its connected component in the graph linking
    facets with ``n_f . n_g > merge_cos`` (padded facets get label F)."""
    f = normals.shape[0]
    cos_fg = jnp.einsum("fk,gk->fg", normals, normals, precision=HI)
    adj = (cos_fg > merge_cos) & mask[None, :] & mask[:, None]
    big = jnp.int32(f)
    label0 = jnp.where(mask, jnp.arange(f, dtype=jnp.int32), big)

    def step(state):
        label, _ = state
        new = jnp.min(jnp.where(adj, label[None, :], big), axis=1)
        new = jnp.where(mask, jnp.minimum(new, label), big)
        return new, jnp.any(new != label)

    label, _ = jax.lax.while_loop(lambda s: s[1], step, (label0, jnp.asarray(True)))
    return label, cos_fg


def candidates_single(normals, offsets, mask, com, up_obj, merge_cos):
    """One hull: normals [F, 3], offsets [F], mask [F], com [3], up_obj [3] (unit) ->
    dict of [F] arrays: ``candidate`` (bool, at most one per coplanar group), ``group`` (int32 label),
    ``inside`` (bool, COM projection inside this facet of its group), ``tilt_deg`` (angle between
    up_obj and -n_f), ``margin`` (metres: in-plane distance of the COM projection to the nearest edge
    with a facet outside the group, negative outside), ``height`` (metres, COM above the facet plane)."""
    dt = normals.dtype
    f = normals.shape[0]
    group, cos_fg = coplanar_groups(normals, mask, merge_cos)
    same = (group[:, None] == group[None, :]) | ~mask[None, :] | ~mask[:, None]  # g ignored in f's test
    height = offsets - jnp.einsum("fk,k->f", normals, com, precision=HI)  # >= 0 for a COM inside
    proj = com[None, :] + height[:, None] * normals  # [F, 3]
    slack = offsets[None, :] - jnp.einsum("fk,gk->fg", proj, normals, precision=HI)  # >= 0 inside g
    sin_fg = jnp.sqrt(jnp.maximum(1.0 - cos_fg ** 2, 1e-12))
    dist = jnp.where(same, jnp.inf, slack / sin_fg)  # in-plane distance to the edge line with g
    margin = jnp.min(dist, axis=1)
    margin = jnp.where(jnp.isfinite(margin), margin, jnp.asarray(1e9, dt))
    inside = (margin >= 0) & mask
    # one candidate per group: the inside member with the largest margin (ties: lowest index)
    score = jnp.where(inside, margin, -jnp.inf)
    in_group = group[:, None] == group[None, :]
    better = in_group & ((score[None, :] > score[:, None]) |
                         ((score[None, :] == score[:, None]) & (jnp.arange(f)[None, :] < jnp.arange(f)[:, None])))
    best = ~jnp.any(better, axis=1)
    cos_t = jnp.clip(-jnp.einsum("fk,k->f", normals, up_obj, precision=HI), -1.0, 1.0)
    tilt = jnp.degrees(jnp.arccos(cos_t)).astype(dt)
    return {"candidate": inside & best, "group": group, "inside": inside, "tilt_deg": tilt,
            "margin": margin, "height": height}


@functools.partial(jax.jit, static_argnames=("merge_deg",))
def candidates(hulls: HullBatch, up_obj: jax.Array, merge_deg: float = 1.0) -> dict:
    """Batched ``candidates_single``: hulls [B, F], up_obj [B, 3] -> dict of [B, F] arrays."""
    merge_cos = float(np.cos(np.radians(merge_deg)))
    up = up_obj / jnp.linalg.norm(up_obj, axis=-1, keepdims=True)
    fn = functools.partial(candidates_single, merge_cos=merge_cos)
    return jax.vmap(fn)(hulls.normals, hulls.offsets, hulls.mask, hulls.com, up)
