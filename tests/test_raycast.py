"""Ray-mesh kernel and antipodal candidates vs Embree (trimesh ray_pyembree) on real YCB meshes."""
from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from jaxeval.geometry import raycast

ROOT = Path(__file__).resolve().parents[1]
YCB = ROOT.parent / "shared" / "data" / "ycb_models"
pytestmark = pytest.mark.skipif(not YCB.exists(), reason="real YCB meshes not available")
embree = pytest.importorskip("trimesh.ray.ray_pyembree")


def _mesh(name):
    return trimesh.load(YCB / name / "nontextured.ply", process=False)


def _embree_first(mesh, o, d):
    """Embree nearest hit distance per ray (inf on a miss), float64 in/out."""
    rmi = embree.RayMeshIntersector(mesh)
    loc, ir, it = rmi.intersects_location(o, d, multiple_hits=False)
    t = np.full(len(o), np.inf)
    f = np.full(len(o), -1)
    t[ir] = np.linalg.norm(loc - o[ir], axis=1)
    f[ir] = it
    return t, f


@pytest.mark.parametrize("name", ["025_mug", pytest.param("011_banana", marks=pytest.mark.slow),
                                  pytest.param("006_mustard_bottle", marks=pytest.mark.slow)])
def test_first_hit_matches_embree(name):
    mesh = _mesh(name)
    rng = np.random.default_rng(1)
    c = mesh.bounds.mean(0)
    ext = float(np.max(np.ptp(mesh.vertices, 0)))
    # rays from a sphere around the object towards random points inside its box, and from inside
    o1 = c + rng.normal(size=(1500, 3)) * ext
    tgt = c + (rng.random((1500, 3)) - 0.5) * np.ptp(mesh.vertices, 0)
    d1 = tgt - o1
    o2, fi = trimesh.sample.sample_surface(mesh, 1000, seed=3)
    d2 = -mesh.face_normals[fi] + 0.2 * rng.normal(size=(1000, 3))
    o2 = o2 + 1e-4 * d2 / np.linalg.norm(d2, axis=1, keepdims=True)
    o = np.concatenate([o1, o2])
    d = np.concatenate([d1, d2])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t_ref, f_ref = _embree_first(mesh, o, d)
    t, f = raycast.first_hit(jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32),
                             jnp.asarray(mesh.triangles, jnp.float32), jnp.ones(len(mesh.faces), bool))
    t, f = np.asarray(t, np.float64), np.asarray(f)
    same_hit = np.isfinite(t) == np.isfinite(t_ref)
    both = np.isfinite(t) & np.isfinite(t_ref)
    close = np.abs(t[both] - t_ref[both]) < 1e-5
    # rays grazing an edge may go either way in float32: allow 0.2% of rays to differ
    assert same_hit.mean() >= 0.998, (name, (~same_hit).sum())
    assert close.mean() >= 0.998, (name, np.sort(np.abs(t[both] - t_ref[both]))[-5:])
    assert np.isfinite(t_ref).sum() > 1000  # the comparison is not vacuous
    assert (f[both] == f_ref[both]).mean() > 0.99


def test_antipodal_candidates_deterministic_and_exit_points():
    mesh = _mesh("025_mug")
    tris = jnp.asarray(mesh.triangles, jnp.float32)
    mask = jnp.ones(len(mesh.faces), bool)
    kw = dict(n=2000, cone_rad=np.pi / 16, depth_jitter=0.005, max_width=0.08, friction_deg=22.5)
    a = raycast.antipodal_candidates(jax.random.PRNGKey(7), tris, mask, **kw)
    b = raycast.antipodal_candidates(jax.random.PRNGKey(7), tris, mask, **kw)
    for k in a:
        np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]))
    v = np.asarray(a["valid"])
    assert 50 < v.sum() < 2000
    # second contact = Embree's first hit along the same ray (float64 reference)
    p1 = np.asarray(a["p1"], np.float64)
    ax = np.asarray(a["axis"], np.float64)
    t_ref, _ = _embree_first(mesh, p1 + 1e-4 * ax, ax)
    w = np.asarray(a["width"], np.float64)
    fin = np.isfinite(w) & np.isfinite(t_ref)
    assert np.mean(np.abs(w[fin] - (t_ref[fin] + 1e-4)) < 2e-5) > 0.99
    # cone and friction tests hold for every valid candidate
    n1, n2 = np.asarray(a["n1"]), np.asarray(a["n2"])
    cos = np.cos(np.deg2rad(22.5))
    assert np.all(np.sum(-n1[v] * ax[v], 1) >= cos - 1e-5)
    assert np.all(np.sum(n2[v] * ax[v], 1) >= cos - 1e-5)
    assert np.all(w[v] < 0.08)
    assert np.all(np.degrees(np.arccos(np.clip(np.sum(-n1 * ax, 1), -1, 1))) <= 180 / 16 + 1e-3)
