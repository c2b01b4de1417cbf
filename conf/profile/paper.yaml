# @package _global_
# The paper's protocol constants (PROTOCOL.md): 10,000 surface samples, ICP from 512 starts, every start
# iterated at full resolution to convergence (conf/align/exhaustive.yaml: exact, nothing pruned).
# align=coarse_to_fine is the faster, approximate schedule (it can lose the exhaustive winner on
# near-symmetric shapes, README "Alignment"). Minutes per object on a 2-core CPU; milliseconds on a GPU.
# D4's masked ICP likewise refines every start at full resolution (occlusion.engine: exhaustive, README "D4").
defaults:
  - override /align: exhaustive
profile_name: paper
xla_cpu_fast_compile: false  # compute-bound: XLA's default CPU code generator (jaxeval/xla_flags.py)
occlusion:
  engine: exhaustive         # every start refined at full resolution to convergence (no ranking on subsets)
  refine_iters: 100          # the D1 exhaustive budget (at 50 the mug's winner stopped at the cap)
