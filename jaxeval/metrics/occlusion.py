"""D4 occlusion (PROTOCOL.md 6, paper Section 4 "Partial Occlusion Resolution").

Per object: classify the ground-truth samples under the true camera (``geometry.visibility``; the
rendered-depth rule when the object's own render depth is given, else the point z-buffer), align the
reconstruction by masked ICP (``geometry.masked_align``; the reconstruction's visibility recomputed
every iteration for every start), try the declared symmetric equivalents (``datasets.symmetry``,
lowest full-surface RMSE wins, index recorded), classify the aligned reconstruction's samples by the
point z-buffer rule, then score the Chamfer family (``chamfer_single``) on the VISIBLE and on the
OCCLUDED (by other objects) class:

- ``targets="full"`` (default): each direction's *query* points are restricted to the class and their
  nearest neighbours are searched in the whole other surface: ``acc_c`` = mean over reconstruction
  points of class c of d(p, GT), ``comp_c`` = mean over ground-truth points of class c of d(g, rec),
  ``cd_c = (acc_c + comp_c) / 2``. A reconstruction that leaves out the hidden part then pays with
  large ``comp_occluded`` (and no class boundary artefacts), which the class-to-class version cannot
  express when the reconstruction has no points in the class.
- ``targets="class"``: both sets restricted to the class (``chamfer_single`` on the two masked sets).

``d4_ratio = cd_occluded / cd_visible``; D4 met iff ``cd_occluded <= threshold x cd_visible``
(threshold 1.10). ``occlusion_fraction`` = occluded / (occluded + visible) ground-truth samples (the
share of the camera-facing surface hidden by others), a column to bin by. Objects whose ground truth
has fewer than ``min_points`` samples in a class get a flag and ``d4_pass = None`` (``d4_evaluable``
False); they stay in the table. Few reconstruction points in a class is recorded (flag
``rec_few_<class>``) but does not stop scoring.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..config import field
from ..datasets.symmetry import Symmetry, declarations, padded
from ..geometry.align import AlignConfig, pca_sigmas, scale_from_sigmas
from ..geometry.chamfer import chamfer_single, tau_name
from ..geometry.masked_align import MaskedAlignConfig, View, gt_visible_disc, masked_align_single, symmetric_best
from ..geometry.visibility import (CLASS_NAMES, OCCLUDED, VISIBLE,
                                   VisibilityConfig, classify, mask_code_from_bool, mask_crop)
from ..types import to_device

HI = jax.lax.Precision.HIGHEST
MAX_SYMMETRIES = 64  # padded symmetry candidates per object (one compile)


@dataclasses.dataclass(frozen=True)
class D4Config:
    """Static D4 settings (hashable)."""

    threshold: float = 1.10  # D4 met if cd_occluded <= threshold * cd_visible
    min_points: int = 50  # ground-truth samples needed in a class to evaluate it
    targets: str = "full"  # "full" | "class" (module docstring)
    taus: tuple[float, ...] = (0.005, 0.01)
    symmetry: bool = True
    masked: MaskedAlignConfig = MaskedAlignConfig()
    skip_unevaluable: bool = True  # no masked ICP where a class has < min_points GT samples (row flagged)

    @property
    def visibility(self) -> VisibilityConfig:
        return self.masked.visibility


@dataclasses.dataclass
class OcclusionInput:
    """One object in one scene (host numpy).

    rec_points, rec_normals [N, 3]: reconstruction samples in its own frame and their outward unit
    normals; rec_valid: the sampling succeeded. gt_points, gt_normals [M, 3]: ground-truth samples in
    the ground-truth object frame. pose_cam [4, 4] object-to-camera; K [3, 3]; visible_mask [H, W]
    bool (dataset mask, YCB-Video labels / BOP mask_visib / renderer labels) or mask_code [H, W] int8
    (visibility.py: 1 own, 2 occluder, 0 background; preferred, e.g. ``mask_code_from_labels``).
    scale: the D1 similarity scale, or rec_sigmas / gt_sigmas [3] (vertex PCA) to compute it.
    gt_depth [H, W]: this object rendered alone (``visibility.render_alone``), or None. gt_area m^2
    (ground-truth surface area). symmetry: declaration or None (then looked up by object_id in the
    config's declarations)."""

    object_id: str
    rec_points: np.ndarray
    rec_normals: np.ndarray
    gt_points: np.ndarray
    gt_normals: np.ndarray
    pose_cam: np.ndarray
    K: np.ndarray
    gt_area: float
    visible_mask: np.ndarray | None = None
    mask_code: np.ndarray | None = None
    rec_valid: bool = True
    scale: float | None = None
    rec_sigmas: np.ndarray | None = None
    gt_sigmas: np.ndarray | None = None
    gt_depth: np.ndarray | None = None
    symmetry: Symmetry | None = None
    init_R: np.ndarray | None = None  # [3, 3] D1's winning rotation (joins the refined candidates)
    init_t: np.ndarray | None = None  # [3] D1's translation (with ``scale``: y = s R x + t)


def _code(inp: OcclusionInput) -> np.ndarray:
    if inp.mask_code is not None:
        return np.asarray(inp.mask_code, np.int8)
    if inp.visible_mask is None:
        raise ValueError(f"{inp.object_id}: OcclusionInput needs visible_mask or mask_code")
    return mask_code_from_bool(inp.visible_mask)


def _classify_host(points_obj, normals_obj, pose, code, K, spacing, depth, cfg: VisibilityConfig):
    p = to_device(points_obj, jnp.float32)
    n = to_device(normals_obj, jnp.float32)
    P = to_device(pose, jnp.float32)
    cam = jnp.einsum("ij,nj->ni", P[:3, :3], p, precision=HI) + P[:3, 3]
    ncam = jnp.einsum("ij,nj->ni", P[:3, :3], n, precision=HI)
    d = None if depth is None else to_device(depth, jnp.float32)
    return np.asarray(_classify_jit(cam, ncam, jnp.ones(p.shape[0], bool), to_device(code), to_device(K, jnp.float32),
                                    jnp.float32(spacing), d, cfg=cfg))


_classify_jit = jax.jit(lambda c, n, v, code, K, s, d, cfg: classify(c, n, v, code, K, s, d, None, cfg),
                        static_argnames=("cfg",))


def _class_chamfer(rec, rec_cls, gt, gt_cls, cfg: D4Config, tile: int, nn_method: str) -> dict:
    """Chamfer family of one class (module docstring) -> dict of floats."""
    rm, gm = to_device(rec_cls), to_device(gt_cls)
    if cfg.targets == "class":
        out = chamfer_single(rec, rm, gt, gm, cfg.taus, tile=tile, nn_method=nn_method)
        return {k: float(v) for k, v in out.items()}
    ones_r, ones_g = jnp.ones(rec.shape[0], bool), jnp.ones(gt.shape[0], bool)
    a = chamfer_single(rec, rm, gt, ones_g, cfg.taus, tile=tile, nn_method=nn_method)  # rec class -> all GT
    b = chamfer_single(rec, ones_r, gt, gm, cfg.taus, tile=tile, nn_method=nn_method)  # GT class -> all rec
    acc = float(a["acc"]) if bool(jnp.any(rm)) else float("nan")
    comp = float(b["comp"])
    out = {"acc": acc, "comp": comp,
           "cd": 0.5 * (acc + comp) if math.isfinite(acc) else comp}
    for tau in cfg.taus:
        nm = tau_name(tau)
        p = float(a[f"precision_{nm}"]) if math.isfinite(acc) else float("nan")
        r = float(b[f"recall_{nm}"])
        out[f"precision_{nm}"], out[f"recall_{nm}"] = p, r
        out[f"fscore_{nm}"] = 2 * p * r / (p + r) if math.isfinite(p) and p + r > 0 else 0.0
    return out


def evaluate_object(inp: OcclusionInput, cfg: D4Config = D4Config(),
                    symmetries: Mapping[str, Symmetry] | None = None) -> dict:
    """The whole D4 pipeline for one object -> one result row (dict of plain Python values)."""
    row: dict = {"object_id": inp.object_id, "flags": []}
    vcfg = cfg.visibility
    try:
        code = _code(inp)
    except ValueError as exc:
        return {**row, "status": "bad_input", "reason": str(exc), "d4_pass": None, "d4_evaluable": False}
    rec = np.asarray(inp.rec_points, np.float32)
    gt = np.asarray(inp.gt_points, np.float32)
    if not inp.rec_valid or len(rec) == 0 or not np.all(np.isfinite(rec)):
        return {**row, "status": "bad_reconstruction", "reason": "no valid reconstruction samples",
                "d4_pass": None, "d4_evaluable": False}
    spacing_gt = math.sqrt(inp.gt_area / max(len(gt), 1))
    gcls = _classify_host(gt, inp.gt_normals, inp.pose_cam, code, inp.K, spacing_gt, inp.gt_depth, vcfg)
    counts = {n: int(np.sum(gcls == c)) for c, n in enumerate(CLASS_NAMES)}
    row.update({f"n_gt_{n}": counts[n] for n in CLASS_NAMES[:4]})
    n_vis, n_occ = counts["visible"], counts["occluded_by_others"]
    row["occlusion_fraction"] = n_occ / (n_vis + n_occ) if n_vis + n_occ else float("nan")
    if n_vis < cfg.masked.min_visible:
        return {**row, "status": "not_visible", "reason": f"{n_vis} visible ground-truth samples",
                "flags": ["few_visible"], "d4_pass": None, "d4_evaluable": False}
    if cfg.skip_unevaluable and (n_vis < cfg.min_points or n_occ < cfg.min_points):
        # the verdict needs both classes: an object (almost) not hidden by others is flagged and kept,
        # without spending a masked alignment on it
        flags = (["few_visible"] if n_vis < cfg.min_points else []) + (["few_occluded"] if n_occ < cfg.min_points else [])
        return {**row, "status": "ok", "reason": "too few points in a class for D4", "flags": flags,
                "d4_pass": None, "d4_evaluable": False, "d4_ratio": float("nan"), "d4_increase": float("nan")}
    if inp.scale is not None:
        s = float(inp.scale)
    elif inp.rec_sigmas is not None and inp.gt_sigmas is not None:
        s = float(scale_from_sigmas(to_device(inp.gt_sigmas, jnp.float32), to_device(inp.rec_sigmas, jnp.float32)))
    else:  # the protocol's option: PCA of the samples
        ones = lambda x: jnp.ones(x.shape[0], bool)  # noqa: E731
        s = float(scale_from_sigmas(pca_sigmas(to_device(gt), ones(gt)), pca_sigmas(to_device(rec), ones(rec))))
    K = to_device(inp.K, jnp.float32)
    view = View(pose_cam=to_device(inp.pose_cam, jnp.float32), K=K, mask_code=to_device(code),
                crop=to_device(mask_crop(code == 1)), area=jnp.float32(inp.gt_area), c_gt=jnp.zeros(3, jnp.float32))
    mcfg = dataclasses.replace(cfg.masked, align=cfg.masked.align.resolved())
    rj, rnj = to_device(rec), to_device(inp.rec_normals, jnp.float32)
    gj = to_device(gt)
    ones_r, ones_g = jnp.ones(rec.shape[0], bool), jnp.ones(gt.shape[0], bool)
    gvis_icp = gt_visible_disc(gj, to_device(inp.gt_normals, jnp.float32), ones_g, view, vcfg)
    init = {}
    if inp.init_R is not None and inp.init_t is not None:
        init = dict(init_rotation=to_device(np.reshape(inp.init_R, (1, 3, 3)), jnp.float32),
                    init_translation=to_device(np.reshape(inp.init_t, (1, 3)), jnp.float32))
    al, info = masked_align_single(rj, rnj, ones_r, gj, ones_g, gvis_icp, s, view, mcfg, **init)
    rmse_masked = float(al.rmse)
    sym = inp.symmetry if inp.symmetry is not None else (symmetries or {}).get(inp.object_id)
    sym_idx, sym_rmse = 0, float("nan")
    if cfg.symmetry and sym is not None and not sym.is_trivial:
        sr, st, sm = padded(sym, MAX_SYMMETRIES)
        al, k, rm = symmetric_best(rj, ones_r, gj, ones_g, al, to_device(sr), to_device(st), to_device(sm),
                                   mcfg.align.tile, mcfg.align.nn_method)
        sym_idx, sym_rmse = int(k), float(rm[int(k)])
    moved = al.apply(rj)
    rot_n = jnp.einsum("ij,nj->ni", al.rotation, rnj, precision=HI)
    spacing_rec = math.sqrt(inp.gt_area / max(len(rec), 1))
    rcls = _classify_host(np.asarray(moved), np.asarray(rot_n), inp.pose_cam, code, inp.K, spacing_rec, None, vcfg)
    row.update({f"n_rec_{n}": int(np.sum(rcls == c)) for c, n in enumerate(CLASS_NAMES[:4])})
    tile, nnm = mcfg.align.tile, mcfg.align.nn_method
    full = chamfer_single(moved, ones_r, gj, ones_g, cfg.taus, tile=tile, nn_method=nnm)
    row["cd_full"] = float(full["cd"])
    for cname, c in (("visible", VISIBLE), ("occluded", OCCLUDED)):
        fam = _class_chamfer(moved, rcls == c, gj, gcls == c, cfg, tile, nnm)
        row.update({f"{k}_{cname}": v for k, v in fam.items()})
    flags = []
    if n_vis < cfg.min_points:
        flags.append("few_visible")
    if n_occ < cfg.min_points:
        flags.append("few_occluded")
    for cname, c in (("visible", VISIBLE), ("occluded", OCCLUDED)):
        if np.sum(rcls == c) < cfg.min_points:
            flags.append(f"rec_few_{cname}")
    evaluable = "few_visible" not in flags and "few_occluded" not in flags
    cv, co = row["cd_visible"], row["cd_occluded"]
    ratio = co / cv if cv > 0 else float("inf")
    row.update({
        "status": "ok", "flags": flags, "d4_evaluable": evaluable,
        "d4_ratio": ratio if evaluable else float("nan"),
        "d4_increase": ratio - 1.0 if evaluable else float("nan"),
        "d4_pass": bool(co <= cfg.threshold * cv) if evaluable else None,
        "align_scale": float(al.scale), "align_R": [float(x) for x in np.ravel(al.rotation)],
        "align_t": [float(x) for x in np.ravel(al.translation)], "align_rmse_masked": rmse_masked,
        "align_score": float(info["score"]), "align_start": int(al.start), "align_visible": int(info["visible_count"]),
        "symmetry_index": sym_idx, "symmetry_rmse": sym_rmse,
    })
    return row


def evaluate_objects(inputs: Sequence[OcclusionInput], cfg: D4Config = D4Config(),
                     symmetries: Mapping[str, Symmetry] | None = None) -> list[dict]:
    """Host entry point: one row per input, in order (bad inputs give a row with a ``status``; nothing
    is dropped). Objects run one by one; within an object every start runs at once. ``symmetries``
    defaults to the YCB-Video declarations."""
    syms = declarations() if symmetries is None else symmetries
    rows = []
    for inp in inputs:
        try:
            rows.append(evaluate_object(inp, cfg, syms))
        except Exception as exc:  # never crash the run on one object
            rows.append({"object_id": inp.object_id, "status": "error", "reason": f"{type(exc).__name__}: {exc}",
                         "flags": [], "d4_pass": None, "d4_evaluable": False})
    return rows


def summarise(rows, threshold: float = 1.10):
    """Per-model D4 summary of result rows (list of dicts or a DataFrame with a ``model`` column; all
    rows one model if absent) -> DataFrame: n, n_evaluable, n_flagged (too few points in a class),
    n_failed (status != ok), median / q25 / q75 of ``d4_increase`` (relative, 0.1 = +10%), and the
    share of evaluable objects meeting D4 with its 95% Wilson interval."""
    import pandas as pd

    from ..stats import wilson_interval

    df = pd.DataFrame(rows) if not isinstance(rows, pd.DataFrame) else rows
    if "model" not in df:
        df = df.assign(model="all")
    out = []
    for model, g in df.groupby("model", sort=True):
        ok = g[g["status"] == "ok"] if "status" in g else g
        ev = ok[ok["d4_evaluable"].astype(bool)] if len(ok) else ok
        inc = ev["d4_increase"].astype(float).to_numpy() if len(ev) else np.array([])
        k = int(ev["d4_pass"].astype(bool).sum()) if len(ev) else 0
        lo, hi = wilson_interval(k, len(ev))
        q = np.quantile(inc, [0.25, 0.5, 0.75]) if len(inc) else [np.nan] * 3
        out.append({"model": model, "n": len(g), "n_evaluable": len(ev), "n_flagged": len(ok) - len(ev),
                    "n_failed": len(g) - len(ok), "d4_increase_q25": q[0], "d4_increase_median": q[1],
                    "d4_increase_q75": q[2], "d4_share": k / len(ev) if len(ev) else np.nan,
                    "d4_ci_low": lo, "d4_ci_high": hi, "d4_threshold": threshold})
    return pd.DataFrame(out)


@dataclasses.dataclass(frozen=True)
class VisibilityYaml:
    """``occlusion.visibility`` (lengths in mm as in the yaml; ``build`` gives the kernel's metres)."""

    grid: int = field(64, doc="point z-buffer cells per side", ge=4)
    splat: float = field(1.5, doc="z-buffer cell = splat x mean sample spacing (pixels)", gt=0)
    tol_mm: float = field(2.0, doc="point z-buffer depth tolerance (plus the slope term)", ge=0, unit="mm")
    depth_tol_mm: float = field(0.5, doc="rendered-depth rule tolerance (plus the slope term)", ge=0, unit="mm")
    max_slope: float = field(8.0, doc="cap on tan(normal, ray) in the slope terms", gt=0)
    use_normals: bool = field(True, doc="back-face culling")

    def build(self) -> VisibilityConfig:
        return VisibilityConfig(grid=self.grid, splat=self.splat, tol_abs=self.tol_mm * 1e-3,
                                depth_tol_abs=self.depth_tol_mm * 1e-3, max_slope=self.max_slope,
                                use_normals=self.use_normals)


@dataclasses.dataclass(frozen=True)
class OcclusionConfig:
    """The ``occlusion`` group (D4, PROTOCOL.md 6). ``build(align)`` gives the kernel's ``D4Config``
    (with the run's D1 alignment: starts, tolerances, backend) and the symmetry declarations."""

    enabled: bool = field(True, doc="run D4")
    threshold: float = field(1.10, doc="D4 met if cd_occluded <= threshold x cd_visible", ge=1.0)
    min_points: int = field(50, doc="ground-truth samples needed in a class (else flagged, d4_pass null)", ge=1)
    targets: str = field("full", doc="full: class points vs the whole other surface | class: class vs class",
                         choices=("full", "class"))
    fscore_taus_mm: tuple[float, ...] = field((5.0, 10.0), doc="F-score thresholds", gt=0, unit="mm")
    symmetry: bool = field(True, doc="try declared symmetric equivalents after masked ICP")
    symmetry_defaults: str = field("ycbv", doc="ycbv (BOP ycbv models_info kinds) | none", choices=("ycbv", "none"))
    n_continuous: int = field(12, doc="rotations tried about a continuous symmetry axis", ge=1)
    symmetries: dict = field(default_factory=dict, doc="overrides {object_id: {discrete: [...], continuous: {...}}}")
    min_visible: int = field(8, doc="masked ICP: a start needs this many visible reconstruction points", ge=1)
    min_visible_ratio: float = field(0.25, doc="... and this share of the expected visible count", ge=0, le=1)
    visibility: VisibilityYaml = field(default_factory=VisibilityYaml)
    skip_unevaluable: bool = field(True, doc="objects with < min_points samples in a class: flagged, no masked ICP")
    engine: str = field("ranked", doc="masked ICP: exhaustive (every start refined at full resolution to "
                        "convergence, exact; profile=paper) | ranked (starts ranked on subsets, the best refined)",
                        choices=("ranked", "exhaustive"))
    rank_source: int = field(1024, doc="ranking: FPS reconstruction points per start (0 = all)", ge=0)
    rank_target: int = field(2048, doc="ranking: FPS visible ground-truth points (0 = all)", ge=0)
    rank_iters: int = field(20, doc="ranking: masked-ICP iterations from every start", ge=1)
    keep: int = field(8, doc="distinct basins refined at full resolution", ge=1)
    keep_ranked: int = field(4, doc="plus the next best starts as ranked", ge=0)
    refine_iters: int = field(50, doc="refinement iterations", ge=1)
    forward_target: str = field("full", doc="refinement's forward term: visible reconstruction -> full | visible GT",
                                choices=("full", "visible"))
    tie_tol: float = field(0.3, doc="refined candidates within this of the best masked score: lowest full-surface "
                           "RMSE wins", ge=0)
    d1_candidate: bool = field(True, doc="D1's unmasked winner joins the refined candidates")

    def build(self, align_cfg: AlignConfig | None = None) -> tuple[D4Config, dict]:
        masked = MaskedAlignConfig(
            align=align_cfg or AlignConfig(), visibility=self.visibility.build(), engine=self.engine,
            min_visible=self.min_visible,
            min_visible_ratio=self.min_visible_ratio, rank_source=self.rank_source, rank_target=self.rank_target,
            rank_iters=self.rank_iters, keep=self.keep, keep_ranked=self.keep_ranked, refine_iters=self.refine_iters,
            tie_tol=self.tie_tol, forward_target=self.forward_target)
        cfg = D4Config(threshold=self.threshold, min_points=self.min_points, targets=self.targets,
                       taus=tuple(t * 1e-3 for t in self.fscore_taus_mm), symmetry=self.symmetry, masked=masked,
                       skip_unevaluable=self.skip_unevaluable)
        try:
            syms = declarations(self.symmetries, self.symmetry_defaults, self.n_continuous)
        except (ValueError, KeyError, TypeError) as exc:
            from ..errors import ConfigError

            raise ConfigError(f"invalid occlusion.symmetries: {exc}") from exc
        return cfg, syms


def config_from_dict(d: Mapping | None, align_cfg: AlignConfig | None = None) -> tuple[D4Config | None, dict]:
    """(D4Config or None when disabled, symmetry declarations) from a plain ``occlusion`` group dict."""
    from ..config import load

    y = load(OcclusionConfig, d or {}, "occlusion")
    if not y.enabled:
        return None, {}
    return y.build(align_cfg)


class OcclusionPlugin:
    """D4: visibility under the true camera, masked ICP, occluded vs visible Chamfer. Adds ``d4_*``
    columns (and ``occlusion_fraction``) to every object row of scenes with a camera and masks; an
    object that cannot be evaluated gets ``d4_status`` (no_camera, no_reconstruction, ...) and a null
    ``d4_pass``: counted as n/a, never as a pass."""

    name = "occlusion"
    status_column = "d4_status"  # why an object has no verdict (n/a reasons in the summary)
    Config = OcclusionConfig
    tables: dict = {}

    def __init__(self, cfg: OcclusionConfig, ctx):
        self.cfg, self.symmetries = cfg.build(ctx.d1.align if ctx.d1 is not None else None)
        self.use_d1 = cfg.d1_candidate
        self._alone: dict[tuple, np.ndarray] = {}

    def _gt_depths(self, sr) -> np.ndarray:
        """Each ground-truth object rendered alone [O, H, W] (shared by every model of the scene)."""
        from ..geometry.visibility import render_alone

        key = (sr.scene.dataset, sr.scene.scene_id)
        if key not in self._alone:
            sc = sr.scene
            present = [i for i, o in enumerate(sr.objects) if o.gt is not None]
            w, h = sc.image_size
            depth = np.zeros((len(sr.objects), h, w), np.float32)
            if present:
                got = render_alone([sr.objects[i].gt for i in present],
                                   [np.asarray(sr.objects[i].item.obj.pose_cam) for i in present], sc.K, sc.image_size)
                depth[present] = got
            self._alone = {key: depth}  # one scene at a time: models of a scene are consecutive
        return self._alone[key]

    def evaluate(self, scenes) -> dict:
        from ..geometry.visibility import mask_code_from_labels
        from ..plugin import prefixed

        todo, inputs = [], []
        for sr in scenes:
            sc = sr.scene
            if sc.K is None or sc.labels is None or any(o.item.obj.pose_cam is None for o in sr.objects):
                for o in sr.objects:
                    o.row["d4_status"] = "no_camera"
                continue
            depths = self._gt_depths(sr)
            for i, o in enumerate(sr.objects):
                if not o.ok or o.rec_samples is None or o.gt_samples is None:
                    o.row["d4_status"] = "no_reconstruction"
                    continue
                rp, rn, rv, _ = o.rec_samples
                gp, gn, _, _ = o.gt_samples
                inputs.append(OcclusionInput(
                    object_id=o.item.obj.object_id, rec_points=rp, rec_normals=rn, gt_points=gp, gt_normals=gn,
                    pose_cam=np.asarray(o.item.obj.pose_cam, np.float64), K=np.asarray(sc.K, np.float64),
                    gt_area=float(o.gt.area), mask_code=mask_code_from_labels(sc.labels, i, depths[i] > 0),
                    rec_valid=bool(rv), scale=float(o.row["align_scale"]), gt_depth=depths[i],
                    init_R=np.asarray(o.row["align_R"], np.float64).reshape(3, 3) if self.use_d1 else None,
                    init_t=np.asarray(o.row["align_t"], np.float64) if self.use_d1 else None))
                todo.append(o)
        if inputs:
            for o, got in zip(todo, evaluate_objects(inputs, self.cfg, self.symmetries)):
                o.row.update(prefixed(got, "d4_", keep=("occlusion_fraction",)))
        return {}

    @staticmethod
    def summary(t, cfg: OcclusionConfig) -> str:
        from ..report.tables import ci_strings, md_table

        r = t.objects
        if "d4_pass" not in r.columns:
            return ""
        d = r[[c for c in ("model", "d4_status", "d4_evaluable", "d4_increase", "d4_pass") if c in r]]
        d = d.rename(columns={"d4_status": "status"})
        d = d.assign(d4_evaluable=d["d4_evaluable"].fillna(False).astype(bool))
        s = summarise(d, cfg.threshold)
        s["ci"] = ci_strings(s["d4_ci_low"], s["d4_ci_high"])
        return "## D4 occlusion (occluded-part Chamfer relative to the visible part)\n\n" + md_table(s, [
            ("model", "model", ""), ("n", "objects", "d"), ("n_evaluable", "evaluable", "d"),
            ("d4_increase_q25", "increase q25", "+.0%"), ("d4_increase_median", "median", "+.0%"),
            ("d4_increase_q75", "q75", "+.0%"), ("d4_share", "meeting D4", "pct"), ("ci", "95% CI", "")]) \
            + "\nObjects without enough visible or occluded samples, or without a camera, are not evaluable (n/a).\n"

    @staticmethod
    def verdict(t, cfg: OcclusionConfig) -> dict:
        from ..stats import share

        r = t.objects
        if "d4_pass" not in r.columns:
            return {}
        out = {}
        for model, g in r.groupby("model", sort=True):
            col = g["d4_pass"]
            ev = col.notna()
            out[model] = {"D4": share(int(col[ev].astype(bool).sum()), int(ev.sum()), n_na=int((~ev).sum()))}
        return out
