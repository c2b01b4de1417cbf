"""Memory-aware batch size per launch, and the device mesh the batch axis shards over.

``resolve_batch_size("auto", d1_cfg, n_items)`` picks the number of samples per ``score_kernel``
launch from the accelerator's free memory (``device.memory_stats()``: ``bytes_limit -
bytes_in_use``, summed over the local devices the batch shards over) and a conservative model of one
item's working set (``d1_bytes_per_item``), so a full dataset runs without out-of-memory on a 78 GB
card and on a laptop GPU alike. Without ``n_items`` it is the largest power of two that fits; with it,
the work is split into as few launches as fit, evened out (a multiple of 8, so few distinct shapes)
so the last launch is not mostly padding. Always a multiple of the local device count (the batch
axis shards evenly) and at most ``max_batch``.
On a CPU (no memory stats; the k-d tree path scores item by item) it is ``cpu_batch``.
"""
from __future__ import annotations

import math

import jax

# bytes per (start x source point) live in one ICP step: idx (2 x int32), moved, gathered target,
# difference (3 x float32 x 3), plus XLA temporaries
_ICP_BYTES = 4 * 2 + 12 * 3 + 16
_SAFETY = 2.0


def _bounded_bytes(starts: int, block: int, n: int) -> int:
    """The exhaustive device engine's bounded search (``geometry.nn_bounded``): per launch block of
    ``block`` starts a [programs, tiles] list with its box test and prefix sum (~16 bytes an entry), and
    with certified re-use (``align.PALLAS_CERTIFY``) the memo of every start's points (position and
    bound, 16 bytes a point)."""
    from .geometry import align as A
    from .geometry import nn_bounded as NB

    if not A.PALLAS_BOUNDED:
        return 0
    per_start = -(-n // NB.BLOCK_Q) * NB.BLOCK_Q
    lists = block * per_start // NB.BLOCK_Q * -(-n // NB.BLOCK_R) * 16
    return lists + (starts * per_start * 16 if A.PALLAS_CERTIFY else 0)


def d1_bytes_per_item(cfg) -> int:
    """Peak device bytes of one item of ``accuracy.score_kernel`` (a ``D1Config``): the largest ICP
    stage (starts in x source points x ``_ICP_BYTES``), the brute-force distance tile when the
    neighbour search is the tiled XLA one (``tile x n_target`` float32), the bounded Pallas search's
    tile lists and certificate memo in the exhaustive engine (``_bounded_bytes``), the samples, times a
    2x safety factor."""
    from .geometry.nn import traced_method

    a = cfg.align
    n = cfg.n_points
    nn = traced_method(a.nn_method)
    s_in = a.n_starts
    peak = 0
    for st in a.stages:
        ns = n if st.n_source in (0,) or st.n_source >= n else st.n_source
        nt = n if st.n_target in (0,) or st.n_target >= n else st.n_target
        b = s_in * ns * _ICP_BYTES
        if nn == "brute":
            b += min(a.tile, s_in * ns) * nt * 4 * 2
        peak = max(peak, b)
        s_in = min(st.keep, s_in)
    if nn == "pallas" and a.engine_resolved() == "exhaustive":
        peak += _bounded_bytes(a.n_starts, min(a.block, a.n_starts), n)
    samples = 2 * n * 3 * 4 * 4  # points + normals of both clouds, and copies
    chamfer = (min(a.tile, n) * n * 4 * 2) if nn == "brute" else 4 * n * 8
    return int(_SAFETY * (max(peak, chamfer) + samples))


def free_device_bytes(devices=None, stats: list[dict] | None = None) -> int | None:
    """Free bytes summed over ``devices`` (default: the local devices), from ``memory_stats()``
    (or the given ``stats`` dicts, for tests); None when a device reports no statistics (CPU)."""
    if stats is None:
        devices = list(devices) if devices is not None else jax.local_devices()
        stats = [d.memory_stats() for d in devices]
    total = 0
    for st in stats:
        if not st or "bytes_limit" not in st:
            return None
        total += max(int(st["bytes_limit"]) - int(st.get("bytes_in_use", 0)), 0)
    return total


def auto_batch_size(cfg, n_items: int | None = None, *, devices=None, stats: list[dict] | None = None,
                    memory_fraction: float = 0.6, max_batch: int = 256, cpu_batch: int = 4) -> int:
    """Samples per launch for a ``D1Config`` ``cfg`` (see module docstring). ``stats``: fake
    ``memory_stats()`` dicts, one per device (tests); ``memory_fraction`` of the free memory is
    planned for, the rest left to XLA's workspace and fragmentation."""
    if stats is None:
        devices = list(devices) if devices is not None else jax.local_devices()
    n_dev = len(stats) if stats is not None else len(devices)
    free = free_device_bytes(devices, stats)
    if free is None:  # CPU: item-by-item host loop; a small batch only amortises dispatch
        b = cpu_batch
    else:
        b = int(free * memory_fraction // d1_bytes_per_item(cfg))
    b = 2 ** int(math.floor(math.log2(max(1, min(b, max_batch)))))  # what fits, a power of two
    unit = max(n_dev, 1)
    if n_items is not None and n_items > 0:
        # as few launches as fit, evened out so the last one is not mostly padding, rounded up to a
        # multiple of 8 (few distinct shapes) and of the device count
        launches = math.ceil(n_items / b)
        even = math.ceil(n_items / launches)
        step = 8 * unit // math.gcd(8, unit) if even > 8 else unit
        b = min(max(b, unit), math.ceil(even / step) * step) if even > 1 else unit
    if n_dev > 1:
        b = max(n_dev, (b // n_dev) * n_dev)
    return b


def resolve_batch_size(value, cfg, n_items: int | None = None, **kw) -> int:
    """The runner's ``batch_size`` config value: a positive int as given, or ``"auto"``."""
    if isinstance(value, str) and value.strip().lower() == "auto":
        return auto_batch_size(cfg, n_items, **kw)
    b = int(value)
    if b < 1:
        raise ValueError(f"batch_size must be >= 1 or 'auto', got {value!r}")
    return b


def batch_mesh(devices=None):
    """A 1-D ``jax.sharding.Mesh`` named ("batch",) over the local devices (None with one device)."""
    devices = list(devices) if devices is not None else jax.local_devices()
    if len(devices) < 2:
        return None
    import numpy as np
    from jax.sharding import Mesh

    return Mesh(np.array(devices), ("batch",))



