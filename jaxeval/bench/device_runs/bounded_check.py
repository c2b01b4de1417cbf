"""Device check of the tile-culling kernel (``geometry/nn_bounded.py``) against the unbounded fused
kernel (``geometry/nn_pallas.py``) on real YCB clouds, and a block-size sweep. Usage:
``python3 jaxeval/bench/device_runs/bounded_check.py OUT.json`` (models from $JAXEVAL_YCB_MODELS).

Query sets per object (10,000 target samples; 64 x 10,000 queries, one launch block of the engine):
``near``: target samples of another seed plus 1 mm noise, each bounded by the neighbour of a 0.2 mm
perturbed copy (late ICP iterations); ``start``: the scaled reconstruction under 64 of the 512 start
rotations (a first search, bounded by ``nn_bounded.seed``). Prints and writes equality with the
unbounded kernel, candidates per query and median milliseconds per launch; at the default blocks also
the second-minimum kernel, the bit-set plan (``plan="bits"``), the box test inside the kernel
(``plan="fused"``) and the plans alone. ``BOUNDED_SWEEP=0``: the default blocks only."""
from __future__ import annotations

import json
import os
import statistics
import sys

import jax
import jax.numpy as jnp
import numpy as np

import jaxeval
from jaxeval.bench import protocol as P
from jaxeval.bench.timing import timeit
from jaxeval.geometry import align as A
from jaxeval.geometry import nn_bounded as NB
from jaxeval.geometry import nn_pallas as NP


def timed(fn, repeat=5):
    """Median milliseconds per call."""
    return 1e3 * statistics.median(timeit(fn, repeat))


def clouds(mesh, n: int, s_: int, cpu: bool, noise=(("near", 1e-3, 2),)):
    """One object's launch block: target samples g [n, 3] (key 0) and their mask, the unbounded kernel
    ``plain`` over them, and query sets of s_ x n in the Morton order of other samples (key 1): per
    (label, sd, key) of ``noise`` those samples plus sd metres of noise, and ``start`` (them under s_ of
    the 512 start rotations) -> (g, m, plain, sets)."""
    mb = jaxeval.mesh_batch([mesh])
    g = jaxeval.sample_surface(mb, jax.random.key(0), n=n)[0].points[0]
    q0 = jaxeval.sample_surface(mb, jax.random.key(1), n=n)[0].points[0]
    m = jnp.ones(n, bool)
    centre, cols = NP.prepare_ref(g, m)
    plain = jax.jit(lambda q: NP.argmin_prepared(q, centre, cols, interpret=cpu))
    order = NB.spatial_order(q0, m)
    sets = {label: (q0[order][None] + sd * jax.random.normal(jax.random.key(key), (s_, n, 3))).reshape(-1, 3)
            for label, sd, key in noise}
    rots = A.quat_to_matrix(jnp.asarray(A.super_fibonacci(512), jnp.float32))[:: 512 // s_]
    qc = q0[order] - q0.mean(0)
    sets["start"] = (jnp.einsum("sij,nj->sni", rots, qc) + g.mean(0)).reshape(-1, 3)
    return g, m, plain, sets


def main(out_path):
    cpu = jax.default_backend() == "cpu"  # a dry run here: the Pallas interpreter, a small case
    n, s_ = (2_000, 2) if cpu else (10_000, 64)
    models = P.load_models(os.environ.get("JAXEVAL_YCB_MODELS", str(P.default_models())))
    rows = []
    for name in ("024_bowl", "025_mug", "035_power_drill")[: 1 if cpu else None]:
        g, m, plain, sets = clouds(models[name], n, s_, cpu)
        near, start = sets["near"], sets["start"]
        pert = near + 2e-4 * jax.random.normal(jax.random.key(3), near.shape)
        prev_near = plain(pert)
        sweep = ((32, 32, 4), (64, 64, 4), (32, 64, 4), (64, 32, 4), (16, 32, 2), (32, 16, 2), (16, 16, 1), (8, 8, 1))
        full = name == "024_bowl" and not cpu and os.environ.get("BOUNDED_SWEEP", "1") != "0"
        for bq, br, w in sweep[: None if full else 1 if os.environ.get("BOUNDED_SWEEP") == "0" else 2]:
            # the full sweep on the bowl only (BOUNDED_SWEEP=0: the default blocks only)
            tiles = NB.prepare(g, m, br)
            for label, q, prev in (("near", near, prev_near), ("start", start, None)):
                p = NB.seed(tiles, q) if prev is None else prev
                f = jax.jit(lambda q, p, bq=bq, w=w, tiles=tiles: NB.search(tiles, q, p, block_q=bq, num_warps=w, interpret=cpu))
                try:
                    idx, cnt = f(q, p)
                    ref = plain(q)
                    row = {"object": name, "set": label, "block_q": bq, "block_r": br, "warps": w,
                           "equal_share": float(jnp.mean(idx == ref)),
                           "candidates_per_query": float(jnp.mean(cnt)) * br,
                           "ms_bounded": timed(lambda: f(q, p)), "ms_unbounded": timed(lambda: plain(q))}
                    row["speedup"] = row["ms_unbounded"] / row["ms_bounded"]
                    if (bq, br, w) == (32, 32, 4):  # the kernel that also keeps a second minimum (certified re-use)
                        f2 = jax.jit(lambda q, p, tiles=tiles: NB.search(tiles, q, p, interpret=cpu, second=True))
                        row["equal_share_second"] = float(jnp.mean(f2(q, p)[0] == ref))
                        row["ms_second"] = timed(lambda: f2(q, p))
                        # the tiles as bit sets (plan="bits"): the same tiles, no cumsum or scatter
                        fb = jax.jit(lambda q, p, tiles=tiles: NB.search(tiles, q, p, interpret=cpu, plan="bits"))
                        fb2 = jax.jit(lambda q, p, tiles=tiles: NB.search(tiles, q, p, interpret=cpu, second=True,
                                                                          plan="bits"))
                        row["same_bits"] = bool(jnp.all(fb(q, p)[0] == idx))
                        row["ms_bits"] = timed(lambda: fb(q, p))
                        row["ms_bits_second"] = timed(lambda: fb2(q, p))
                        # the box test inside the kernel (plan="fused"): no [programs, tiles] array at all
                        ff = jax.jit(lambda q, p, tiles=tiles: NB.search(tiles, q, p, interpret=cpu, plan="fused"))
                        row["same_fused"] = bool(jnp.all(ff(q, p)[0] == idx) & jnp.all(ff(q, p)[1] == cnt))
                        row["ms_fused"] = timed(lambda: ff(q, p))
                        # where the time goes: the plan alone, as each variant needs it (lists kept live)
                        pl_l = jax.jit(lambda q, p, tiles=tiles: NB._plan(tiles, q, p, None, bq)[1:3])
                        pl_b = jax.jit(lambda q, p, tiles=tiles: NB.words(NB._plan(tiles, q, p, None, bq)[4]))
                        row["ms_plan_lists"] = timed(lambda: pl_l(q, p))
                        row["ms_plan_bits"] = timed(lambda: pl_b(q, p))
                except Exception as e:  # a block shape Triton refuses: recorded, the sweep goes on
                    row = {"object": name, "set": label, "block_q": bq, "block_r": br, "warps": w, "error": repr(e)[:300]}
                print(row, flush=True)
                rows.append(row)
    json.dump({"device": str(jax.devices()[0].device_kind), "jax": jax.__version__, "rows": rows},
              open(out_path, "w"), indent=1)


if __name__ == "__main__":
    main(sys.argv[1])
