# The reference procedure: every start at full resolution to convergence (slow on CPU).
n_starts: 512
rel_tol: 1.0e-5
dedupe_deg: 0.0
scale_from: vertices
estimate_scale: true
tile: 1024
nn_method: auto
stages:
  - {n_source: 0, n_target: 0, max_iters: 100, keep: 1, restart: true}
