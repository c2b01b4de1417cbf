"""The house's walls: no import cycle anywhere in jaxeval/, and kernel modules (pure jitted
functions over padded arrays) import no host-side library or orchestration module."""
from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "jaxeval"
# kernel modules: geometry and physics kernels, and the device-side layouts and launch packing that
# feed them (padded pytrees, canonical MJX leaves, D2's winding-kernel launches)
KERNELS = ["geometry/sampling.py", "geometry/chamfer.py", "geometry/rotations.py", "geometry/winding.py",
           "geometry/render.py", "geometry/nn_pallas.py", "geometry/masked_kernels.py", "physics/rollout.py", "physics/leaves.py",
           "physics/sim_config.py", "metrics/collision_kernels.py", "types.py"]
# host modules: trimesh / FCL / manifold3d work and MuJoCo model building, which no kernel module imports
HOST = ["physics/mjx_model.py", "physics/mass.py", "physics/rollout_host.py", "metrics/collision_host.py", "metrics/fcl_pool.py"]
HOST_ONLY = ("trimesh", "pandas", "pyarrow", "hydra", "omegaconf", "fcl", "manifold3d", "tqdm", "jaxeval.runner",
             "jaxeval.app", "jaxeval.store", "jaxeval.prepare", "jaxeval.datasets", "jaxeval.report",
             "jaxeval.metrics")
# plugin modules whose host work and kernel calls live in their own modules (above): no host library, no JAX
THIN_PLUGINS = {"metrics/collision.py": ("trimesh", "fcl", "manifold3d", "jax")}


def _module(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path) -> set[str]:
    """Modules imported at module level (function-level lazy imports do not form load-time cycles)."""
    tree = ast.parse(path.read_text())
    mod = _module(path)
    pkg = mod if path.name == "__init__.py" else mod.rsplit(".", 1)[0]
    out = set()
    for node in tree.body:
        nodes = [node]
        if isinstance(node, (ast.If, ast.Try)):
            nodes = list(ast.walk(node))
        for n in nodes:
            if isinstance(n, ast.Import):
                out.update(a.name for a in n.names)
            elif isinstance(n, ast.ImportFrom):
                if n.level:
                    base = pkg.split(".")
                    base = base[:len(base) - (n.level - 1)]
                    target = ".".join(base + ([n.module] if n.module else []))
                else:
                    target = n.module or ""
                out.add(target)
                for a in n.names:  # "from . import x" imports a submodule
                    out.add(f"{target}.{a.name}")
    return out


def _graph() -> dict[str, set[str]]:
    mods = {_module(p): p for p in PKG.rglob("*.py")}
    graph = {}
    for m, p in mods.items():
        graph[m] = {i for i in _imports(p) if i in mods and i != m}
    return graph


def test_no_import_cycles():
    graph = _graph()
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(n):] + [n]))
            if n not in state:
                visit(n)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)


def test_kernel_modules_import_no_host_code():
    host = HOST_ONLY + tuple(_module(PKG / rel) for rel in HOST)
    for rel in KERNELS + HOST:
        assert (PKG / rel).is_file(), f"{rel} is listed in tests/test_imports.py but does not exist"
    for rel in KERNELS:
        bad = sorted(i for i in _imports(PKG / rel) if i.startswith(host))
        assert not bad, f"{rel} imports host-side modules {bad}"


def test_thin_plugins_leave_host_work_and_kernels_to_their_modules():
    for rel, banned in THIN_PLUGINS.items():
        bad = sorted(i for i in _imports(PKG / rel) if i.split(".")[0] in banned)
        assert not bad, f"{rel} imports {bad}"


def test_bottom_modules_import_nothing_of_jaxeval():
    for rel in ("errors.py", "config.py", "stats.py"):
        got = {i for i in _imports(PKG / rel) if i.startswith("jaxeval") and not i.startswith("jaxeval.errors")}
        assert not got, (rel, got)


def test_importing_jaxeval_starts_no_jax_backend():
    """No module computes at import time (e.g. a module-level ``jnp.array``): XLA reads XLA_FLAGS when
    the first computation starts a backend, and the CLI sets ``xla_cpu_fast_compile`` after importing
    (jaxeval/xla_flags.py). A fresh interpreter imports every module, then checks."""
    import subprocess
    import sys

    mods = sorted(m for m in _graph() if not m.endswith("__main__") and ".bench.device_runs" not in m)
    code = ("import importlib, sys\n"
            f"for m in {mods!r}:\n"
            "    try:\n        importlib.import_module(m)\n"
            "    except ImportError as e:\n        print('skip', m, e)\n"
            "from jax._src import xla_bridge as xb\n"
            "print('BACKENDS', xb.backends_are_initialized())\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "BACKENDS False" in out.stdout, out.stdout[-2000:]


def test_cpu_fast_compile_flag(monkeypatch):
    """The option is added once, never over a user's own setting of it, and only for verified jaxlibs."""
    from jaxeval import xla_flags as X

    monkeypatch.setattr(X, "_backends_started", lambda: False)
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")
    monkeypatch.setattr(X, "_jaxlib_version", lambda: "0.10.2")
    assert X.cpu_fast_compile(True)
    assert X.cpu_fast_compile(True)  # idempotent
    import os

    assert os.environ["XLA_FLAGS"].count("xla_cpu_use_fusion_emitters") == 1
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=true")
    assert not X.cpu_fast_compile(True) and os.environ["XLA_FLAGS"] == "--xla_cpu_use_fusion_emitters=true"
    monkeypatch.setenv("XLA_FLAGS", "")
    assert not X.cpu_fast_compile(False) and os.environ["XLA_FLAGS"] == ""
    monkeypatch.setattr(X, "_jaxlib_version", lambda: "0.99.0")
    assert not X.cpu_fast_compile(True) and os.environ["XLA_FLAGS"] == ""
    monkeypatch.setattr(X, "_jaxlib_version", lambda: "0.11.2")  # its XLA aborts on the flag (H100 machine)
    assert not X.cpu_fast_compile(True) and os.environ["XLA_FLAGS"] == ""
    monkeypatch.setattr(X, "_jaxlib_version", lambda: "0.10.2")
    monkeypatch.setattr(X, "_backends_started", lambda: True)
    assert not X.cpu_fast_compile(True) and os.environ["XLA_FLAGS"] == ""
