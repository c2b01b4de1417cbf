# The paper's procedure, exact (PROTOCOL.md 3, the paper profile's default): every one of the 512 starts
# iterated at full resolution to the convergence test (100 iterations, rel_tol 1e-5). Nothing is
# pruned; converged starts leave the launch, so the cost follows the live starts (README "Alignment").
# CPU: k-d tree host engine (points whose neighbour cannot have changed are not searched again);
# GPUs: the jittable compacted loop; every search walks the ground truth's Delaunay graph from each
# point's previous neighbour (geometry/nn_walk.py; the graph built on the host by qhull, once per
# distinct cloud; JAXEVAL_WALK_CERTIFY=1 also skips points whose neighbour provably did not change:
# not measured on a GPU yet). nn_method: pallas is the previous default, the fused Pallas argmin bounded
# by each point's previous neighbour (geometry/nn_bounded.py), 2.1x slower on an H100 (README "Alignment").
n_starts: 512
rel_tol: 1.0e-5
dedupe_deg: 0.0
scale_from: vertices
estimate_scale: true
tile: 1024
nn_method: auto            # auto (kdtree on CPU; walk, the Delaunay walk, on GPUs) | brute | kdtree | pallas | grid | walk
engine: exhaustive         # exhaustive | coarse_to_fine | auto (exhaustive iff one full-resolution stage)
block: 64                  # device loop: live starts per block of the compacted launch
stages:
  - {n_source: 0, n_target: 0, max_iters: 100, keep: 1, restart: true}
