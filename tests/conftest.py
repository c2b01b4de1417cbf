"""Shared fixtures: the real meshes in ../shared/data (tests skip when it is absent)."""
from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest


def _one_core_per_worker() -> None:
    """The CI box has 2 cores and `.ci/run` starts 2 xdist workers: each worker's process gets one
    core, so its thread pools are kept to one thread (set before jax and pykdtree load; an explicit
    environment wins). Measured on test_occlusion + test_physics under load 3: 184 s wall / 168 s
    user with the libraries' defaults, 155 s / 139 s with pykdtree's OpenMP (OMP_NUM_THREADS) and
    XLA's Eigen pool single-threaded: oversubscribed pools spin instead of working. The numba host
    engine already runs small launches on one thread (``align._host_threads``)."""
    import os

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_multi_thread_eigen" not in flags:
        os.environ["XLA_FLAGS"] = (flags + " --xla_cpu_multi_thread_eigen=false").strip()


def _fast_cpu_compiles() -> None:
    """The tests are compile-bound (~40% of their time is XLA compiling): XLA's older CPU code
    generator compiles ~30% faster (jaxeval/xla_flags.py, as the quick-profile CLI uses it). Inherited
    by the CLI runs the tests start. ``JAXEVAL_TEST_XLA_DEFAULTS=1`` keeps XLA's defaults."""
    import os

    if os.environ.get("JAXEVAL_TEST_XLA_DEFAULTS") != "1":
        from jaxeval.xla_flags import cpu_fast_compile

        cpu_fast_compile(True)


_one_core_per_worker()
_fast_cpu_compiles()
ROOT = Path(__file__).resolve().parents[1]
# ``JAXEVAL_SHARED_DATA`` points the tests at another copy of ../shared/data (the device machine has no
# ../shared: jaxeval/bench/device_runs/run_o.sh writes the packed YCB meshes there as PLY).
SHARED = Path(os.environ.get("JAXEVAL_SHARED_DATA", ROOT.parent / "shared" / "data"))
sys.path.insert(0, str(Path(__file__).resolve().parent))  # tests/reference.py


MIN_COMPILE_ENV = "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"


def _persistent_jit_cache() -> None:
    """One on-disk XLA compilation cache for the whole test run, shared by the xdist workers and kept
    across modules (``_release_memory_between_modules`` clears the in-memory caches; a recompile then
    loads from disk instead of compiling again). ``JAXEVAL_TEST_JIT_CACHE`` overrides the folder.
    Every program is kept, however small (the environment variable, so the CLI runs the tests start
    inherit it: ``app.use_compile_cache``): an eager op or a small jitted glue program compiles in
    40-75 ms on this box and loads from the cache in ~18 ms, and each module (after ``clear_caches``),
    each worker and each subprocess would otherwise compile the same few hundred again."""
    import os

    os.environ.setdefault(MIN_COMPILE_ENV, "0")

    import jax

    path = os.environ.get("JAXEVAL_TEST_JIT_CACHE", str(ROOT / ".cache" / "jax-tests"))
    Path(path).mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(os.environ[MIN_COMPILE_ENV]))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


_persistent_jit_cache()


def _compile_log() -> None:
    """Opt-in (``JAXEVAL_TEST_COMPILE_LOG=DIR``): one JSON line per test phase in DIR/<worker>.jsonl with
    its wall time and the seconds JAX spent tracing, lowering and compiling (jax.monitoring events), to
    tell compile-bound tests from compute-bound ones."""
    import os

    out = os.environ.get("JAXEVAL_TEST_COMPILE_LOG")
    if not out:
        return
    import collections
    import json
    import time

    from jax import monitoring

    acc = collections.Counter()
    monitoring.register_event_duration_secs_listener(lambda event, duration, **kw: acc.__setitem__(event, acc[event] + duration))
    path = Path(out) / f"{os.environ.get('PYTEST_XDIST_WORKER', 'main')}.jsonl"
    path.parent.mkdir(parents=True, exist_ok=True)

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_protocol(item, nextitem):
        acc.clear()
        t0 = time.perf_counter()
        yield
        row = {"test": item.nodeid, "wall_s": round(time.perf_counter() - t0, 3)}
        row.update({k.rsplit("/", 1)[-1]: round(v, 3) for k, v in acc.items()})
        with path.open("a") as f:
            f.write(json.dumps(row) + "\n")

    globals()["pytest_runtest_protocol"] = pytest_runtest_protocol


_compile_log()


def ycb_mesh_path(name: str) -> Path:
    return SHARED / "ycb_models" / name / "nontextured.ply"


# Test modules by measured cost, heaviest first (seconds summed over each module's tests in a fresh-clone
# `.ci/run --durations`, session 7). xdist's `--dist loadfile` hands whole modules to its workers in
# collection order (`.ci/run` passes `--no-loadscope-reorder`, which keeps that order instead of sorting
# by test count), so starting the long modules first keeps one long module from running alone at the end.
HEAVY_FIRST = ["test_scene_runner", "test_occlusion", "test_collision", "test_physics", "test_masked_exact",
               "test_runner", "test_accuracy", "test_grasp", "test_align_exact", "test_scenes", "test_scene_level",
               "test_grid_nn", "test_geometry", "test_visibility", "test_stability", "test_resume", "test_notebooks",
               "test_report"]


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
    order = {item: n for n, item in enumerate(items)}
    items.sort(key=lambda it: (rank.get(Path(str(it.fspath)).stem, len(rank)), order[it]))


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
