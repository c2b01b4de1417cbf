"""Franka Emika Panda hand from its published dimensions: collision boxes, an exact box-triangle
collision kernel (pure JAX) and the MuJoCo model of the close-lift-shake test.

Hand frame (the TCP frame of a grasp, ``raycast.grasp_frames``): origin at the TCP, midway between
the fingertip pads; x = closing axis (finger 1 sits at -x and closes along +x); z = approach (palm to
fingertips); y = z x x. Published figures used: maximum opening 80 mm, palm (flange) to fingertip
contact 104.1 mm, hand body 58.4 mm tall from the flange to the finger base, about 205 mm wide and
63 mm deep, fingers about 54 mm long and 20 mm wide. The fingers are boxes (12 mm thick, 20 mm wide,
53.7 mm long, reaching 8 mm beyond the TCP), the hand body one box. The model is an approximation
of the real (rounded) hand, documented in docs/grasp.md.

``boxes_collide`` is the exact separating-axis test (13 axes: 3 box faces, the triangle normal, 9
edge-edge crosses) of oriented boxes against a padded triangle soup, tiled over faces; like
python-fcl (the reference in tests/test_grasp.py) it tests the surfaces, so a box wholly inside a
closed mesh without touching a triangle does not count as a collision.
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

MAX_OPENING = 0.080  # m, between the finger pads
PALM_TO_CONTACT = 0.1041  # m, flange to the fingertip contact (TCP)
PALM_HEIGHT = 0.0584  # m, flange to finger base
PALM_HALF = (0.1025, 0.0315, PALM_HEIGHT / 2)  # m, half extents x (closing axis), y, z
FINGER_HALF = (0.006, 0.010, None)  # thickness/2 (x), width/2 (y); length below
FINGER_TIP_BEYOND_TCP = 0.008  # m


@dataclasses.dataclass(frozen=True)
class HandGeometry:
    """Half extents [3] and centres [3] (hand frame) of the palm and the two fingers at an opening."""

    opening: float = MAX_OPENING

    @property
    def finger_z(self) -> tuple[float, float]:
        z0 = -PALM_TO_CONTACT + PALM_HEIGHT
        return z0, FINGER_TIP_BEYOND_TCP

    @property
    def finger_half(self) -> np.ndarray:
        z0, z1 = self.finger_z
        return np.array([FINGER_HALF[0], FINGER_HALF[1], (z1 - z0) / 2])

    def boxes(self) -> tuple[np.ndarray, np.ndarray]:
        """(centres [3, 3], half extents [3, 3]) of palm, finger 1 (-x), finger 2 (+x); hand frame, metres."""
        z0, z1 = self.finger_z
        fz = 0.5 * (z0 + z1)
        fx = self.opening / 2 + FINGER_HALF[0]
        palm_c = np.array([0.0, 0.0, -PALM_TO_CONTACT + PALM_HEIGHT / 2])
        c = np.stack([palm_c, [-fx, 0.0, fz], [fx, 0.0, fz]])
        h = np.stack([np.array(PALM_HALF), self.finger_half, self.finger_half])
        return c, h


BOX_NAMES = ("palm", "finger1", "finger2")


def _sat_sep(w, h):
    """Separating-axis test of boxes against triangles in each box's frame.
    w: [..., 3, 3] triangle corners in box coordinates; h: [..., 3] half extents -> overlap bool [...]."""
    sep = jnp.zeros(w.shape[:-2], bool)
    # box face axes: the triangle's AABB against the box
    sep |= jnp.any((jnp.min(w, -2) > h) | (jnp.max(w, -2) < -h), -1)
    e = jnp.stack([w[..., 1, :] - w[..., 0, :], w[..., 2, :] - w[..., 1, :], w[..., 0, :] - w[..., 2, :]], -2)
    nrm = jnp.cross(e[..., 0, :], e[..., 1, :])

    def axis_sep(a):  # a [..., 3]
        p = jnp.einsum("...k,...vk->...v", a, w)
        r = jnp.sum(jnp.abs(a) * h, -1)
        return (jnp.min(p, -1) > r) | (jnp.max(p, -1) < -r)

    sep |= axis_sep(nrm)
    eye = jnp.eye(3, dtype=w.dtype)
    for i in range(3):
        for j in range(3):
            a = jnp.cross(jnp.broadcast_to(eye[i], e[..., j, :].shape), e[..., j, :])
            sep |= axis_sep(a)
    return ~sep


@functools.partial(jax.jit, static_argnames=("tile",))
def boxes_collide(R, t, box_c, box_h, tris, face_mask, tile: int = 512):
    """Hand poses R [P, 3, 3], t [P, 3] (hand -> mesh frame), boxes box_c, box_h [K, 3] (hand frame),
    tris [F, 3, 3] metres, face_mask [F] -> collides [P, K] bool (box k of pose p touches a triangle)."""
    f = tris.shape[0]
    n_t = -(-f // tile)
    pad = n_t * tile - f
    if pad:
        tris = jnp.concatenate([tris, jnp.broadcast_to(tris[:1], (pad, 3, 3))], 0)
        face_mask = jnp.concatenate([face_mask, jnp.zeros((pad,), bool)], 0)
    tt = tris.reshape(n_t, tile, 3, 3)
    mm = face_mask.reshape(n_t, tile)
    # box k of pose p: centre t + R c_k, axes R (columns)
    centre = t[:, None, :] + jnp.einsum("pij,kj->pki", R, box_c)  # [P, K, 3]

    def body(acc, x):
        tri, m = x
        d = tri[None, None] - centre[:, :, None, None, :]  # [P, K, T, 3, 3]
        w = jnp.einsum("pji,pktvj->pktvi", R, d)  # into box coordinates
        hit = _sat_sep(w, box_h[None, :, None, :]) & m[None, None, :]
        return acc | jnp.any(hit, -1), None

    acc, _ = jax.lax.scan(body, jnp.zeros(centre.shape[:2], bool), (tt, mm))
    return acc


# ----------------------------------------------------------------------------------------------
# MuJoCo model of the shake test (host side: builds an MjModel; shake.py batches it in MJX)

@dataclasses.dataclass(frozen=True)
class ShakeConfig:
    """Constants of the close-lift-shake test (hashable: part of jit static arguments)."""

    timestep: float = 0.002  # s
    close_time: float = 0.4  # s, fingers close (gravity off: the object floats in the open hand)
    lift_time: float = 0.4  # s, gravity on, hand lifts against it along -approach
    lift_speed: float = 0.1  # m/s
    shake_time: float = 2.0  # s, translate along the approach and rotate, reversing every half period
    shake_half_period: float = 0.5  # s
    shake_speed: float = 0.2  # m/s along the approach
    shake_ang_speed: float = 1.5  # rad/s about the hand's y axis
    grip_force: float = 70.0  # N per finger (Panda continuous force)
    finger_kp: float = 10000.0  # N/m position servo gain (saturates at grip_force beyond 7 mm)
    finger_damping: float = 40.0  # N s/m
    finger_mass: float = 0.05  # kg
    friction: tuple[float, float, float] = (1.0, 0.005, 0.0001)
    condim: int = 3
    density: float = 1000.0  # kg/m^3
    maxhullvert: int = 32  # per convex piece (MJX box-mesh cost grows with it)
    max_pieces: int = 4  # convex pieces per object (padded with 0.5 mm dummies inside piece 0)
    iterations: int = 4
    ls_iterations: int = 8
    min_gap: float = 0.001  # m: a finger gap at or below this at the end = nothing held
    width_tol: float = 0.005  # m: libfranka grasp() epsilon; |closed width - planned width| above fails (None: off)

    @property
    def n_close(self) -> int:
        return int(round(self.close_time / self.timestep))

    @property
    def n_lift(self) -> int:
        return int(round(self.lift_time / self.timestep))

    @property
    def n_shake(self) -> int:
        return int(round(self.shake_time / self.timestep))

    @property
    def n_steps(self) -> int:
        return self.n_close + self.n_lift + self.n_shake


def hand_trajectory(cfg: ShakeConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The hand's mocap trajectory shared by every grasp: per step (pos [T, 3], quat wxyz [T, 4],
    gravity_on [T] bool). World = hand frame at t = 0 with gravity along +z (the approach points down,
    the hand lifts along -z). Shake: velocity -/+ shake_speed along z and angular velocity
    +/- shake_ang_speed about y, reversing every ``shake_half_period``; rotation about the TCP."""
    dt = cfg.timestep
    T = cfg.n_steps
    pos = np.zeros((T, 3))
    ang = np.zeros(T)
    z, a = 0.0, 0.0
    for k in range(T):
        tk = (k + 1) * dt
        if k >= cfg.n_close and k < cfg.n_close + cfg.n_lift:
            z -= cfg.lift_speed * dt
        elif k >= cfg.n_close + cfg.n_lift:
            ts = tk - (cfg.n_close + cfg.n_lift) * dt
            sgn = 1.0 if int(np.floor((ts - 1e-9) / cfg.shake_half_period)) % 2 == 0 else -1.0
            z -= sgn * cfg.shake_speed * dt
            a += sgn * cfg.shake_ang_speed * dt
        pos[k] = (0.0, 0.0, z)
        ang[k] = a
    quat = np.stack([np.cos(ang / 2), np.zeros(T), np.sin(ang / 2), np.zeros(T)], -1)
    grav = np.arange(T) >= cfg.n_close
    return pos, quat, grav


