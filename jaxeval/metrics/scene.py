"""Scene-level accuracy (PROTOCOL.md 8): whole-scene Chamfer and relative object position errors.

Inputs per (model, scene): every object's ground truth at its ground-truth pose and the model's
reconstruction at the model's own object-to-camera pose (``ObjectResult.model_pose_cam``, read
from ``rec.metadata["pose_cam"]``; see ``jaxeval.datasets.scene_recon`` for the folder layouts).
Object-level models (no model poses) get ``scene_status = no_model_poses`` and no numbers.

Whole-scene Chamfer (``scene_*`` columns, table ``scene_level``): the scene's ground-truth meshes at
their poses are concatenated into one mesh, so are the reconstructions at the model's poses; each
union gets ``n_points`` area-uniform samples (10,000 by the protocol); the reconstruction union is
aligned to the ground-truth union *as a whole* by the D1 procedure of PROTOCOL.md 3 (PCA scale from
the union's vertices, super-Fibonacci starts: 512 in the paper profile, the run's ``align`` schedule
otherwise, ICP, lowest RMSE), then the Chamfer family of PROTOCOL.md 2 (``scene_cd`` etc.).

Relative object position error (table ``scene_pairs``, one row per object pair and model), every
distance in metres and in the camera frame, the reconstruction at the model's relative poses with the
model's own scale (``pair_scale: model``) or with the whole-scene alignment's scale
(``pair_scale: scene``):

- ``cd`` (the paper's): cd(i, j) = the Chamfer distance (acc + comp) / 2 of PROTOCOL.md 2 between the
  surface samples of object i and object j; error ``rel_cd_err = |cd_rec(i, j) - cd_gt(i, j)|``;
- ``centroid``: distance between the two objects' area-weighted surface centroids (exact, from the
  meshes); ``rel_centroid_err = |d_rec(i, j) - d_gt(i, j)|``;
- ``disp``: the relative displacement vector c_j - c_i (camera frame); ``rel_disp_err`` = norm of its
  difference between reconstruction and ground truth (not rotation-invariant: it assumes the model's
  camera is the true camera, which holds for poses given in the frame's camera);
- ``rot``: relative rotation. The model's estimate of ground-truth object i's pose is
  ``model_pose_cam_i @ inv(S_i)`` with S_i the D1 similarity (reconstruction frame -> ground-truth
  object frame, its scale removed); ``rel_rot_err_deg`` = geodesic angle between
  ``R_i^-1 R_j`` of the model and of the ground truth. Symmetric objects make it ambiguous (as D1).

A pair with a failed object gets ``pair_status`` and NaN errors (never dropped). Host entry points
(``whole_scene_chamfer``, ``pair_errors``) take plain arrays and meshes; the device work is the D1
kernels (``metrics.accuracy``) and the Chamfer kernel (``geometry.chamfer``).
"""
from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any, ClassVar

import jax
import numpy as np
import trimesh

from ..config import field
from ..plugin import RunContext, SceneResult, Tables
from . import accuracy

