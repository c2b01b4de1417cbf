# One probe model: inflated
kind: probes
seed: 0
names: [inflated]
params: {}
