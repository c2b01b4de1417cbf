# Built-in probe models that degrade the ground truth in known ways (jaxeval.datasets.probes).
kind: probes
seed: 0
names: [oracle, noisy, smoothed, inflated, convex_hull, flat_base_removed, rounded_base, visible_only, pose_jitter, scene_offsets]
params:
  noisy: {sigma: 0.001}
  inflated: {offset: 0.006}
  pose_jitter: {rotation_deg: 5.0, translation: 0.01}   # the model's own poses (placement=model uses them)
  scene_offsets: {random_offset: 0.01}                  # a scene-level model: exact shapes, GT poses + known offsets (scene metrics)
