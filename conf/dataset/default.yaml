# The embedded default: procedural tabletop scenes (objects resting on a table, some close together,
# some partly hidden), rendered depth and instance masks; built once and cached under data/cache.
# jaxeval.datasets.scenes.SyntheticScenes documents every parameter.
_target_: jaxeval.datasets.scenes.SyntheticScenes
name: scenes
n_scenes: 2
objects_per_scene: [3, 3]
seed: 0
objects: synthetic          # or a glob of mesh files, e.g. ../shared/data/ycb_models/*/nontextured.ply
pool: 8                     # procedural objects to draw from (objects: synthetic)
objects_seed: 0
units: m
image_size: [640, 480]
fov_x_deg: 58.0
distance_m: [0.55, 0.8]
elevation_deg: [12.0, 40.0]
close_gap_m: [0.002, 0.008] # footprint gaps of "close" neighbours (D2 pairs are within 1 cm)
far_gap_m: [0.015, 0.05]
close_share: 0.5
occluding_share: 0.7        # share of cameras looking along a line through two objects
min_tip_deg: 12.0           # resting facets must survive this much tilt (the ground truth passes D3)
min_visib: 0.1              # redraw viewpoints that hide an object beyond this visible fraction
cache_dir: data/cache/scenes
