# Scene level (PROTOCOL.md 8; jaxeval.metrics.scene.ScenePlugin): whole-scene Chamfer and relative
# object position errors, for models that supply their own object poses (scene-level models).
enabled: true
n_points: null          # samples per scene union (null: the run's n_points; the protocol's 10,000)
n_starts: null          # whole-scene ICP starts (null: the run's align.n_starts: 512 paper, 64 quick)
pair_scale: model       # model: relative errors at the model's own scale | scene: after the whole-scene alignment's scale
pair_points: 10000      # samples per object for cd(i, j) (0: reuse each object's D1 samples)
pair_sampling: qmc      # qmc: low-variance area-uniform samples | random: i.i.d.
threshold_mm: 10.0      # summary only: share of pairs with rel_cd_err below this
