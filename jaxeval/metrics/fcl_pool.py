"""FCL queries of placed triangle meshes (collide, distance) in worker processes.

python-fcl holds the GIL while it builds a BVH and while it queries one, so a thread pool runs the
FCL part of D2 serially (measured 1.0x). This pool runs it in ``processes`` spawned workers. Each
worker keeps the BVHs it has built, keyed by mesh content, until the host tells it to drop them; the
host mirrors what every worker holds and routes each connected group of tasks (tasks that share a
mesh) to the worker where its BVHs are cheapest to have, so a mesh's BVH is built once per run, not
once per pair. Host side only: no JAX here, nothing about D2's verdict logic.

    pool = FclPool(4)
    out = pool.run([FclTask("collide", a, Ta, b, Tb), ...])   # bool | float | FclError per task

``a``/``b``: ``MeshRef(key, vertices [V, 3] float64 metres, faces [F, 3] int)``; ``Ta``/``Tb``:
poses [4, 4] (object to scene frame). Results come back in task order.
"""
from __future__ import annotations

import atexit
import collections
import dataclasses
import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

import numpy as np


@dataclasses.dataclass(frozen=True)
class MeshRef:
    key: str  # content hash (mesh_key)
    vertices: np.ndarray  # [V, 3] float64, object frame
    faces: np.ndarray  # [F, 3] int


@dataclasses.dataclass(frozen=True)
class FclTask:
    op: str  # "collide" -> bool (surfaces intersect) | "distance" -> float metres (0 if intersecting)
    a: MeshRef
    pose_a: np.ndarray  # [4, 4]
    b: MeshRef
    pose_b: np.ndarray  # [4, 4]


@dataclasses.dataclass(frozen=True)
class FclError:
    """A task FCL could not run (the message of the exception raised in the worker)."""

    message: str


def mesh_key(vertices: np.ndarray, faces: np.ndarray) -> str:
    """Content hash routing a mesh to the worker that holds its BVH (``jaxeval.keys.arrays_digest``)."""
    from ..keys import arrays_digest

    return arrays_digest(vertices, faces)


# ----------------------------------------------------------------------------- one query (any process)


def bvh_model(vertices: np.ndarray, faces: np.ndarray):
    """An FCL BVH of a triangle mesh; ValueError for input FCL would read out of bounds."""
    import fcl

    v, f = np.asarray(vertices), np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or not len(f):
        raise ValueError(f"need vertices [V, 3] and faces [F > 0, 3], got {v.shape} and {f.shape}")
    if not np.isfinite(v).all():
        raise ValueError("non-finite vertices")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"face indices outside [0, {len(v)})")
    m = fcl.BVHModel()
    m.beginModel(len(vertices), len(faces))
    m.addSubModel(np.ascontiguousarray(vertices, np.float64), np.ascontiguousarray(faces, np.int32))
    m.endModel()
    return m


def query(op: str, model_a, pose_a: np.ndarray, model_b, pose_b: np.ndarray):
    """FCL collide (bool) or distance (float >= 0) of two BVH models at their poses."""
    import fcl

    ta = fcl.Transform(np.asarray(pose_a, np.float64)[:3, :3], np.asarray(pose_a, np.float64)[:3, 3])
    tb = fcl.Transform(np.asarray(pose_b, np.float64)[:3, :3], np.asarray(pose_b, np.float64)[:3, 3])
    oa, ob = fcl.CollisionObject(model_a, ta), fcl.CollisionObject(model_b, tb)
    if op == "collide":
        req = fcl.CollisionRequest(num_max_contacts=1, enable_contact=False)
        return fcl.collide(oa, ob, req, fcl.CollisionResult()) > 0
    if op == "distance":
        return max(0.0, float(fcl.distance(oa, ob, fcl.DistanceRequest(), fcl.DistanceResult())))
    raise ValueError(f"unknown FCL op {op!r}")


# ----------------------------------------------------------------------------- worker side

_HELD: dict[str, object] = {}  # this worker's BVHs by mesh key


def _work(drop: list[str], meshes: dict[str, tuple[np.ndarray, np.ndarray]], tasks: list[tuple]) -> list:
    for k in drop:
        _HELD.pop(k, None)
    out: list = []
    for k, (v, f) in meshes.items():
        try:
            _HELD[k] = bvh_model(v, f)
        except Exception as exc:  # reported per task below
            _HELD[k] = FclError(f"BVH build failed: {type(exc).__name__}: {exc}")
    for op, ka, pa, kb, pb in tasks:
        ma, mb = _HELD.get(ka), _HELD.get(kb)
        bad = next((m for m in (ma, mb) if m is None or isinstance(m, FclError)), False)
        if bad is not False:
            out.append(bad if bad is not None else FclError("BVH missing in worker"))
            continue
        try:
            out.append(query(op, ma, pa, mb, pb))
        except Exception as exc:
            out.append(FclError(f"{type(exc).__name__}: {exc}"))
    return out


