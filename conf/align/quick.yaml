# The quick profile's schedule for 2,000 points and 64 starts (conf/profile/quick.yaml): all starts on
# 128 x 512 subsets, the best 8 distinct rerun at full resolution.
n_starts: 64
rel_tol: 1.0e-5
dedupe_deg: 10.0
scale_from: vertices
estimate_scale: true
tile: 1024
nn_method: auto
engine: coarse_to_fine     # a documented approximation: pruned starts (align=exhaustive is exact)
block: 64
stages:
  - {n_source: 128, n_target: 512, max_iters: 20, keep: 8, restart: true}
  - {n_source: 0, n_target: 0, max_iters: 40, keep: 1, restart: true}
