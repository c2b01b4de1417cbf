# @package _global_
# The paper's protocol constants (PROTOCOL.md): 10,000 surface samples, ICP from 512 starts with the
# coarse-to-fine schedule of conf/align/coarse_to_fine.yaml. Nothing to override: the groups' own
# defaults are the protocol. Use on a GPU, or on a CPU with time to spare (minutes per object for D4).
profile_name: paper
