"""jaxeval: is this single-view mesh reconstruction good enough to drop into a physics simulator?

Public API (batched, jittable): ``sample_surface``, ``chamfer``, ``align`` (D1); ``render`` /
``render_scenes`` (z-buffer depth, instance and face ids) and ``backproject``; ``tilt_loss`` with
``make_tilt_problem`` (a differentiable short-horizon D3 loss, MJX; imported on first use);
padded pytrees ``PointBatch`` and ``MeshBatch`` with host builders ``mesh_batch`` / ``point_batch``.
"""
from .api import align, chamfer, sample_surface
from .geometry.align import AlignConfig, Alignment, Stage
from .geometry.render import backproject, render, render_scenes
from .types import MeshBatch, PointBatch, mesh_batch, point_batch

__version__ = "0.1.0"
__all__ = ["align", "chamfer", "sample_surface", "AlignConfig", "Alignment", "Stage", "MeshBatch",
           "PointBatch", "mesh_batch", "point_batch", "render", "render_scenes", "backproject",
           "tilt_loss", "make_tilt_problem"]


def __getattr__(name):  # lazy: `import jaxeval` stays free of MuJoCo
    if name in ("tilt_loss", "make_tilt_problem"):
        from .physics import loss

        return getattr(loss, name)
    raise AttributeError(f"module 'jaxeval' has no attribute {name!r}")
