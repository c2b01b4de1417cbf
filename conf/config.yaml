# jaxeval: top-level config. Protocol constants live in the groups below (PROTOCOL.md names).
defaults:
  - dataset: default
  - model: probes
  - metric: d1_accuracy
  - align: coarse_to_fine
  - collision: default
  - stability: default
  - occlusion: default
  - _self_
  - profile: quick      # quick: a CPU demo in ~3 minutes | paper: the protocol's constants (use on a GPU)

seed: 0                 # base seed: every sample's PRNG key derives from it and the sample's ids
n_points: 10000         # surface samples per mesh (PROTOCOL.md 1)
sampling: area          # area | fps (farthest-point from fps_oversample x n_points area samples)
fps_oversample: 4
batch_size: 1           # samples per kernel launch (padded so shapes stay fixed); auto: from the device's free memory (GPUs)
chunk_size: 16          # samples per checkpoint shard (the unit of resume)
buckets: null           # mesh padding sizes (null = jaxeval.types.DEFAULT_BUCKETS)
resume: true            # reuse finished shards in the run directory (false: start afresh)
progress: true
summary_print: true
figures:                # per-scene PNGs (depth, masks, placed reconstructions) under <run dir>/figures
  enabled: true
  max_scenes: 4
  scale: 0.5            # overlay resolution relative to the camera image

hydra:
  run:
    dir: outputs/${dataset.name}/${jaxeval_dirname:${hydra:job.override_dirname}}
  sweep:
    dir: multirun/${dataset.name}
    subdir: ${jaxeval_dirname:${hydra:job.override_dirname}}
  job:
    chdir: false
    config:
      override_dirname:
        exclude_keys: [resume, progress, summary_print, dataset, hydra.verbose]