def _ping() -> bool:
    import fcl  # noqa: F401  (import once at start-up, not in the first timed call)

    return True


# ----------------------------------------------------------------------------- host side


class FclPool:
    """``processes`` single-process executors (spawned: safe beside JAX's threads), each with a
    host-side mirror of the BVHs it holds (at most ``max_faces`` faces per worker, LRU)."""

    def __init__(self, processes: int, max_faces: int = 4_000_000):
        if processes < 1:
            raise ValueError("FclPool needs processes >= 1")
        ctx = mp.get_context("spawn")
        self.processes, self.max_faces = processes, max_faces
        self._ex = [ProcessPoolExecutor(1, mp_context=ctx) for _ in range(processes)]
        self._held = [collections.OrderedDict() for _ in range(processes)]  # key -> faces
        for f in [ex.submit(_ping) for ex in self._ex]:
            f.result()
        self.builds = 0  # BVH builds sent to workers (a mesh built on two workers counts twice)

    def clear(self) -> None:
        """Forget every worker's BVHs (e.g. to time a cold pass)."""
        for w, held in enumerate(self._held):
            if held:
                self._ex[w].submit(_work, list(held), {}, []).result()
                held.clear()

    def close(self) -> None:
        for ex in self._ex:
            ex.shutdown(wait=True, cancel_futures=True)
        self._ex = []

    def run(self, tasks: list[FclTask]) -> list:
        if not tasks:
            return []
        meshes: dict[str, MeshRef] = {}
        for t in tasks:
            meshes.setdefault(t.a.key, t.a)
            meshes.setdefault(t.b.key, t.b)
        # connected groups of tasks (tasks sharing a mesh go to one worker)
        parent = {k: k for k in meshes}

        def find(k):
            while parent[k] != k:
                parent[k] = parent[parent[k]]
                k = parent[k]
            return k

        for t in tasks:
            ra, rb = find(t.a.key), find(t.b.key)
            if ra != rb:
                parent[ra] = rb
        groups: dict[str, list[int]] = collections.defaultdict(list)
        for n, t in enumerate(tasks):
            groups[find(t.a.key)].append(n)
        faces = {k: len(m.faces) for k, m in meshes.items()}
        group_keys = {g: sorted({k for n in ns for k in (tasks[n].a.key, tasks[n].b.key)}) for g, ns in groups.items()}
        load = [0.0] * self.processes
        plan: list[list[int]] = [[] for _ in range(self.processes)]
        order = sorted(groups, key=lambda g: -sum(faces[k] for k in group_keys[g]))
        for g in order:
            ks = group_keys[g]
            # cost of this group on worker w: BVHs it lacks (build ~ faces) + queries
            cost = [sum(faces[k] for k in ks if k not in self._held[w]) + 1000.0 * len(groups[g])
                    for w in range(self.processes)]
            w = min(range(self.processes), key=lambda w: (load[w] + cost[w], cost[w], w))
            load[w] += cost[w]
            plan[w].extend(groups[g])
        futures = []
        for w, ns in enumerate(plan):
            if not ns:
                continue
            held = self._held[w]
            need = sorted({k for n in ns for k in (tasks[n].a.key, tasks[n].b.key)})
            send = {k: (meshes[k].vertices, meshes[k].faces) for k in need if k not in held}
            for k in need:
                held[k] = faces[k]
                held.move_to_end(k)
            self.builds += len(send)
            drop = []
            while sum(held.values()) > self.max_faces and len(held) > len(need):
                k, _ = next(iter(held.items()))
                if k in need:  # needed now: keep (move behind), evict the next oldest
                    held.move_to_end(k)
                    continue
                held.popitem(last=False)
                drop.append(k)
            payload = [(tasks[n].op, tasks[n].a.key, tasks[n].pose_a, tasks[n].b.key, tasks[n].pose_b) for n in ns]
            futures.append((w, ns, self._ex[w].submit(_work, drop, send, payload)))
        out: list = [None] * len(tasks)
        for w, ns, fut in futures:
            try:
                res = fut.result()
            except BrokenProcessPool as exc:  # the worker died (e.g. inside FCL): its tasks fail, it restarts
                res = [FclError(f"FCL worker died: {exc}")] * len(ns)
                self._ex[w] = ProcessPoolExecutor(1, mp_context=mp.get_context("spawn"))
                self._held[w].clear()
            for n, r in zip(ns, res):
                out[n] = r
        return out


_POOLS: dict[int, FclPool] = {}


def get_pool(processes: int) -> FclPool:
    """The process-wide pool of this size (started on first use, shut down at exit)."""
    pool = _POOLS.get(processes)
    if pool is None:
        pool = _POOLS[processes] = FclPool(processes)
    return pool


@atexit.register
def close_pools() -> None:
    """Shut every process-wide pool down (also run at exit)."""
    for p in _POOLS.values():
        p.close()
    _POOLS.clear()
