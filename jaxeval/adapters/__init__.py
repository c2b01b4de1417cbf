"""Reconstruction models in the loop: the adapter protocol, honest timing, a weight-free RGB-D
baseline, an inline ``ReconSource`` and the ``jaxeval reconstruct`` step (README "D5 efficiency")."""
from .protocol import AdapterOutputError, Reconstruction, View, load_adapter, validate_output, view_from_scene

__all__ = ["AdapterOutputError", "Reconstruction", "View", "load_adapter", "validate_output", "view_from_scene"]
