# Alignment (PROTOCOL.md 3). Stages: all starts on small farthest-point subsets first, the best
# `keep` distinct candidates continue on larger subsets; survivors are re-scored at full resolution.
n_starts: 512
rel_tol: 1.0e-5
dedupe_deg: 10.0
scale_from: vertices       # vertices (the paper) | samples
estimate_scale: true
tile: 1024
stages:
  - {n_source: 64, n_target: 512, max_iters: 20, keep: 16}
  - {n_source: 256, n_target: 2048, max_iters: 15, keep: 2}
  - {n_source: 1024, n_target: 0, max_iters: 10, keep: 2}
