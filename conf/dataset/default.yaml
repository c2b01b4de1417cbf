# The embedded default: procedurally generated household-like objects (cached under data/cache).
_target_: jaxeval.datasets.synthetic.SyntheticObjects
name: synthetic
n: 6
seed: 0
cache_dir: data/cache/synthetic
