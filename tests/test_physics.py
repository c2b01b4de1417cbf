"""D3 physics layer: mass model and hull are MuJoCo's, canonical padded MJX models batch many meshes
exactly, candidates match trimesh.poses.compute_stable_poses on real YCB meshes, the tilt loss has
finite gradients matching finite differences."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import trimesh

from jaxeval.physics import hull as H
from jaxeval.physics import mjx_model as MM

CFG = MM.SimConfig()
YCB = ("002_master_chef_can", "003_cracker_box", "004_sugar_box", "005_tomato_soup_can",
       "006_mustard_bottle", "007_tuna_fish_can", "008_pudding_box", "009_gelatin_box",
       "010_potted_meat_can", "011_banana", "019_pitcher_base", "021_bleach_cleanser", "024_bowl",
       "025_mug", "035_power_drill", "036_wood_block", "037_scissors", "040_large_marker",
       "051_large_clamp", "052_extra_large_clamp", "061_foam_brick")


_MESHES: dict = {}


@pytest.fixture(scope="module")
def objects(ycb):
    from jaxeval.metrics.stability import D3Config, prepare_objects

    _MESHES.update({n: ycb(n) for n in YCB})
    return dict(zip(YCB, prepare_objects([ycb(n) for n in YCB], D3Config(sim=CFG))))


def _meta(model) -> dict:
    """Static (non-leaf) fields of an MJX Model, flattened with dotted names."""
    import jax

    out = {}
    for f in dataclasses.fields(model):
        v = getattr(model, f.name)
        if f.name == "_impl":
            for g in dataclasses.fields(v):
                w = getattr(v, g.name)
                if not isinstance(w, (jax.Array, tuple)):
                    out[f"_impl.{g.name}"] = w
        elif not isinstance(v, jax.Array) and f.name not in ("opt", "stat"):
            out[f.name] = v
    return out


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.shape(a) == np.shape(b) and np.array_equal(a, b)
    return a == b


def test_only_mesh_metadata_differs_between_objects(ycb):
    """The canonicalisation rests on this: two different meshes' MJX models differ in static metadata
    only in fields that mjx.step never reads (re-checked whenever the mujoco pins move)."""
    from mujoco import mjx

    models = [mjx.put_model(MM.build_mjmodel(MM.mass_model(ycb(n), CFG), CFG))
              for n in ("003_cracker_box", "025_mug", "011_banana")]
    box = mjx.put_model(MM.build_mjmodel(MM.mass_model(trimesh.creation.box((0.1, 0.2, 0.3)), CFG), CFG))
    treedef, _, tmpl = MM.template(CFG)
    ref = _meta(tmpl)
    allowed = MM.STATIC_FIELDS_ALLOWED_TO_DIFFER | MM.SPARSITY_FIELDS
    full = {(i, j) for i in range(6) for j in range(i + 1)}
    for m in models + [box]:
        diff = {k for k, v in _meta(m).items() if not _same(v, ref[k])}
        assert diff <= allowed, diff - allowed
        # the template's inertia sparsity pattern is the full one, a superset of every object's
        rows = np.repeat(np.arange(m.nv), m.M_rownnz)
        assert set(zip(rows.tolist(), np.asarray(m.M_colind).tolist())) <= full
    rows = np.repeat(np.arange(tmpl.nv), tmpl.M_rownnz)
    assert set(zip(rows.tolist(), np.asarray(tmpl.M_colind).tolist())) == full
    assert "M_colind" in {k for k, v in _meta(box).items() if not _same(v, ref[k])}  # the box is "simple"
    # and mjx.step's code never reads them
    import inspect

    from mujoco.mjx._src import collision_driver, constraint, forward, smooth, solver

    from mujoco.mjx._src import support

    src = "".join(inspect.getsource(mod) for mod in (forward, smooth, collision_driver, constraint, solver, support))
    for k in MM.STATIC_FIELDS_ALLOWED_TO_DIFFER:
        name = k.split(".")[-1]
        if name in ("geom_rbound_hfield",):  # read only for height-field pairs
            continue
        assert f"m.{name}" not in src and f".{name}[" not in src, name


def test_hull_padding_is_exact():
    """Repeating vertex 0 leaves the plane-contact manifold MJX computes unchanged (every orientation)."""
    import jax.numpy as jnp
    from mujoco.mjx._src.collision_convex import _manifold_points

    rng = np.random.default_rng(0)
    v = trimesh.convex.convex_hull(rng.normal(size=(40, 3)) * [0.05, 0.03, 0.02]).vertices.astype(np.float32)
    vp = np.concatenate([v, np.repeat(v[:1], 64 - len(v), 0)])
    for _ in range(50):
        n = rng.normal(size=3).astype(np.float32)
        n /= np.linalg.norm(n)
        out = []
        for verts in (v, vp):
            support = -(jnp.asarray(verts) @ n)
            idx = _manifold_points(jnp.asarray(verts), support > jnp.maximum(0, support.max() - 1e-3), jnp.asarray(n))
            out.append((np.asarray(verts)[np.asarray(idx)], np.asarray(support)[np.asarray(idx)]))
        np.testing.assert_array_equal(out[0][0], out[1][0])
        np.testing.assert_array_equal(out[0][1], out[1][1])


def test_canonical_rollouts_match_mujoco_c(objects):
    """Batched canonical MJX rollouts (several meshes, one kernel) end where MuJoCo's C simulator ends
    for each object's own model: within 1 degree and 2 mm after 1 s from a 5-degree tilt (some poses
    settle back, some topple). A template with a simple body would mask the inertia couplings."""
    import mujoco

    from jaxeval.physics import rollout_host as RO

    names = ["006_mustard_bottle", "025_mug", "011_banana", "035_power_drill"]
    objs = [objects[n] for n in names]
    ups = []
    for o in objs:
        f = int(np.argmin(o.facet_normals[:, 2]))  # the facet facing down in the object frame
        ups.append(-o.facet_normals[f])
    idx = np.repeat(np.arange(len(objs)), 8)
    up = np.asarray(ups)[idx]
    az = np.tile(np.arange(8) * np.pi / 4, len(objs))
    R0 = RO.perturbed_rotations(up, az, np.radians(5.0))
    q0 = RO.initial_qpos(np.stack([objs[i].hull_vertices for i in idx]), np.stack([objs[i].com for i in idx]), R0)
    steps = int(1.0 / CFG.timestep)
    qpos, _ = RO.simulate(objs, idx, q0, CFG, chunk=256, n_steps=steps)
    for r in range(len(idx)):
        mesh = objects[names[idx[r]]]
        mj = MM.build_mjmodel(MM.mass_model(_MESHES[names[idx[r]]], CFG), CFG)
        d = mujoco.MjData(mj)
        d.qpos[:] = q0[r]
        for _ in range(steps):
            mujoco.mj_step(mj, d)
        Rc, Rx = RO.quat_to_mat(d.qpos[3:7][None])[0], RO.quat_to_mat(qpos[r, 3:7][None])[0]
        ang = np.degrees(np.arccos(np.clip((np.trace(Rc.T @ Rx) - 1) / 2, -1, 1)))
        assert ang < 1.0 and np.linalg.norm(d.qpos[:3] - qpos[r, :3]) < 2e-3, (names[idx[r]], r, ang)


def test_mass_and_hull_are_mujocos(objects, ycb):
    for name, o in objects.items():
        mesh = ycb(name)
        assert o.status == "ok" and o.flags == [], (name, o.status, o.flags)
        mp = mesh.mass_properties  # float64 reference
        np.testing.assert_allclose(o.com, mp.center_mass, atol=1e-7)
        assert o.mass == pytest.approx(mp.volume * CFG.density, rel=1e-6)
        hv = o.hull_vertices
        assert 4 <= len(hv) <= CFG.maxhullvert
        d, _ = __import__("scipy.spatial", fromlist=["cKDTree"]).cKDTree(mesh.vertices).query(hv)
        assert d.max() < 1e-6  # the hull MJX collides is a subset of the mesh's vertices
        assert np.all(hv @ o.facet_normals.T <= o.facet_offsets + 1e-6)  # planes bound the hull
        assert np.all(o.facet_normals @ o.com < o.facet_offsets)  # COM inside


def test_mass_model_repairs_and_flags(ycb):
    box = trimesh.creation.box((0.1, 0.08, 0.06))
    inv = trimesh.Trimesh(box.vertices, box.faces[:, ::-1], process=False)
    o = MM.build_object(inv, CFG)
    assert o.status == "ok" and "d3_mass_winding_flipped" in o.flags
    assert o.mass == pytest.approx(0.1 * 0.08 * 0.06 * CFG.density, rel=1e-6)
    # a small hole (one face removed) is closed by the voxel surface: the fill matches the exact COM
    # (thin walls such as a mug's come out ~3 mm off at 64 voxels: the surface layer adds mass)
    mug = ycb("006_mustard_bottle")
    holed = trimesh.Trimesh(mug.vertices, mug.faces[1:], process=False)
    o = MM.build_object(holed, CFG)
    assert "d3_mass_not_watertight" in o.flags and "d3_mass_voxel_fill" in o.flags
    assert np.linalg.norm(o.com - mug.center_mass) < 2e-3
    assert o.mass == pytest.approx(mug.volume * CFG.density, rel=0.15)
    o2 = MM.build_object(holed, dataclasses.replace(CFG, mass_fill="hull"))
    assert "d3_mass_convex_hull" in o2.flags
    np.testing.assert_allclose(o2.com, mug.convex_hull.center_mass, atol=1e-7)
    two = trimesh.util.concatenate([box, box.copy().apply_translation([0.2, 0, 0])])
    o3 = MM.build_object(two, CFG)
    assert "d3_mass_components_2" in o3.flags and abs(o3.com[0] - 0.1) < 0.3 / CFG.voxel_resolution  # one voxel
    flat = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], [[0, 1, 2], [1, 3, 2], [0, 2, 1], [1, 2, 3]],
                           process=False)
    assert MM.build_object(flat, CFG).status == "degenerate"


def test_candidates_match_trimesh_stable_poses(objects):
    """trimesh.poses.compute_stable_poses on the same hull and centre of mass (its per-triangle topple
    graph) finds the same resting faces: every trimesh pose lies in the coplanar group of one of our
    candidates and every candidate matches a trimesh pose, except candidates whose COM projection is
    within 0.2 mm of an edge (floating-point ties)."""
    import jax.numpy as jnp

    names = list(objects)
    objs = [objects[n] for n in names]
    hb = H.hull_batch([o.facet_normals for o in objs], [o.facet_offsets for o in objs], [o.com for o in objs],
                      CFG.pad_sizes["face"])
    res = H.candidates(hb, jnp.asarray(np.tile([0.0, 0.0, 1.0], (len(objs), 1)), jnp.float32), merge_deg=1.0)
    res = {k: np.asarray(v) for k, v in res.items()}
    total = 0
    for i, (n, o) in enumerate(zip(names, objs)):
        nf = len(o.facet_normals)
        cand = np.flatnonzero(res["candidate"][i, :nf])
        group = res["group"][i, :nf]
        hull = trimesh.Trimesh(o.hull_vertices, process=False).convex_hull
        tf, _ = trimesh.poses.compute_stable_poses(hull, center_mass=o.com)
        tn = np.array([-t[2, :3] for t in tf])  # outward normal of each stable face
        near = np.argmax(tn @ o.facet_normals.T, axis=1)  # the MJX facet of each trimesh pose
        assert np.all(np.einsum("ij,ij->i", tn, o.facet_normals[near]) > np.cos(np.radians(1.5))), n
        tm_groups = set(group[near])
        for j in cand:
            if group[j] not in tm_groups:
                assert res["margin"][i, j] < 2e-4, (n, j, res["margin"][i, j])
        for g in tm_groups:
            hit = [j for j in cand if group[j] == g]
            assert len(hit) == 1 or min(res["margin"][i, near[group[near] == g]]) < 2e-4, (n, g)
        total += len(cand)
    assert total > 200


def test_tilt_loss_gradient_matches_finite_differences(ycb):
    import jax
    import jax.numpy as jnp

    from jaxeval.physics.loss import make_tilt_problem, tilt_loss

    prob, v0 = make_tilt_problem(ycb("006_mustard_bottle"), n_steps=30, perturb_deg=5.0, cfg=CFG)
    vg = jax.jit(jax.value_and_grad(tilt_loss))  # one compile serves values and gradients
    loss, g = vg(v0, prob)
    assert np.isfinite(float(loss)) and float(loss) > 0
    assert bool(jnp.all(jnp.isfinite(g))) and float(jnp.linalg.norm(g)) > 0
    rng = np.random.default_rng(0)
    # The loss is a float32 simulation: its rounding noise (measured here from perturbations far
    # below any physical effect) limits a central difference to ~noise / eps, and contact makes the
    # loss curve at larger steps (eps = 1e-3 is already 50% off), so eps stays 1e-4 and the tolerance
    # is 5% plus 4x the measured noise term: a wrong gradient (sign, factor, missing term) still
    # fails while float32 noise cannot (the old fixed 5% failed once at 5.8%).
    eps = 1e-4
    base = float(loss)
    jitter = [float(vg(v0 + 1e-7 * rng.normal(size=v0.shape).astype(np.float32), prob)[0]) - base for _ in range(4)]
    noise = float(np.std(jitter + [0.0])) + 1e-9
    for _ in range(2):
        d = rng.normal(size=v0.shape).astype(np.float32)
        d /= np.linalg.norm(d)
        fd = (float(vg(v0 + eps * d, prob)[0]) - float(vg(v0 - eps * d, prob)[0])) / (2 * eps)
        an = float(jnp.sum(g * d))
        tol = 0.05 * abs(fd) + 4 * noise / eps
        assert abs(an - fd) <= tol, (an, fd, noise, tol)
        assert abs(fd) > 4 * noise / eps, (fd, noise)  # the check means something: signal above noise


@pytest.mark.slow
def test_tilt_loss_forward_and_reverse_agree(ycb):
    import jax
    import jax.numpy as jnp

    from jaxeval.physics.loss import make_tilt_problem, tilt_loss

    prob, v0 = make_tilt_problem(ycb("025_mug"), n_steps=20, cfg=CFG)
    g = jax.grad(tilt_loss)(v0, prob)
    gf = jax.jacfwd(tilt_loss)(v0, prob)
    np.testing.assert_allclose(np.asarray(gf), np.asarray(g), atol=1e-5 * float(jnp.max(jnp.abs(g))) + 1e-7)


def test_fast_leaves_equal_put_model(ycb):
    """The fast path (leaves read from the MjModel) equals mjx.put_model leaf by leaf."""
    for mesh in (ycb("006_mustard_bottle"), ycb("037_scissors"), trimesh.creation.box((0.1, 0.08, 0.06))):
        mj = MM.build_mjmodel(MM.mass_model(mesh, CFG), CFG)
        slow, _ = MM.canonical_leaves(mj, CFG)
        fast, _ = MM.fast_leaves(mj, CFG)
        assert len(slow) == len(fast)
        for a, b in zip(slow, fast):
            assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b, equal_nan=True)


def test_corner_points_drop_edge_and_face_points():
    """Points on hull edges and faces (what makes MJX's per-face qhull fail) are dropped, corners kept."""
    box = trimesh.creation.box((0.1, 0.08, 0.06))
    t = np.linspace(0.0, 1.0, 7)[1:-1, None]
    a, b = box.vertices[0], box.vertices[1]  # an edge
    on_edge = a + t * (b - a)
    on_face = np.array([[0.05, 0.0, 0.01], [0.05, 0.02, -0.01]])  # on the +x face
    inside = np.array([[0.0, 0.0, 0.0]])
    got = MM.corner_points(np.concatenate([box.vertices, on_edge, on_face, inside]))
    assert len(got) == 8
    assert sorted(map(tuple, np.round(got, 9))) == sorted(map(tuple, np.round(box.vertices, 9)))


def test_hull_fallback_keeps_mass_and_support(ycb, monkeypatch):
    """When MJX's hull processing fails (qhull on a zero-area face, seen on an aligned synthetic wedge),
    the object is rebuilt on its corner hull with MuJoCo's own mass properties, flagged; the collision
    hull's planes are the same (support function unchanged)."""
    mesh = ycb("003_cracker_box")
    ref = MM.build_object(mesh, CFG)
    real = MM.fast_leaves
    calls = []

    def failing_once(mj, cfg):
        calls.append(1)
        if len(calls) == 1:
            raise ValueError("MJX hull has zero-area faces (non-finite face normals)")
        return real(mj, cfg)

    monkeypatch.setattr(MM, "fast_leaves", failing_once)
    o = MM.build_object(mesh, CFG)
    assert len(calls) == 2 and o.status == "ok" and "d3_hull_cleaned" in o.flags
    assert o.mass == pytest.approx(ref.mass, rel=1e-9)
    np.testing.assert_allclose(o.com, ref.com, atol=1e-9)
    # same support in every reference facet direction (the hull without non-corner vertices)
    np.testing.assert_allclose(np.max(o.hull_vertices @ ref.facet_normals.T, axis=0), ref.facet_offsets, atol=1e-6)
    assert len(o.hull_vertices) <= len(ref.hull_vertices)
    monkeypatch.setattr(MM, "fast_leaves", lambda mj, cfg: (_ for _ in ()).throw(ValueError("always")))
    bad = MM.build_object(mesh, CFG)
    assert bad.status == "mjx_failed" and "always" in bad.reason