SCENE_KEYS = ("model", "dataset", "scene_id")
PAIR_KEYS = ("model", "dataset", "scene_id", "index_a", "index_b")
VARIANTS = ("cd", "centroid", "disp", "rot")


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Config group ``scene`` (conf/scene/default.yaml)."""

    enabled: bool = field(True, doc="compute scene-level metrics (models that supply poses only)")
    n_points: int | None = field(None, ge=16, doc="samples per scene union (null: the run's n_points; protocol 10,000)")
    n_starts: int | None = field(None, ge=1, doc="whole-scene ICP starts (null: the run's align.n_starts; protocol 512)")
    pair_scale: str = field("model", choices=("model", "scene"),
                            doc="relative errors at the model's own scale, or after the whole-scene alignment's scale")
    pair_points: int = field(10_000, ge=0, doc="samples per object for cd(i, j) (0: reuse each object's D1 samples)")
    pair_sampling: str = field("qmc", choices=("qmc", "random"),
                               doc="cd(i, j) samples: low-variance area-uniform (qmc) or i.i.d. (random)")
    threshold_mm: float = field(10.0, gt=0, unit="mm", doc="summary: share of pairs with rel_cd_err below this")


def _seed(seed: int, *parts: Any) -> int:
    import zlib

    return zlib.crc32("|".join([str(seed), *map(str, parts)]).encode())


def _placed(mesh: trimesh.Trimesh, T: np.ndarray) -> trimesh.Trimesh:
    v = np.asarray(mesh.vertices, np.float64) @ T[:3, :3].T + T[:3, 3]
    return trimesh.Trimesh(v, np.asarray(mesh.faces, np.int64), process=False)


def union(meshes: Sequence[trimesh.Trimesh], poses: Sequence[np.ndarray]) -> trimesh.Trimesh:
    """One mesh of every ``mesh`` at its 4x4 ``pose`` (own frame -> camera, metres)."""
    parts = [_placed(m, np.asarray(T, np.float64)) for m, T in zip(meshes, poses)]
    v = np.concatenate([p.vertices for p in parts])
    offs = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
    f = np.concatenate([p.faces + o for p, o in zip(parts, offs)])
    return trimesh.Trimesh(v, f, process=False)


def surface_centroid(mesh: trimesh.Trimesh, T: np.ndarray | None = None) -> np.ndarray:
    """Area-weighted centroid [3] of a mesh's surface (at 4x4 pose ``T``), metres, float64."""
    v = np.asarray(mesh.vertices, np.float64)
    if T is not None:
        v = v @ np.asarray(T)[:3, :3].T + np.asarray(T)[:3, 3]
    tri = v[np.asarray(mesh.faces)]
    a = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    return (tri.mean(axis=1) * a[:, None]).sum(0) / max(a.sum(), 1e-300)


def whole_scene_chamfer(gt: trimesh.Trimesh, rec: trimesh.Trimesh, d1: accuracy.D1Config, seed: int = 0,
                        return_samples: bool = False) -> dict:
    """D1 on two scene unions (camera frame, metres): sample ``d1.n_points`` points on each, PCA scale,
    ICP from ``d1.align.n_starts`` starts, Chamfer family. Returns ``scene_*`` fields (and, with
    ``return_samples``, ``_gt_points`` [n, 3], ``_rec_points`` [n, 3] and ``_similarity`` [4, 4])."""
    got = accuracy.sample_meshes([gt, rec], [_seed(seed, "gt"), _seed(seed, "rec")], d1)
    pts, nrm, ok, sig = (np.stack([g[f] for g in got]) for f in range(4))
    out = accuracy.score(pts[1:2], nrm[1:2], ok[1:2], sig[1:2], pts[0:1], nrm[0:1], ok[0:1], sig[0:1], cfg=d1,
                         mesh=None)
    cols = accuracy.columns(out, 0, d1)
    row = {"scene_" + k: v for k, v in cols.items() if k not in ("align_R", "align_t", "d1_pass")}
    S = np.eye(4)
    S[:3, :3] = cols["align_scale"] * np.asarray(cols["align_R"]).reshape(3, 3)
    S[:3, 3] = cols["align_t"]
    row["scene_sample_ok"] = bool(out["sample_ok"][0])
    if return_samples:
        row.update(_gt_points=pts[0], _rec_points=pts[1], _similarity=S)
    else:
        row["_similarity"] = S
    return row


