# Local parallel sweep: the jobs of `jaxeval -m ...` run in `n_jobs` worker processes on this machine
# (hydra-joblib-launcher, `pip install -e ".[launchers]"`):
#   jaxeval -m hydra/launcher=local model=oracle,inflated metric.d1_threshold_mm=1,5
# On one GPU, prefer n_jobs: 1 (the device is already the parallelism) or set
# XLA_PYTHON_CLIENT_PREALLOCATE=false so the workers share its memory; batch_size: auto sizes each
# launch from the memory that is free when the job starts.
defaults:
  - joblib

n_jobs: 2
backend: loky
prefer: processes
