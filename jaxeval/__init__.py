"""jaxeval: is this single-view mesh reconstruction good enough to drop into a physics simulator?

Public API (batched, jittable): ``sample_surface``, ``chamfer``, ``align``; padded pytrees
``PointBatch`` and ``MeshBatch`` with host builders ``mesh_batch`` / ``point_batch``.
"""
from .api import align, chamfer, sample_surface
from .geometry.align import AlignConfig, Alignment, Stage
from .types import MeshBatch, PointBatch, mesh_batch, point_batch

__version__ = "0.1.0"
__all__ = ["align", "chamfer", "sample_surface", "AlignConfig", "Alignment", "Stage", "MeshBatch",
           "PointBatch", "mesh_batch", "point_batch"]
