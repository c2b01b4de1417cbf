"""The project's exception types (the bottom of the import graph: nothing here imports jaxeval)."""
from __future__ import annotations


class ConfigError(ValueError):
    """A configuration that cannot work; raised before any work starts (the CLI exits with code 2)."""


class DatasetError(ValueError):
    """A dataset or config that cannot work (missing root, unknown format, invalid pose); raised early
    and clearly, naming the scene and object where there is one."""


class StoreError(RuntimeError):
    """A run directory that cannot be resumed or merged safely."""
