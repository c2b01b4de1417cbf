# Cluster sweep on Slurm: one job per sweep point, each on one node with its local GPUs
# (hydra-submitit-launcher, `pip install -e ".[launchers]"`):
#   jaxeval -m hydra/launcher=slurm hydra.launcher.partition=gpu model=probes dataset=ycbv dataset.root=...
# Inside a job, score_kernel shards the batch axis over every local GPU (jaxeval.batching.batch_mesh)
# and batch_size: auto picks the launch size from their free memory. Resume is per run directory, so
# a preempted job rerun with the same overrides skips its finished chunks.
defaults:
  - submitit_slurm

timeout_min: 240
nodes: 1
tasks_per_node: 1
gpus_per_node: 1
cpus_per_task: 8
mem_gb: 64
partition: null
array_parallelism: 64
setup:
  - export XLA_PYTHON_CLIENT_MEM_FRACTION=0.9
