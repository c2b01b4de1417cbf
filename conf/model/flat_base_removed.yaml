# One probe model: flat_base_removed
kind: probes
seed: 0
names: [flat_base_removed]
params: {}