def qmc_surface_samples(mesh: trimesh.Trimesh, n: int, seed: int = 0) -> np.ndarray:
    """``n`` area-uniform surface points [n, 3] of low variance (host, float64): faces by systematic
    sampling of the area CDF (one random offset, n evenly spaced quantiles), barycentric coordinates
    from the randomly shifted R2 sequence (Roberts' plastic-number lattice) folded at u + v > 1. Every
    point is marginally uniform by area, as ``trimesh.sample.sample_surface``; the estimate of a mean
    distance over the surface has far less spread than with i.i.d. points (cd(i, j) between objects
    tens of cm apart reproduces to a spread of 0.06 mm instead of 0.13 mm at n = 10,000 for a mug and a mustard bottle 12 cm
    apart: 12 seeds each, real YCB meshes)."""
    rng = np.random.default_rng(seed)
    v = np.asarray(mesh.vertices, np.float64)
    tri = v[np.asarray(mesh.faces)]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    cdf = np.cumsum(area)
    u = (np.arange(n) + rng.uniform()) / n * cdf[-1]
    face = np.clip(np.searchsorted(cdf, u, side="right"), 0, len(area) - 1)
    g = 1.32471795724474602596  # plastic number: R2 lattice alpha = (1/g, 1/g^2)
    k = rng.permutation(n) + 1.0  # faces are in CDF order: decorrelate the lattice from the face order
    r = np.mod(rng.uniform(size=2)[None, :] + k[:, None] * np.array([1.0 / g, 1.0 / g ** 2])[None, :], 1.0)
    fold = r.sum(1) > 1.0
    r[fold] = 1.0 - r[fold]
    t = tri[face]
    return t[:, 0] + r[:, :1] * (t[:, 1] - t[:, 0]) + r[:, 1:] * (t[:, 2] - t[:, 0])