def build_shake_mjmodel(pieces, mass: float, com: np.ndarray, inertia: np.ndarray, cfg: ShakeConfig):
    """MuJoCo model: mocap hand (palm box + two position-controlled prismatic finger boxes, open at
    ``MAX_OPENING``) with the hand frame = world at t = 0, and one free object body whose pieces are
    given in the OBJECT frame (the caller places it in the hand frame through the free joint's
    qpos). ``pieces``: list of exactly ``cfg.max_pieces`` (vertices [n, 3], faces [m, 3]) convex meshes
    in the object frame; mass kg, com [3], inertia [3, 3] about the com (object frame)."""
    import mujoco

    spec = mujoco.MjSpec()
    spec.option.timestep = cfg.timestep
    spec.option.solver = mujoco.mjtSolver.mjSOL_NEWTON
    spec.option.iterations = cfg.iterations
    spec.option.ls_iterations = cfg.ls_iterations
    spec.option.gravity = [0.0, 0.0, 9.81]  # approach (+z) points down
    geo = HandGeometry(MAX_OPENING)
    c, h = geo.boxes()
    hand = spec.worldbody.add_body()
    hand.name = "hand"
    hand.mocap = True
    palm = hand.add_geom()
    palm.type = mujoco.mjtGeom.mjGEOM_BOX
    palm.size = list(h[0])
    palm.pos = list(c[0])
    for g in (palm,):
        g.contype, g.conaffinity = 1, 2
        g.friction = list(cfg.friction)
        g.condim = cfg.condim
    for k, sign in ((1, 1.0), (2, -1.0)):
        fb = hand.add_body()
        fb.name = f"finger{k}"
        fb.pos = list(c[k])
        fb.explicitinertial = True
        fb.mass = cfg.finger_mass
        fb.inertia = [1e-5, 1e-5, 1e-5]
        j = fb.add_joint()
        j.name = f"slide{k}"
        j.type = mujoco.mjtJoint.mjJNT_SLIDE
        j.axis = [sign, 0.0, 0.0]  # closing direction
        j.range = [0.0, MAX_OPENING / 2]
        j.limited = mujoco.mjtLimited.mjLIMITED_TRUE
        j.damping = cfg.finger_damping
        g = fb.add_geom()
        g.type = mujoco.mjtGeom.mjGEOM_BOX
        g.size = list(h[k])
        g.contype, g.conaffinity = 1, 2
        g.friction = list(cfg.friction)
        g.condim = cfg.condim
        a = spec.add_actuator()
        a.name = f"act{k}"
        a.target = f"slide{k}"
        a.trntype = mujoco.mjtTrn.mjTRN_JOINT
        a.set_to_position(kp=cfg.finger_kp)
        a.ctrlrange = [0.0, MAX_OPENING / 2]
        a.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        a.forcerange = [-cfg.grip_force, cfg.grip_force]
        a.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
    body = spec.worldbody.add_body()
    body.name = "obj"
    body.add_freejoint()
    body.explicitinertial = True
    body.mass = float(mass)
    body.ipos = [float(x) for x in com]
    I = np.asarray(inertia, np.float64)  # noqa: E741
    body.fullinertia = [I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]]
    for i, (v, f) in enumerate(pieces):
        me = spec.add_mesh()
        me.name = f"piece{i}"
        me.uservert = np.asarray(v, np.float64).ravel()
        me.userface = np.asarray(f, np.int32).ravel()
        me.maxhullvert = int(cfg.maxhullvert)
        me.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_CONVEX
        g = body.add_geom()
        g.type = mujoco.mjtGeom.mjGEOM_MESH
        g.meshname = f"piece{i}"
        g.contype, g.conaffinity = 2, 1
        g.friction = list(cfg.friction)
        g.condim = cfg.condim
        g.mass = 0.0
    return spec.compile()
