"""Host-side checks of loaded inputs: can a mesh be scored, and what is worth flagging.

``STATUSES`` is the one vocabulary of the ``status`` column (README's table is tested against it)."""
from __future__ import annotations

import numpy as np
import trimesh

# Failure kinds of the ``status`` column (``ok`` otherwise).
STATUSES = ("ok", "missing_recon", "unreadable", "empty_mesh", "nan_vertices", "zero_area",
            "bad_gt", "recon_error", "numerical_error")


def mesh_problem(mesh: trimesh.Trimesh) -> tuple[str, str] | None:
    """(status, reason) if the mesh cannot be scored, else None."""
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    if len(v) == 0 or len(f) == 0:
        return "empty_mesh", f"mesh has {len(v)} vertices and {len(f)} faces"
    if not np.all(np.isfinite(v)):
        return "nan_vertices", f"{int((~np.isfinite(v).all(1)).sum())} of {len(v)} vertices are NaN or infinite"
    if f.min() < 0 or f.max() >= len(v):
        return "unreadable", "face indices out of range"
    area = float(np.asarray(mesh.area_faces).sum())
    if not area > 0:
        return "zero_area", "total surface area is zero (degenerate faces only)"
    return None


def mesh_flags(mesh: trimesh.Trimesh, role: str) -> list[str]:
    """Non-fatal observations recorded with the row (e.g. ``rec_not_watertight``)."""
    flags = []
    if not mesh.is_watertight:
        flags.append(f"{role}_not_watertight")
    n_comp = int(mesh.body_count)
    if n_comp != 1:
        flags.append(f"{role}_components_{n_comp}")
    return flags
