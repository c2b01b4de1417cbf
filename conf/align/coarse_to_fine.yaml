# Alignment (PROTOCOL.md 3), APPROXIMATE (`align=coarse_to_fine`; the paper profile uses align=exhaustive). Coarse-to-fine pruning: every start runs on small farthest-point subsets;
# the `keep` best distinct starts rerun (from their own start, restart: true) on larger subsets, and
# the last stage is full resolution, so its results equal the exhaustive procedure for the kept starts.
n_starts: 512
rel_tol: 1.0e-5
dedupe_deg: 10.0
scale_from: vertices       # vertices (the paper) | samples
estimate_scale: true
tile: 1024                 # brute-force tile rows (memory O(tile x N))
nn_method: auto            # auto (kdtree on CPU, the fused Pallas kernel on GPUs) | brute | kdtree | pallas (fused kernel) | grid | walk (exhaustive engine only; elsewhere as auto on a GPU)
engine: coarse_to_fine     # a documented approximation: pruned starts (align=exhaustive is exact)
block: 64
stages:
  - {n_source: 64, n_target: 512, max_iters: 30, keep: 32, restart: true}
  - {n_source: 512, n_target: 2048, max_iters: 50, keep: 8, restart: true}
  - {n_source: 0, n_target: 0, max_iters: 100, keep: 1, restart: true}   # optional per-stage rel_tol
