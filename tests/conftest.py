"""Shared fixtures: the real meshes in ../shared/data (tests skip when it is absent)."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
sys.path.insert(0, str(Path(__file__).resolve().parent))  # tests/reference.py


def ycb_mesh_path(name: str) -> Path:
    return SHARED / "ycb_models" / name / "nontextured.ply"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED.is_dir():
        pytest.skip("../shared/data not present")
    return SHARED


@pytest.fixture(scope="session")
def ycb(shared_data):
    """Loader of real YCB google_16k meshes by name (cached)."""
    import trimesh

    cache = {}

    def load(name: str):
        if name not in cache:
            cache[name] = trimesh.load(ycb_mesh_path(name), process=False)
        return cache[name]

    return load


@pytest.fixture(autouse=True, scope="module")
def _release_memory_between_modules():
    """Free compiled executables and dead arrays after each test module: an xdist worker runs many
    modules in one process, and their jit caches (with captured constants) would otherwise pile up
    (one worker reached 16 GB of the CI machine's 24 and was OOM-killed)."""
    yield
    import gc

    import jax

    jax.clear_caches()
    gc.collect()
