# One probe model: visible_only
kind: probes
seed: 0
names: [visible_only]
params: {}
