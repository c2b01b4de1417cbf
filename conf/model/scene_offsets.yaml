# Scene-level probe with known relative-pose errors: exact shapes, the model's own poses = GT poses
# translated by a seeded random 1 cm per object (rel_disp_err of a pair = |d_i - d_j| exactly).
kind: probes
seed: 0
names: [scene_offsets]
params:
  scene_offsets: {random_offset: 0.01, offsets: {}}
