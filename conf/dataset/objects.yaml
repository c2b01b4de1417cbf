# Lone procedural objects without scenes (D1 only; cached under data/cache). jaxeval dataset=objects
_target_: jaxeval.datasets.synthetic.SyntheticObjects
name: objects
n: 6
seed: 0
cache_dir: data/cache/synthetic
