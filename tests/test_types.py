"""Padded pytrees: bucketing, jit/vmap, and sharding over several (forced host) devices."""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import jax
import pytest
import numpy as np
import trimesh

import jaxeval
from jaxeval.types import DEFAULT_BUCKETS, bucket_indices, bucket_size, mesh_batch, pad_mesh


def test_bucket_sizes_are_few_and_monotone():
    sizes = {bucket_size(n) for n in range(1, 200_000, 97)}
    assert len(sizes) <= len(DEFAULT_BUCKETS)
    assert all(bucket_size(n) >= n for n in (1, 1024, 1025, 16_384, 300_000))
    assert bucket_size(300_000) % 1024 == 0


def test_mesh_batch_pads_and_masks(ycb):
    a, b = ycb("061_foam_brick"), ycb("025_mug")
    mb = mesh_batch([a, b])
    assert mb.vertices.shape[1] >= len(b.vertices) and mb.faces.shape[1] >= len(b.faces)
    assert int(mb.face_mask[0].sum()) == len(a.faces) and int(mb.vertex_mask[1].sum()) == len(b.vertices)
    np.testing.assert_allclose(np.asarray(mb.vertices[0, : len(a.vertices)]), a.vertices, atol=1e-7)
    groups = bucket_indices([a, b, a])
    assert sorted(i for g in groups.values() for i in g) == [0, 1, 2]
    assert any({0, 2} <= set(g) for g in groups.values())  # both bricks share one bucket


def test_padding_does_not_change_samples():
    box = trimesh.creation.box((0.1, 0.2, 0.05))
    small = mesh_batch([box], 8, 12)
    big = mesh_batch([box], 64, 256)
    pa, _ = jaxeval.sample_surface(small, jax.random.key(0), n=500)
    pb, _ = jaxeval.sample_surface(big, jax.random.key(0), n=500)
    np.testing.assert_allclose(np.asarray(pa.points), np.asarray(pb.points), atol=1e-7)
    assert pad_mesh(box.vertices, box.faces, 8, 12)["face_mask"].all()


def test_pytrees_jit_and_vmap():
    pts = jaxeval.point_batch([np.random.default_rng(0).normal(size=(100, 3)).astype(np.float32)] * 3)
    leaves, treedef = jax.tree_util.tree_flatten(pts)
    assert len(leaves) == 2
    out = jax.jit(jax.vmap(lambda p, m: jaxeval.PointBatch(p * 2, m).count))(pts.points, pts.mask)
    assert out.tolist() == [100, 100, 100]


def test_chamfer_sharded_over_devices_matches_one_device():
    """The batch axis shards over 4 forced host devices; results equal the single-device run."""
    code = textwrap.dedent("""
        import jax, numpy as np, jaxeval
        from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
        assert len(jax.devices()) == 4
        rng = np.random.default_rng(0)
        a = jaxeval.point_batch([rng.normal(size=(500, 3)).astype(np.float32) for _ in range(8)])
        b = jaxeval.point_batch([rng.normal(size=(400, 3)).astype(np.float32) for _ in range(8)])
        ref = jaxeval.chamfer(a, b, nn_method="brute")["cd"]
        mesh = Mesh(np.array(jax.devices()), ("batch",))
        shard = lambda x: jax.device_put(x, NamedSharding(mesh, P("batch")))
        a_s, b_s = jax.tree_util.tree_map(shard, a), jax.tree_util.tree_map(shard, b)
        out = jaxeval.chamfer(a_s, b_s, nn_method="brute")["cd"]
        assert len(out.sharding.device_set) == 4, out.sharding
        np.testing.assert_allclose(np.asarray(out), np.asarray(ref), rtol=1e-6)
        print("ok")
    """)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0 and "ok" in res.stdout, res.stderr[-2000:]


def test_public_api_takes_plain_arrays_like_pytorch3d(ycb):
    """jaxeval.chamfer / sample_surface / align on plain numpy arrays (with lengths), against a float64
    scipy reference; unbatched in, unbatched out."""
    import numpy as np
    import trimesh
    from scipy.spatial import cKDTree

    import jaxeval

    rng = np.random.default_rng(0)
    a = trimesh.sample.sample_surface(ycb("025_mug"), 700, seed=1)[0]
    b = trimesh.sample.sample_surface(ycb("025_mug"), 500, seed=2)[0] + rng.normal(0, 1e-3, (500, 3))
    ref = 0.5 * (cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean())
    got = jaxeval.chamfer(a.astype(np.float32), b.astype(np.float32))
    assert np.ndim(got["cd"]) == 0
    assert float(got["cd"]) == pytest.approx(ref, rel=1e-5)
    # batched with lengths: the padded tail is ignored
    pad = np.zeros((2, 800, 3), np.float32)
    pad[0, :700], pad[1, :500] = a, b
    pad[0, 700:], pad[1, 500:] = 9.0, -9.0  # garbage beyond the lengths
    got2 = jaxeval.chamfer(pad[:1], pad[1:], pred_lengths=np.array([700]), gt_lengths=np.array([500]))
    assert got2["cd"].shape == (1,) and float(got2["cd"][0]) == pytest.approx(ref, rel=1e-5)
    mesh = ycb("025_mug")
    pts, nrm = jaxeval.sample_surface((np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces)),
                                      jax.random.key(0), n=256)
    assert pts.points.shape == (256, 3) and bool(pts.mask.all())
    assert np.abs(trimesh.proximity.closest_point(mesh, np.asarray(pts.points, np.float64))[1]).max() < 1e-4
    cfg = jaxeval.AlignConfig(n_starts=8, stages=(jaxeval.Stage(0, 0, 30, 1),))
    al = jaxeval.align(a.astype(np.float32), a.astype(np.float32) + np.float32([0.01, 0, 0]), config=cfg)
    assert np.ndim(al.rmse) == 0 and float(al.rmse) < 1e-4
