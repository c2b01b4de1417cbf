# jaxeval: top-level config. Protocol constants live in the groups below (PROTOCOL.md names).
defaults:
  - dataset: default
  - model: default      # the probes + the RGB-D baseline (model=probes: probes only)
  - accuracy: default
  - align: exhaustive     # the exact procedure (align=coarse_to_fine: the pruned approximation; profile=quick: align/quick)
  - collision: default
  - stability: default
  - occlusion: default
  - grasp: default
  - scene: default
  - efficiency: default
  - _self_
  - profile: quick      # quick: a CPU demo in ~3 minutes | paper: the protocol's constants (use on a GPU)

seed: 0                 # base seed: every sample's PRNG key derives from it and the sample's ids
n_points: 10000         # surface samples per mesh (PROTOCOL.md 1)
sampling: area          # area | fps (farthest-point from fps_oversample x n_points area samples)
fps_oversample: 4
placement: aligned       # how reconstructions are placed for D2-D4 and figures: aligned (D1 alignment carried by the GT pose) | model (the model's own poses)
batch_size: 1           # samples per kernel launch (padded so shapes stay fixed); auto: from the device's free memory (GPUs)
chunk_size: 16          # objects per checkpoint shard (whole scenes; resume is keyed by content per model x scene)
buckets: null           # surface sampling's mesh padding sizes (null = jaxeval.metrics.accuracy.SAMPLE_BUCKETS, x4 steps)
resume: true            # reuse finished model x scene groups whose inputs and semantic config are unchanged (false: start afresh)
progress: true
summary_print: true
profile_name: custom    # set by conf/profile/*.yaml
compile_cache: data/cache/jax  # persistent XLA compilation cache (a rerun or sweep point skips compiles); null: off; a cache the process configured itself is kept
xla_cpu_fast_compile: true  # XLA's older CPU code generator: ~30% faster compiles, some CPU kernels slower (jaxeval/xla_flags.py; profile=paper: false)
figures:                # per-scene PNGs (depth, masks, placed reconstructions) under <run dir>/figures
  enabled: true
  max_scenes: 4
  scale: 0.5            # overlay resolution relative to the camera image

hydra:
  callbacks:
    sweep_index:              # <sweep dir>/sweep.json: every job, its overrides and config hash
      _target_: jaxeval.sweep_index.SweepIndex
  run:
    dir: outputs/${dataset.name}/${jaxeval_dirname:${hydra:job.override_dirname}}
  sweep:
    dir: multirun/${dataset.name}/${jaxeval_sweepname:}
    subdir: ${jaxeval_dirname:${hydra:job.override_dirname}}
  job:
    chdir: false
    config:
      override_dirname:
        exclude_keys: [resume, progress, summary_print, dataset, hydra.verbose, compile_cache, xla_cpu_fast_compile]
