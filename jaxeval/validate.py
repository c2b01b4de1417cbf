"""Host-side validation of inputs: meshes (status, flags, columns), units, poses, intrinsics, image
sizes and up vectors. Every loader calls these at load time, so bad numbers stop with a
``DatasetError`` naming the scene and object, or become a row ``status`` / ``flags``, before any
kernel sees them.

Conventions: lengths in metres unless a ``units`` argument says otherwise; poses are 4x4 homogeneous
matrices mapping column vectors (``x_cam = T @ x_obj``); ``K [3, 3]`` pixels; ``image_size = (w, h)``.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from jaxeval.errors import DatasetError

# The ``status`` column's vocabulary, in README order: every status the runner writes is one of these
# (tests/test_inputs.py checks the README table and the code's literals against this tuple).
STATUSES: tuple[str, ...] = ("ok", "missing_recon", "unreadable", "empty_mesh", "nan_vertices", "zero_area",
                             "bad_gt", "recon_error", "numerical_error")

UNIT_SCALE: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001}  # metres per unit
UNITS_CHOICES: tuple[str, ...] = ("m", "cm", "mm", "auto")

# Household objects are ~1 cm - 1 m across; outside [2 mm, 3 m] the declared unit is probably wrong.
PLAUSIBLE_EXTENT_M: tuple[float, float] = (0.002, 3.0)
TYPICAL_EXTENT_M = 0.1  # the unit suggestion picks the unit whose extent is closest to this (log scale)

POSE_TOL = 1e-3  # max |R^T R - I| and |det R - 1| accepted (float32 poses are ~1e-7 off)


def status(name: str) -> str:
    """``name`` if it is one of ``STATUSES`` (a typo raises here, not in a README reader's head)."""
    if name not in STATUSES:
        raise ValueError(f"unknown status {name!r}; the vocabulary is {STATUSES}")
    return name


# ----------------------------------------------------------------------------- meshes

def mesh_problem(mesh) -> tuple[str, str] | None:
    """(status, reason) if the mesh cannot be scored, else None.

    ``empty_mesh``: no faces (empty file, point cloud); ``nan_vertices``; ``unreadable``: face
    indices out of range; ``zero_area``: all faces degenerate (including faces that collapsed when
    welding, ``mesh.metadata["weld"]``)."""
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    md = getattr(mesh, "metadata", None) or {}
    name = f"{md['source']}: " if md.get("source") else ""
    raw_faces = int(md.get("raw_faces", len(f)))
    if len(f) == 0 and raw_faces > 0:
        return status("zero_area"), f"{name}all {raw_faces} faces are degenerate (repeated corners)"
    if len(v) == 0 or len(f) == 0:
        why = md.get("empty_reason") or f"{name}mesh has {len(v)} vertices and {len(f)} faces"
        return status("empty_mesh"), why
    if not np.all(np.isfinite(v)):
        n_bad = int((~np.isfinite(v).all(1)).sum())
        return status("nan_vertices"), f"{name}{n_bad} of {len(v)} vertices are NaN or infinite"
    if f.min() < 0 or f.max() >= len(v):
        return status("unreadable"), f"{name}face indices out of range (0..{len(v) - 1}, got {f.min()}..{f.max()})"
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * float(np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())
    if not area > 0:
        return status("zero_area"), f"{name}total surface area is zero ({len(f)} degenerate faces)"
    return None


def components(mesh) -> int:
    """Connected pieces of the surface: faces joined through shared vertices. Vertices that no face
    uses are not pieces (a stray vertex is not an object)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    f = np.asarray(mesh.faces, np.int64)
    if len(f) == 0:
        return 0
    used, inv = np.unique(f.reshape(-1), return_inverse=True)
    g = inv.reshape(-1, 3)
    rows = np.r_[g[:, 0], g[:, 1]]
    cols = np.r_[g[:, 1], g[:, 2]]
    n, _ = connected_components(coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(used),) * 2),
                                directed=False)
    return int(n)


def mesh_flags(mesh, role: str) -> list[str]:
    """Non-fatal observations recorded with the row: ``<role>_not_watertight``,
    ``<role>_components_<n>``, and the size flag of :func:`size_flag` under the mesh's own units
    (``mesh.metadata["units"]``, metres when absent). Watertightness and components are those of the
    welded geometry the loaders return."""
    flags = []
    if not mesh.is_watertight:
        flags.append(f"{role}_not_watertight")
    n_comp = components(mesh)
    if n_comp != 1:
        flags.append(f"{role}_components_{n_comp}")
    md = getattr(mesh, "metadata", None) or {}
    size = size_flag(mesh, md.get("units", "m"), role)
    if size:
        flags.append(size)
    return flags


def mesh_columns(mesh, role: str) -> dict[str, Any]:
    """Row columns describing how ``mesh`` was loaded: ``n_<role>_vertices_raw``/``n_<role>_faces_raw``
    (as stored in the file, before welding; the current counts when unknown), ``<role>_units`` (the
    unit applied) and ``<role>_units_source`` (where it came from: ``argument`` (config), ``auto``,
    ``scenes.json``, ``model.json``, ...; '' for meshes made in memory)."""
    md = getattr(mesh, "metadata", None) or {}
    return {f"n_{role}_vertices_raw": int(md.get("raw_vertices", len(mesh.vertices))),
            f"n_{role}_faces_raw": int(md.get("raw_faces", len(mesh.faces))),
            f"{role}_units": str(md.get("units", "m")),
            f"{role}_units_source": str(md.get("units_source", ""))}


# ----------------------------------------------------------------------------- units

def check_units(units: Any, what: str = "units", allow_auto: bool = True) -> str:
    """``units`` if it names a length unit (``m``, ``cm``, ``mm``; ``auto`` where allowed)."""
    allowed = UNITS_CHOICES if allow_auto else tuple(UNIT_SCALE)
    if not isinstance(units, str) or units not in allowed:
        raise DatasetError(f"{what}: unknown units {units!r}; expected one of {', '.join(allowed)}")
    return units


def extent(mesh) -> float:
    """Largest bounding-box side [m] of the vertices faces use (all vertices without faces); nan if
    there are none or they are not finite."""
    v, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
    if len(f) and f.min() >= 0 and f.max() < len(v):
        v = v[np.unique(f)]
    if len(v) == 0 or not np.all(np.isfinite(v)):
        return float("nan")
    return float(np.max(np.ptp(v, axis=0)))


def pick_units(raw_extent: float) -> str | None:
    """The unit (m, cm or mm) under which an object whose largest side reads ``raw_extent`` in its
    file is most plausible: inside ``PLAUSIBLE_EXTENT_M`` and closest to ``TYPICAL_EXTENT_M`` on a log
    scale (so 0.02-1 reads as m, 1-31.6 as cm, beyond as mm). None if no unit makes it plausible.
    cm and mm differ by 10x only: a 20 mm object stored in mm is read as 20 cm."""
    if not (math.isfinite(raw_extent) and raw_extent > 0):
        return None
    lo, hi = PLAUSIBLE_EXTENT_M
    best = None
    for unit, scale in UNIT_SCALE.items():
        e = raw_extent * scale
        if lo <= e <= hi:
            d = abs(math.log10(e / TYPICAL_EXTENT_M))
            if best is None or d < best[0]:
                best = (d, unit)
    return None if best is None else best[1]


def size_flag(mesh, units: str, role: str) -> str | None:
    """A row flag when the size of ``mesh`` (metres, read from its file under ``units``) is implausible
    for a household object: ``<role>_size_implausible_suggest_<unit>`` naming the unit that makes it
    plausible (:func:`pick_units`), or ``<role>_size_implausible`` when none does. None if plausible
    (or empty / non-finite: those are statuses, not flags)."""
    e = extent(mesh)
    if not (math.isfinite(e) and e > 0):
        return None
    lo, hi = PLAUSIBLE_EXTENT_M
    if lo <= e <= hi:
        return None
    scale = UNIT_SCALE.get(units, 1.0)
    better = pick_units(e / scale)
    return f"{role}_size_implausible" + (f"_suggest_{better}" if better and better != units else "")


def size_message(mesh, units: str, what: str) -> str | None:
    """The sentence behind :func:`size_flag` (for logs and summaries), or None."""
    flag = size_flag(mesh, units, "x")
    if flag is None:
        return None
    e = extent(mesh)
    hint = flag.rpartition("_suggest_")[2] if "_suggest_" in flag else None
    return (f"{what}: largest extent {e:.4g} m is implausible for a household object with units={units!r}"
            + (f"; the file is probably in {hint} (units={hint})" if hint else ""))


# ----------------------------------------------------------------------------- poses and cameras

def _array(value: Any, shape: tuple[int, ...], what: str) -> np.ndarray:
    if value is None:
        raise DatasetError(f"{what}: missing")
    try:
        arr = np.asarray(value, np.float64)
    except (TypeError, ValueError) as exc:
        raise DatasetError(f"{what}: not a numeric array ({exc})") from exc
    if arr.shape != shape:
        raise DatasetError(f"{what}: expected shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise DatasetError(f"{what}: {int((~np.isfinite(arr)).sum())} entries are NaN or infinite")
    return arr


def check_rotation(R: Any, what: str, tol: float = POSE_TOL) -> np.ndarray:
    """``R [3, 3]`` if it is a proper rotation (finite, ``|R^T R - I| <= tol``, ``|det R - 1| <= tol``);
    else a ``DatasetError`` that says which test failed (scale and shear show as det != 1)."""
    R = _array(R, (3, 3), what)
    det = float(np.linalg.det(R))
    orth = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if det < 0:
        raise DatasetError(f"{what}: rotation is a reflection (det(R) = {det:.6g}, must be +1)")
    if orth > tol or abs(det - 1.0) > tol:
        raise DatasetError(f"{what}: rotation is not orthonormal (det(R) = {det:.6g}, max |R^T R - I| = "
                           f"{orth:.3g}, tolerance {tol:g}): a scale or shear is not a rigid pose")
    return R


def check_pose(T: Any, what: str, tol: float = POSE_TOL) -> np.ndarray:
    """``T [4, 4]`` (float64 copy) if it is a rigid transform: finite, last row ``[0, 0, 0, 1]`` and a
    proper rotation block (:func:`check_rotation`). ``what`` names the pose in the error (scene and
    object)."""
    T = _array(T, (4, 4), what)
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise DatasetError(f"{what}: last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    check_rotation(T[:3, :3], what, tol)
    return T.copy()


def check_image_size(size: Any, what: str) -> tuple[int, int]:
    """``(width, height)`` as positive integers (at most 100000 px)."""
    if size is None:
        raise DatasetError(f"{what}: missing")
    try:
        arr = np.asarray(size, np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise DatasetError(f"{what}: image_size must be [width, height], got {size!r}") from exc
    if arr.shape != (2,) or not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr)) \
            or np.any(arr < 1) or np.any(arr > 100000):
        raise DatasetError(f"{what}: image_size must be two positive integers [width, height], got {size!r}")
    return int(arr[0]), int(arr[1])


def check_intrinsics(K: Any, image_size: tuple[int, int] | None, what: str) -> np.ndarray:
    """``K [3, 3]`` if it is a pinhole matrix: finite, ``fx, fy > 0``, ``K[1, 0] = K[2, 0] = K[2, 1] = 0``,
    ``K[2, 2] = 1``, and with ``image_size = (w, h)`` the principal point inside ``[0, w] x [0, h]``."""
    K = _array(K, (3, 3), what)
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise DatasetError(f"{what}: focal lengths must be positive, got fx={K[0, 0]:g}, fy={K[1, 1]:g}")
    if not np.allclose([K[1, 0], K[2, 0], K[2, 1], K[2, 2]], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise DatasetError(f"{what}: not a pinhole matrix (expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]]), "
                           f"got {K.tolist()}")
    if image_size is not None:
        w, h = image_size
        if not (0.0 <= K[0, 2] <= w and 0.0 <= K[1, 2] <= h):
            raise DatasetError(f"{what}: principal point ({K[0, 2]:g}, {K[1, 2]:g}) lies outside the "
                               f"{w}x{h} image")
    return K


def check_up(up: Any, what: str) -> np.ndarray:
    """``up [3]`` normalised to unit length; a ``DatasetError`` if it is not finite or (near) zero."""
    u = _array(up, (3,), what)
    n = float(np.linalg.norm(u))
    if not (math.isfinite(n) and n > 1e-12):
        raise DatasetError(f"{what}: up vector {u.tolist()} has no direction (norm {n:g})")
    u = u / n
    if not abs(float(np.linalg.norm(u)) - 1.0) < 1e-9:
        raise DatasetError(f"{what}: up vector {up!r} cannot be normalised")
    return u


# ----------------------------------------------------------------------------- summary

def units_summary(objects) -> str:
    """Markdown lines for ``summary.md`` naming every object whose size flag fired, with the likely
    unit and the setting that fixes it ('' when none fired). ``objects``: the results table
    (``pandas.DataFrame`` with ``model``, ``object_id``, ``flags`` and, where present, the
    ``gt_units``/``rec_units`` columns of :func:`mesh_columns`)."""
    if objects is None or len(objects) == 0 or "flags" not in objects:
        return ""
    lines: dict[tuple, str] = {}
    for _, r in objects.iterrows():
        for flag in str(r.get("flags") or "").split(","):
            if "_size_implausible" not in flag:
                continue
            role = flag.split("_", 1)[0]
            hint = flag.rpartition("_suggest_")[2] if "_suggest_" in flag else None
            declared = r.get(f"{role}_units")
            declared = declared if isinstance(declared, str) and declared else "m"
            who = (f"ground truth `{r['object_id']}`" if role == "gt"
                   else f"model `{r.get('model')}` reconstruction of `{r['object_id']}`")
            setting = "`units` in scenes.json or `dataset.units`" if role == "gt" else \
                "`units` in recon/<model>/model.json or `model.units`"
            key = (role, r.get("model") if role == "rec" else None, r["object_id"])
            lines[key] = (f"- {who}: implausible size under units={declared}"
                          + (f"; probably {hint} (set {setting}={hint}, or units=auto)" if hint else
                             "; no unit makes it plausible"))
    if not lines:
        return ""
    return "**Units.** Objects whose size is implausible for their declared unit:\n" + "\n".join(
        lines[k] for k in sorted(lines, key=str)) + "\n"
