"""The D1 score kernel with its batch axis sharded over 4 forced host devices equals one device."""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap

CODE = textwrap.dedent("""
    import jax, numpy as np
    from jaxeval.metrics import accuracy
    from jaxeval.geometry.align import AlignConfig, Stage
    from jaxeval.batching import auto_batch_size, batch_mesh
    assert len(jax.devices()) == 4
    rng = np.random.default_rng(0)
    B, N = 4, 256
    cloud = lambda: (rng.normal(size=(B, N, 3)) * [0.05, 0.03, 0.02]).astype(np.float32)
    rec, gt = cloud(), cloud()
    nrm = np.zeros_like(rec); nrm[..., 2] = 1
    ok, sig = np.ones(B, bool), np.ones((B, 3), np.float32)
    # the device loop (as on GPUs), with the tiled XLA brute force that a CPU can run
    cfg = accuracy.D1Config(n_points=N, align=AlignConfig(n_starts=8, stages=(Stage(32, 64, 5, 2), Stage(0, 0, 10, 1)),
                                                          nn_method="brute"))
    mesh = batch_mesh()
    assert mesh is not None and mesh.size == 4
    one = accuracy.score(rec, nrm, ok, sig, gt, nrm, ok, sig, cfg=cfg, mesh=None)
    four = accuracy.score(rec, nrm, ok, sig, gt, nrm, ok, sig, cfg=cfg)  # "auto": all local devices
    lowered = accuracy.score_kernel_sharded.lower(rec, nrm, ok, sig, gt, nrm, ok, sig, cfg=cfg, mesh=mesh)
    assert "shard" in lowered.as_text().lower()
    for k in one:
        a, b = np.asarray(one[k]), np.asarray(four[k])
        if a.dtype.kind in "biu":
            np.testing.assert_array_equal(a, b, err_msg=k)  # same winners, iterations, flags
        else:
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-8, err_msg=k)
    assert auto_batch_size(cfg, 10) % 4 == 0
    print("ok")
""")


def test_sharded_score_equals_single_device():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    res = subprocess.run([sys.executable, "-c", CODE], env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0 and "ok" in res.stdout, res.stderr[-3000:]
