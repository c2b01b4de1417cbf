"""Third-party noise kept out of the console and ``app.log``, precisely (nothing else is muted).

Where each message comes from (jax 0.8 / mujoco 3.x as installed):

- ``Unable to initialize backend 'tpu': ...``: ``logging`` record of the logger
  ``jax._src.xla_bridge`` (INFO) when JAX probes its backends and libtpu is absent;
- ``Failed to import warp: ...`` and ``Failed to import mujoco_warp: ...``: ``print()`` to stdout
  in ``mujoco/mjx/warp/__init__.py`` at import time when the optional ``warp`` package is missing;
- ``Using JAX default device: ...``: ``logging.info`` on the *root* logger (module-level call) in
  ``mujoco/mjx/_src/io.py`` each time ``mjx.put_model`` picks the default device.

The two logging records are dropped by filters on the logger that creates them (so they never reach
any handler, whichever handlers the app installs later); the prints are captured while
``mujoco.mjx.warp`` is imported and only those lines are dropped (other output is passed through).
Each dropped message is kept once at DEBUG on the ``jaxeval`` logger.
"""
from __future__ import annotations

import contextlib
import importlib.abc
import importlib.machinery
import io
import logging
import sys

log = logging.getLogger("jaxeval")

_PRINTS = ("Failed to import warp:", "Failed to import mujoco_warp:")
_WARP_MODULE = "mujoco.mjx.warp"
_seen: set[str] = set()


class _DropFilter(logging.Filter):
    """Drops records whose message starts with ``prefix`` (and, optionally, come from ``path_part``)."""

    def __init__(self, prefix: str, path_part: str | None = None) -> None:
        super().__init__()
        self.prefix, self.path_part = prefix, path_part

    def filter(self, record: logging.LogRecord) -> bool:
        if self.path_part is not None and self.path_part not in record.pathname.replace("\\", "/"):
            return True
        try:
            msg = record.getMessage()
        except Exception:
            return True
        if msg.startswith(self.prefix):
            _note(msg)
            return False
        return True


def _note(msg: str) -> None:
    key = msg.split(":", 1)[0]
    if key not in _seen:
        _seen.add(key)
        log.debug("third-party message filtered: %s", msg)


def _filtered_print_lines(text: str) -> str:
    keep = []
    for line in text.splitlines(keepends=True):
        if line.startswith(_PRINTS):
            _note(line.rstrip())
        else:
            keep.append(line)
    return "".join(keep)


class _QuietLoader(importlib.abc.Loader):
    """Runs the wrapped loader with stdout captured; passes through all but the known lines."""

    def __init__(self, inner: importlib.abc.Loader) -> None:
        self.inner = inner

    def create_module(self, spec):
        return self.inner.create_module(spec)

    def exec_module(self, module) -> None:
        buf = io.StringIO()
        try:
            with contextlib.redirect_stdout(buf):
                self.inner.exec_module(module)
        finally:
            rest = _filtered_print_lines(buf.getvalue())
            if rest:
                sys.stdout.write(rest)


class _QuietFinder(importlib.abc.MetaPathFinder):
    """Wraps the loader of ``mujoco.mjx.warp`` only."""

    def find_spec(self, fullname, path, target=None):
        if fullname != _WARP_MODULE:
            return None
        spec = importlib.machinery.PathFinder.find_spec(fullname, path)
        if spec is not None and spec.loader is not None and not isinstance(spec.loader, _QuietLoader):
            spec.loader = _QuietLoader(spec.loader)
        return spec


_FILTERS = (
    ("jax._src.xla_bridge", _DropFilter("Unable to initialize backend 'tpu'")),
    ("", _DropFilter("Using JAX default device", path_part="mujoco/mjx/")),  # root logger
)


def quiet_third_party() -> None:
    """Install the filters described in the module docstring (idempotent; call before logging is
    configured or after, and before the first ``import mujoco.mjx`` for the warp lines)."""
    for name, flt in _FILTERS:
        lg = logging.getLogger(name)
        if flt not in lg.filters:
            lg.addFilter(flt)
    if _WARP_MODULE not in sys.modules and not any(isinstance(f, _QuietFinder) for f in sys.meta_path):
        sys.meta_path.insert(0, _QuietFinder())
