# Scene-level probe with ONE whole-scene mesh output (exact shapes at the GT poses, one rigid scene
# frame), split into objects by connected components matched by instance labels. Needs the dataset's
# meshes: the source builder must call probe.bind(dataset).
kind: probes
seed: 0
names: [whole_scene]
params:
  whole_scene: {random_offset: 0.0, offsets: {}, scene_scale: 1.0}
