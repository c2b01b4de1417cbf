"""Memory-aware batch size (jaxeval.batching) from fake device memory statistics."""
from __future__ import annotations

import dataclasses

import pytest

from jaxeval import batching
from jaxeval.geometry.align import AlignConfig
from jaxeval.metrics.accuracy import D1Config

GB = 2 ** 30
GPU = dataclasses.replace(D1Config(), align=AlignConfig.coarse_to_fine(nn_method="pallas"))  # the pruned schedule


def card(total_gb: float, used_gb: float = 0.0) -> dict:
    return {"bytes_limit": int(total_gb * GB), "bytes_in_use": int(used_gb * GB), "peak_bytes_in_use": 0}


def test_bigger_card_bigger_batch_and_it_fits():
    per_item = batching.d1_bytes_per_item(GPU)
    assert 10 * 2 ** 20 < per_item < 2 * GB  # protocol size: tens to hundreds of MB per item
    h100 = batching.auto_batch_size(GPU, stats=[card(78)])
    laptop = batching.auto_batch_size(GPU, stats=[card(4, 3)])
    assert h100 > laptop >= 1
    for b, free in ((h100, 78 * GB), (laptop, 1 * GB)):
        assert b & (b - 1) == 0  # a power of two: few compiles
        assert b * per_item <= 0.6 * free  # the planned working set fits in the planned share
        assert 2 * b * per_item > 0.6 * free or b == 256  # and is not needlessly small


def test_memory_in_use_and_exhaustive_schedule_shrink_the_batch(monkeypatch):
    free = batching.auto_batch_size(GPU, stats=[card(24)])
    busy = batching.auto_batch_size(GPU, stats=[card(24, 20)])
    assert busy < free
    exh = dataclasses.replace(GPU, align=AlignConfig.exhaustive(nn_method="pallas"))
    assert batching.d1_bytes_per_item(exh) > batching.d1_bytes_per_item(GPU)
    # the bounded search's tile lists (64 starts x 313 blocks x 313 tiles, ~16 B each), and the certificate
    # memo of all 512 x 10,016 points (16 B each) when certified re-use is on
    from jaxeval.geometry import align as A

    lists = 64 * 313 * 313 * 16
    assert batching._bounded_bytes(512, 64, 10_000) == lists
    with monkeypatch.context() as mp:
        mp.setattr(A, "PALLAS_CERTIFY", True)
        assert batching._bounded_bytes(512, 64, 10_000) == lists + 512 * 10_016 * 16
        assert batching.d1_bytes_per_item(exh) == batching.d1_bytes_per_item(
            dataclasses.replace(exh, align=dataclasses.replace(exh.align, nn_method="grid"))) + 2 * (lists + 512 * 10_016 * 16)
    assert batching.auto_batch_size(exh, stats=[card(24)]) <= free
    # the tiled XLA brute force holds tile x M distances per item on top
    brute = dataclasses.replace(GPU, align=AlignConfig(nn_method="brute"))
    assert batching.d1_bytes_per_item(brute) > batching.d1_bytes_per_item(GPU)


def test_tiny_card_still_runs_one_item():
    assert batching.auto_batch_size(GPU, stats=[card(0.01)]) == 1


def test_capped_by_the_work_and_split_evenly_over_devices():
    assert batching.auto_batch_size(GPU, 3, stats=[card(78)]) == 3  # no padding beyond the work
    # 177 items on a big card: one launch, rounded up to a multiple of 8; on a small one, even launches
    assert batching.auto_batch_size(GPU, 177, stats=[card(78)]) == 184
    small = batching.auto_batch_size(GPU, 177, stats=[card(4, 3.5)])
    assert small % 8 == 0 and small <= batching.auto_batch_size(GPU, stats=[card(4, 3.5)])
    assert -(-177 // small) * small - 177 < small  # the last launch is not mostly padding
    four = batching.auto_batch_size(GPU, stats=[card(78)] * 4)
    assert four % 4 == 0 and four >= batching.auto_batch_size(GPU, stats=[card(78)])
    assert batching.auto_batch_size(GPU, 2, stats=[card(78)] * 4) == 4  # at least one item per device


def test_no_memory_stats_is_the_cpu_default():
    assert batching.free_device_bytes(stats=[None]) is None
    assert batching.auto_batch_size(D1Config(), stats=[None]) == 4
    assert batching.auto_batch_size(D1Config(), 1, stats=[None]) == 1
    assert batching.auto_batch_size(D1Config(), 36, stats=[None]) == 4
    assert batching.free_device_bytes(stats=[card(8, 2), card(8)]) == 14 * GB


def test_resolve_config_value():
    assert batching.resolve_batch_size(8, GPU) == 8
    assert batching.resolve_batch_size("auto", GPU, 100, stats=[card(78)]) == \
        batching.auto_batch_size(GPU, 100, stats=[card(78)])
    with pytest.raises(ValueError):
        batching.resolve_batch_size(0, GPU)
    # on this machine (CPU, no stats) "auto" works and returns a small positive batch
    assert 1 <= batching.resolve_batch_size("AUTO", D1Config(), 10) <= 8