def _rot_angle_deg(A: np.ndarray, B: np.ndarray) -> float:
    c = (np.trace(A.T @ B) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def _unscaled(T: np.ndarray) -> np.ndarray:
    """A similarity 4x4 with its (uniform) scale removed from the rotation block."""
    T = np.array(T, np.float64)
    s = np.cbrt(np.linalg.det(T[:3, :3]))
    T[:3, :3] /= s
    return T


def pair_chamfer(a: Sequence[np.ndarray], b: Sequence[np.ndarray], nn_method: str = "auto",
                 tile: int = 1024) -> np.ndarray:
    """cd (PROTOCOL.md 2) between point sets a[k] [n, 3] and b[k] [m, 3] (metres), batched on the
    device -> [K] float64."""
    from ..api import chamfer
    from ..types import PointBatch, point_batch

    if not len(a):
        return np.zeros(0)
    n = max(max(len(x) for x in a), max(len(x) for x in b))
    pa, pb = point_batch(list(a), n), point_batch(list(b), n)
    got = chamfer(PointBatch(pa.points, pa.mask), PointBatch(pb.points, pb.mask), taus=(), tile=tile,
                  nn_method=nn_method)
    return np.asarray(jax.device_get(got["cd"]), np.float64)


@dataclasses.dataclass
class SceneObject:
    """One object of a scene for the pair errors (host side, camera frame, metres).

    gt_points [n, 3] / rec_points [m, 3]: surface samples at the ground-truth / model pose (rec None
    when the model has no placed reconstruction); gt_centroid / rec_centroid [3]: exact surface
    centroids; gt_rot / rec_rot [3, 3]: rotation of the ground-truth object frame in the camera,
    by the ground truth and by the model (rec_rot None without a D1 similarity)."""

    object_id: str
    gt_points: np.ndarray | None
    gt_centroid: np.ndarray | None
    gt_rot: np.ndarray | None
    rec_points: np.ndarray | None = None
    rec_centroid: np.ndarray | None = None
    rec_rot: np.ndarray | None = None
    status: str = "ok"


def pair_errors(objs: Sequence[SceneObject], scale: float = 1.0, nn_method: str = "auto") -> list[dict]:
    """Every pair (i < j) of ``objs``: cd / centroid / displacement / rotation in the ground truth and in
    the reconstruction (scaled by ``scale``, the reconstruction's lengths in ground-truth units), and
    their errors (module docstring). Pairs with a missing side get ``pair_status`` and NaNs."""
    pairs = [(i, j) for i in range(len(objs)) for j in range(i + 1, len(objs))]
    todo_gt = [(i, j) for i, j in pairs if objs[i].gt_points is not None and objs[j].gt_points is not None]
    todo_rec = [(i, j) for i, j in todo_gt if objs[i].rec_points is not None and objs[j].rec_points is not None]
    cd_gt = dict(zip(todo_gt, pair_chamfer([objs[i].gt_points for i, _ in todo_gt],
                                           [objs[j].gt_points for _, j in todo_gt], nn_method)))
    cd_rec = dict(zip(todo_rec, scale * pair_chamfer([objs[i].rec_points for i, _ in todo_rec],
                                                     [objs[j].rec_points for _, j in todo_rec], nn_method)))
    nan = float("nan")
    rows = []
    for i, j in pairs:
        a, b = objs[i], objs[j]
        row = {"index_a": i, "index_b": j, "object_a": a.object_id, "object_b": b.object_id}
        if (i, j) not in cd_gt:
            row.update(pair_status="bad_gt")
        elif (i, j) not in cd_rec:
            row.update(pair_status=f"no_reconstruction:{a.object_id if a.rec_points is None else b.object_id}")
        else:
            row.update(pair_status="ok")
        g_disp = (b.gt_centroid - a.gt_centroid) if (i, j) in cd_gt else None
        r_disp = scale * (b.rec_centroid - a.rec_centroid) if (i, j) in cd_rec else None
        row["cd_gt"] = float(cd_gt.get((i, j), nan))
        row["cd_rec"] = float(cd_rec.get((i, j), nan))
        row["rel_cd_err"] = abs(row["cd_rec"] - row["cd_gt"])
        row["centroid_dist_gt"] = float(np.linalg.norm(g_disp)) if g_disp is not None else nan
        row["centroid_dist_rec"] = float(np.linalg.norm(r_disp)) if r_disp is not None else nan
        row["rel_centroid_err"] = abs(row["centroid_dist_rec"] - row["centroid_dist_gt"])
        row["rel_disp_err"] = float(np.linalg.norm(r_disp - g_disp)) if r_disp is not None else nan
        if r_disp is not None and a.rec_rot is not None and b.rec_rot is not None:
            row["rel_rot_err_deg"] = _rot_angle_deg(a.gt_rot.T @ b.gt_rot, a.rec_rot.T @ b.rec_rot)
        else:
            row["rel_rot_err_deg"] = nan
        rows.append(row)
    return rows


def _transform(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    p = np.asarray(points, np.float64)
    return p @ T[:3, :3].T + T[:3, 3]


class ScenePlugin:
    """Whole-scene Chamfer and relative object position errors for models that supply poses.

    Object rows get ``scene_status`` (and ``scene_cd`` of their scene); table ``scene_level`` has one
    row per (model, scene) with the ``scene_*`` columns, table ``scene_pairs`` one row per object pair."""

    name = "scene"
    status_column = "scene_status"  # why an object has no verdict (n/a reasons in the summary)
    Config = SceneConfig
    tables: ClassVar[dict[str, tuple[str, ...]]] = {"scene_level": SCENE_KEYS, "scene_pairs": PAIR_KEYS}

    def __init__(self, cfg: SceneConfig, ctx: RunContext):
        self.cfg, self.ctx = cfg, ctx
        d1 = ctx.d1 if ctx.d1 is not None else accuracy.D1Config()
        al = d1.align if cfg.n_starts is None else dataclasses.replace(d1.align, n_starts=int(cfg.n_starts))
        n = d1.n_points if cfg.n_points is None else int(cfg.n_points)
        stages = tuple(dataclasses.replace(s, n_source=min(s.n_source, n), n_target=min(s.n_target, n))
                       for s in al.stages)
        self.d1 = dataclasses.replace(d1, n_points=n, align=dataclasses.replace(al, stages=stages),
                                      normal_consistency=False)

    # ---------------------------------------------------------------- evaluate
    def evaluate(self, scenes: list[SceneResult]) -> dict[str, list[dict]]:
        level, pairs = [], []
        for sr in scenes:
            try:
                got = self._scene(sr)
            except Exception as exc:  # never lose the chunk: a status per object and scene
                got = None
                reason = f"scene_error: {type(exc).__name__}: {exc}"
                for o in sr.objects:
                    o.row["scene_status"] = reason
                level.append({**sr.key, "scene_status": reason})
            if got is not None:
                level.append(got[0])
                pairs.extend(got[1])
        out = {}
        if level:
            out["scene_level"] = level
        if pairs:
            out["scene_pairs"] = pairs
        return out

    def _scene(self, sr: SceneResult) -> tuple[dict, list[dict]] | None:
        sc = sr.scene
        if sc.scene_id is None or any(o.item.obj.pose_cam is None for o in sr.objects):
            for o in sr.objects:
                o.row["scene_status"] = "no_scene"
            return None
        posed = [o.rec is not None and o.model_pose_cam is not None and o.row.get("status") == "ok"
                 for o in sr.objects]
        if not any(o.model_pose_cam is not None for o in sr.objects):
            for o in sr.objects:
                o.row["scene_status"] = "no_model_poses"
            return {**sr.key, "scene_status": "no_model_poses", "scene_n_objects": len(sr.objects)}, []
        have_gt = [o.gt is not None for o in sr.objects]
        gt_poses = [np.asarray(o.item.obj.pose_cam, np.float64) for o in sr.objects]
        row = {**sr.key, "scene_n_objects": len(sr.objects), "scene_n_posed": int(sum(posed)),
               "scene_missing": ",".join(o.item.obj.object_id for o, p in zip(sr.objects, posed) if not p)}
        if not any(posed) or not any(have_gt):
            row["scene_status"] = "no_posed_reconstruction" if not any(posed) else "bad_gt"
            for o in sr.objects:
                o.row["scene_status"] = row["scene_status"]
            return row, []
        gt_u = union([o.gt for o, g in zip(sr.objects, have_gt) if g], [T for T, g in zip(gt_poses, have_gt) if g])
        rec_u = union([o.rec for o, p in zip(sr.objects, posed) if p],
                      [np.asarray(o.model_pose_cam, np.float64) for o, p in zip(sr.objects, posed) if p])
        ws = whole_scene_chamfer(gt_u, rec_u, self.d1, _seed(self.ctx.seed, "scene", *sr.key.values()))
        row["scene_similarity"] = [float(x) for x in ws.pop("_similarity").ravel()]  # 4x4 rec -> GT, row-major
        row.update(ws)
        row["scene_status"] = "ok" if all(posed) else "partial"
        scale = 1.0 if self.cfg.pair_scale == "model" else float(ws["scene_align_scale"])
        objs = [self._object(o, T, g, p) for o, T, g, p in zip(sr.objects, gt_poses, have_gt, posed)]
        from ..geometry.nn import resolve_method

        prs = pair_errors(objs, scale, resolve_method(self.d1.align.nn_method))
        for p in prs:
            p.update(sr.key)
            p["pair_scale"] = scale
        for o, p in zip(sr.objects, posed):
            o.row["scene_status"] = "ok" if p else "no_posed_reconstruction"
            o.row["scene_cd"] = row["scene_cd"]
            errs = [q["rel_cd_err"] for q in prs if o.item.obj.object_id in (q["object_a"], q["object_b"])
                    and q["pair_status"] == "ok"]
            o.row["scene_rel_cd_err_max"] = float(max(errs)) if errs else float("nan")
        row["scene_rel_cd_err_median"] = float(np.nanmedian([q["rel_cd_err"] for q in prs])) \
            if any(q["pair_status"] == "ok" for q in prs) else float("nan")
        return row, prs

    def _object(self, o, T_gt: np.ndarray, have_gt: bool, posed: bool) -> SceneObject:
        n = int(self.cfg.pair_points)
        if not have_gt:
            return SceneObject(o.item.obj.object_id, None, None, None, status="bad_gt")

        def points(mesh, samples, T, tag):
            if n > 0 or samples is None:
                m = n or self.d1.n_points
                sd = _seed(self.ctx.seed, "pair", tag, o.item.obj.object_id)
                if self.cfg.pair_sampling == "qmc":
                    pts = qmc_surface_samples(mesh, m, sd)
                else:
                    pts = trimesh.sample.sample_surface(mesh, m, seed=np.random.default_rng(sd))[0]
            else:
                pts, _, _, _ = samples
            return _transform(pts, T)

        so = SceneObject(o.item.obj.object_id, points(o.gt, o.gt_samples, T_gt, "gt"), surface_centroid(o.gt, T_gt),
                         T_gt[:3, :3])
        if posed:
            P = np.asarray(o.model_pose_cam, np.float64)
            so.rec_points = points(o.rec, o.rec_samples, P, "rec")
            so.rec_centroid = surface_centroid(o.rec, P)
            if o.similarity is not None:
                so.rec_rot = _unscaled(P @ np.linalg.inv(np.asarray(o.similarity, np.float64)))[:3, :3]
        return so

    # ---------------------------------------------------------------- reporting
    @staticmethod
    def summary(t: Tables, cfg: SceneConfig) -> str:
        lv, pr = t.get("scene_level"), t.get("scene_pairs")
        if lv is None or "scene_cd" not in lv.columns:
            return ""
        import pandas as pd

        intro = ("Whole-scene Chamfer: reconstructions at the model's own poses, aligned as a whole to the "
                 "ground-truth scene (D1 procedure); relative object position errors per pair (metres shown "
                 "in mm): rel_cd_err = |cd_rec(i, j) - cd_gt(i, j)| (cd = Chamfer between the two objects), "
                 "centroid-distance, displacement-vector and relative-rotation variants.")
        header = ("| model | scenes | scene cd median [q25, q75] mm | pairs | rel_cd_err median [q25, q75] mm "
                  f"| share < {cfg.threshold_mm:g} mm | rel_centroid_err median mm | rel_disp_err median mm "
                  "| rel_rot_err median deg |")
        lines = ["## Scene level (PROTOCOL.md 8)", "", intro, "", header, "|---|---|---|---|---|---|---|---|---|"]

        def q(x, scale=1000.0):
            x = pd.to_numeric(x, errors="coerce").dropna() * scale
            if not len(x):
                return "n/a"
            return f"{x.median():.2f} [{x.quantile(0.25):.2f}, {x.quantile(0.75):.2f}]"

        def med(x, scale=1000.0):
            x = pd.to_numeric(x, errors="coerce").dropna() * scale
            return "n/a" if not len(x) else f"{x.median():.2f}"

        from ..stats import format_cell, share

        for model, g in lv.groupby("model", sort=True):
            g = g[g["scene_status"].isin(["ok", "partial"])]
            if not len(g):
                continue
            p = pr[(pr["model"] == model) & (pr["pair_status"] == "ok")] if pr is not None else None
            if p is None or not len(p):
                cells = ["0", "n/a", "n/a", "n/a", "n/a", "n/a"]
            else:
                k = int((p["rel_cd_err"] < cfg.threshold_mm / 1000.0).sum())
                cells = [str(len(p)), q(p["rel_cd_err"]), format_cell(share(k, len(p))), med(p["rel_centroid_err"]),
                         med(p["rel_disp_err"]), med(p["rel_rot_err_deg"], 1.0)]
            lines.append(f"| {model} | {len(g)} | {q(g['scene_cd'])} | " + " | ".join(cells) + " |")
        skipped = sorted(set(lv.loc[lv["scene_status"] == "no_model_poses", "model"]))
        if skipped:
            lines += ["", f"No model poses (object-level models, not scored here): {', '.join(skipped)}."]
        return "\n".join(lines) + "\n"

    @staticmethod
    def verdict(t: Tables, cfg: SceneConfig) -> dict[str, dict]:
        return {}  # no desideratum verdict: scene level is reported, not thresholded (PROTOCOL.md 8)
