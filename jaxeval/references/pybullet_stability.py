"""Independent PyBullet + numpy/scipy implementation of the D3 protocol (PROTOCOL.md 5), test-only.

Same protocol, same inputs (collision hull vertices as MuJoCo/MJX use them, centre of mass and inertia
from trimesh's float64 mass properties), different code and engine: candidates from scipy's
``ConvexHull`` with coplanar triangles grouped transitively and a 2D point-in-polygon test; rollouts
in PyBullet (Bullet's own convex-hull collision, 240 Hz by default)."""
from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull


def ref_candidates(hull_v: np.ndarray, com: np.ndarray, merge_deg: float = 1.0) -> list[dict]:
    """Candidate resting facets: [{"up": [3] (object frame), "margin": m, "height": m}] (float64)."""
    ch = ConvexHull(hull_v)
    n = ch.equations[:, :3]
    cos = np.cos(np.radians(merge_deg))
    parent = list(range(len(n)))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i in range(len(n)):
        for j in range(i + 1, len(n)):
            if n[i] @ n[j] > cos:
                parent[find(i)] = find(j)
    groups: dict[int, list[int]] = {}
    for i in range(len(n)):
        groups.setdefault(find(i), []).append(i)
    out = []
    for tris in groups.values():
        pts = hull_v[np.unique(ch.simplices[tris])]
        area = np.array([np.linalg.norm(np.cross(*(hull_v[ch.simplices[t][1:]] - hull_v[ch.simplices[t][0]])))
                         for t in tris])
        normal = (n[tris] * area[:, None]).sum(0)
        normal /= np.linalg.norm(normal)
        d = np.max(hull_v @ normal)
        h = d - com @ normal
        a = np.cross(normal, [1.0, 0, 0] if abs(normal[0]) < 0.9 else [0, 1.0, 0])
        a /= np.linalg.norm(a)
        b = np.cross(normal, a)
        p2 = np.stack([pts @ a, pts @ b], 1)
        c2 = np.array([com @ a, com @ b])
        try:
            eq = ConvexHull(p2).equations
        except Exception:  # a sliver (fewer than 3 non-collinear points) cannot carry the object
            continue
        margin = -np.max(eq[:, :2] @ c2 + eq[:, 2])
        if margin >= 0:
            out.append({"up": -normal, "margin": float(margin), "height": float(h)})
    return out


def axis_angle(axis, ang):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(ang) * K + (1 - np.cos(ang)) * K @ K


def to_z(u):
    """A rotation taking unit u to +z."""
    u = np.asarray(u, float) / np.linalg.norm(u)
    v = np.cross(u, [0, 0, 1.0])
    s, c = np.linalg.norm(v), u[2]
    if s < 1e-12:
        return np.eye(3) if c > 0 else axis_angle([1.0, 0, 0], np.pi)
    return axis_angle(v / s, np.arctan2(s, c))


class Bullet:
    """One PyBullet DIRECT client with a ground plane; one object body at a time."""

    def __init__(self, friction: float = 0.8, dt: float = 1.0 / 240.0):
        import pybullet as p

        self.p = p
        self.cid = p.connect(p.DIRECT)
        self.dt = dt
        self.friction = friction
        p.setGravity(0, 0, -9.81, physicsClientId=self.cid)
        p.setTimeStep(dt, physicsClientId=self.cid)
        plane = p.createMultiBody(0, p.createCollisionShape(p.GEOM_PLANE, physicsClientId=self.cid),
                                  physicsClientId=self.cid)
        p.changeDynamics(plane, -1, lateralFriction=friction, physicsClientId=self.cid)
        self.body = None

    def close(self):
        self.p.disconnect(self.cid)

    def load(self, hull_v, mass, com, inertia):
        p = self.p
        if self.body is not None:
            p.removeBody(self.body, physicsClientId=self.cid)
        w, Rp = np.linalg.eigh(inertia)
        if np.linalg.det(Rp) < 0:
            Rp[:, 0] *= -1
        self.Rp, self.vloc = Rp, (hull_v - com) @ Rp  # body frame = principal frame at the COM
        col = p.createCollisionShape(p.GEOM_MESH, vertices=self.vloc.tolist(), physicsClientId=self.cid)
        self.body = p.createMultiBody(mass, col, physicsClientId=self.cid)
        p.changeDynamics(self.body, -1, lateralFriction=self.friction, localInertiaDiagonal=w.tolist(),
                         physicsClientId=self.cid)

    def roll(self, R_obj, duration: float):
        """Object-to-world rotation at the start; lowest point on the plane; zero velocity ->
        (final object-to-world rotation, linear speed, angular speed)."""
        p = self.p
        Rl = R_obj @ self.Rp
        v = self.vloc @ Rl.T
        w, x, y, z = _quat(Rl)
        p.resetBasePositionAndOrientation(self.body, [0, 0, -v[:, 2].min()], [x, y, z, w], physicsClientId=self.cid)
        p.resetBaseVelocity(self.body, [0, 0, 0], [0, 0, 0], physicsClientId=self.cid)
        for _ in range(int(round(duration / self.dt))):
            p.stepSimulation(physicsClientId=self.cid)
        _, orn = p.getBasePositionAndOrientation(self.body, physicsClientId=self.cid)
        lv, av = p.getBaseVelocity(self.body, physicsClientId=self.cid)
        Rl = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
        return Rl @ self.Rp.T, float(np.linalg.norm(lv)), float(np.linalg.norm(av))


def _quat(R):
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return w, x, y, z


def ref_d3(sim: Bullet, hull_v, mass, com, inertia, up_obj, thresholds=(5.0, 20.0), perturb_deg=5.0,
           n_perturb=8, duration=2.0, return_tol_deg=2.0, rest_lin=0.02, rest_ang=0.3, merge_deg=1.0) -> dict:
    """The protocol end to end for one object: {"candidates": [...with "tilt_deg", "returns"],
    "pass": {threshold: bool}}."""
    up_obj = np.asarray(up_obj, float) / np.linalg.norm(up_obj)
    cands = ref_candidates(hull_v, com, merge_deg)
    sim.load(hull_v, mass, com, inertia)
    tmax = max(thresholds)
    for c in cands:
        c["tilt_deg"] = float(np.degrees(np.arccos(np.clip(c["up"] @ up_obj, -1, 1))))
        c["returns"] = None
        if c["tilt_deg"] > tmax:
            continue
        Rc = to_z(c["up"])
        n_ret = 0
        for k in range(n_perturb):
            a = 2 * np.pi * k / n_perturb
            R0 = axis_angle([np.cos(a), np.sin(a), 0.0], np.radians(perturb_deg)) @ Rc
            R, lv, av = sim.roll(R0, duration)
            tilt = np.degrees(np.arccos(np.clip(R[2] @ c["up"], -1, 1)))
            n_ret += int(tilt < return_tol_deg and lv < rest_lin and av < rest_ang)
        c["returns"] = n_ret
    passed = {t: any(c["returns"] for c in cands if c["tilt_deg"] <= t) for t in thresholds}
    return {"candidates": cands, "pass": passed}
