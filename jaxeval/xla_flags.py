"""Process-level XLA options, set before the first computation initialises JAX's backends.

One option today: ``--xla_cpu_use_fusion_emitters=false`` (XLA's older CPU fusion code generator).
Measured on the 2-core CPU box in back-to-back pairs (session 11, PERFORMANCE.md): the tilt-gradient
test's XLA compile 22 -> 14 s; a fresh-clone ``bash .ci/run`` 10:19 -> 8:14; the default ``jaxeval``
run cold 2:38 -> 2:14 and 2:31 -> 2:07 with every verdict equal (a third pair, while the box slowed,
2:45 -> 2:52); but a compute-bound XLA kernel, the tiled brute-force Chamfer (``bench chamfer
--pairs 8``), runs 1.9x slower. So it suits compile-bound work (the quick profile, the
tests), not long compute-bound CPU runs (``profile=paper`` turns it off).

XLA aborts the process on an unknown flag, so the option is only added for jaxlib versions where it
was checked to exist (``VERIFIED``); any other version runs with XLA's defaults. jaxlib 0.11.2 (the
GPU machine's, session 11) has dropped it ("Unknown flag in XLA_FLAGS"), so there this is a no-op. Flags already in
``XLA_FLAGS`` always win. Only the CPU backend reads the option (on a GPU machine it affects the few
host-side CPU compiles).
"""
from __future__ import annotations

import logging
import os
from importlib import metadata

log = logging.getLogger(__name__)

FAST_COMPILE_FLAG = "--xla_cpu_use_fusion_emitters=false"
VERIFIED = ("0.10.",)  # jaxlib versions whose XLA knows the flag: 0.10.2 here; 0.11.2 (the H100 machine) aborts on it


def _jaxlib_version() -> str:
    try:
        return metadata.version("jaxlib")
    except metadata.PackageNotFoundError:
        return ""


def _backends_started() -> bool:
    import sys

    xb = sys.modules.get("jax._src.xla_bridge")  # not imported yet: nothing can have started
    return bool(xb is not None and xb.backends_are_initialized())


def cpu_fast_compile(enabled: bool = True) -> bool:
    """Add ``FAST_COMPILE_FLAG`` to ``XLA_FLAGS`` when ``enabled``, no XLA_FLAGS entry names the option,
    the installed jaxlib is ``VERIFIED`` and no JAX backend has started yet (XLA reads the variable
    once). Returns whether the option is in effect for this process's (future) backends."""
    flags = os.environ.get("XLA_FLAGS", "")
    name = FAST_COMPILE_FLAG.split("=")[0]
    if name in flags:
        return FAST_COMPILE_FLAG in flags
    if not enabled:
        return False
    if not _jaxlib_version().startswith(VERIFIED):
        log.debug("jaxlib %s: XLA's default CPU code generator kept", _jaxlib_version() or "(none)")
        return False
    if _backends_started():
        log.info("xla_cpu_fast_compile: JAX's backend already started in this process; XLA flags unchanged")
        return False
    os.environ["XLA_FLAGS"] = (flags + " " + FAST_COMPILE_FLAG).strip()
    return True
