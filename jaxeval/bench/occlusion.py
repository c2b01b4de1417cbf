"""D4 benchmark: masked-ICP time per object next to unmasked (D1) ICP, same machine, same inputs.

For every ground-truth object of the real YCB-Video frames (../shared/data), the reconstruction is
the oracle probe (other samples of the GT mesh) under a fixed random similarity, scale given; both
alignments run from the same 512 starts. Prints a table and writes JSON (``--out``).

    python -m jaxeval.bench.occlusion [--data ../shared/data] [--max-objects N] [--n-samples 10000] [--out f.json]
"""
from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
from ..types import to_device


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    import jax

    jax.block_until_ready(out)
    return out, time.perf_counter() - t0


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(Path(__file__).resolve().parents[2].parent / "shared" / "data"))
    ap.add_argument("--max-objects", type=int, default=0, help="0 = all")
    ap.add_argument("--n-samples", type=int, default=10000)
    ap.add_argument("--out", default="")
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import trimesh
    from scipy.spatial.transform import Rotation as Rot

    from ..datasets.ycbv import YCBVideo
    from ..geometry import masked_align as MA
    from ..geometry import visibility as V
    from ..geometry.align import align_single
    from ..geometry.render import render_scenes

    data = Path(args.data)
    ds = YCBVideo(data / "ycbv_frames", data / "ycb_models", visib_fract=False)
    f32 = lambda x: to_device(x, jnp.float32)  # noqa: E731
    rng = np.random.default_rng(0)
    s, R, t = 1.7, Rot.random(random_state=rng).as_matrix(), np.array([0.1, -0.2, 0.3])
    rows = []
    for sc in ds.scenes():
        meshes = [ds.gt_mesh(o.object_id) for o in sc.objects]
        poses = [np.asarray(o.pose_cam) for o in sc.objects]
        _, labels, _ = render_scenes([meshes], [poses], sc.K, sc.image_size)
        alone = V.render_alone(meshes, poses, sc.K, sc.image_size)
        for i, (m, P) in enumerate(zip(meshes, poses)):
            if args.max_objects and len(rows) >= args.max_objects:
                break
            code = V.mask_code_from_labels(labels[0], i, alone[i] > 0)
            if not (code == V.OWN).any():
                continue
            g, gfi = trimesh.sample.sample_surface(m, args.n_samples, seed=0)
            r, rfi = trimesh.sample.sample_surface(m, args.n_samples, seed=1)
            gn, rn = m.face_normals[gfi], m.face_normals[rfi]
            rec, recn = (r - t) @ R / s, rn @ R
            ones_r, ones_g = jnp.ones(len(rec), bool), jnp.ones(len(g), bool)
            view = MA.View(pose_cam=f32(P), K=f32(sc.K), mask_code=to_device(code),
                           crop=to_device(V.mask_crop(code == V.OWN)), area=jnp.float32(m.area),
                           c_gt=jnp.zeros(3, jnp.float32))
            gvis = MA.gt_visible_disc(f32(g), f32(gn), ones_g, view)
            al_m, t_m = _timed(lambda: MA.masked_align_single(f32(rec), f32(recn), ones_r, f32(g), ones_g, gvis, s,
                                                                 view)[0])
            al_u, t_u = _timed(lambda: align_single(f32(rec), ones_r, f32(g), ones_g, scale=s))

            def err(al):
                rot = np.asarray(al.rotation, np.float64)
                return float(np.degrees(Rot.from_matrix(rot.T @ R).magnitude()))

            rows.append({"scene": sc.scene_id, "object_id": sc.objects[i].object_id,
                         "visible_share": float(np.mean(np.asarray(gvis))), "masked_s": t_m, "unmasked_s": t_u,
                         "ratio": t_m / t_u, "masked_err_deg": err(al_m), "unmasked_err_deg": err(al_u)})
            print(f"{sc.scene_id} {rows[-1]['object_id']:24s} vis {rows[-1]['visible_share']:.2f} "
                  f"masked {t_m:7.2f} s ({err(al_m):6.2f} deg)  unmasked {t_u:7.2f} s ({err(al_u):6.2f} deg)  "
                  f"x{t_m / t_u:.1f}", flush=True)
    meta = {"machine": platform.node(), "backend": jax.default_backend(),
            "devices": [str(d) for d in jax.devices()], "n_samples": args.n_samples,
            "note": "first object's times include jit compilation"}
    if args.out:
        Path(args.out).write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    return rows


if __name__ == "__main__":
    main()
