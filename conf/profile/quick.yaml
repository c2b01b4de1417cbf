# @package _global_
# A CPU demo of every desideratum in minutes, NOT the paper's protocol: 2,000 surface samples and ICP
# from 64 starts (conf/align/quick.yaml; D1 and D4's masked ICP). Sampling alone then puts an exact
# reconstruction at cd ~ 1.5-2.5 mm (vs ~0.7-1.2 mm at 10,000 points), so D1 shares are pessimistic.
# profile=paper restores the protocol constants; an explicit align=... still wins.
defaults:
  - override /align: quick
profile_name: quick
n_points: 2000
occlusion:                 # a lighter masked-ICP schedule (tests/test_scene_runner.py: the oracle still keeps
  rank_source: 128         # D1's alignment and meets D4, visible_only still fails it)
  rank_target: 256
  rank_iters: 8
  keep: 2
  keep_ranked: 1
  refine_iters: 15
scene:                     # scene level: fewer samples per object pair
  pair_points: 2000
grasp:                     # antipodal grasps on a few models, checks (a) collision and (b) contacts/width only:
  models: [oracle, inflated, baseline]   # the MJX shake's compile does not fit a CPU demo (shake_time 0)
  n_samples: 1000
  n_rolls: 8
  max_grasps: 5
  max_candidates: 24
  shake_time: 0.0
  decomposition: hull
  max_pieces: 1
