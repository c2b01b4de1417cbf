# One probe model: smoothed
kind: probes
seed: 0
names: [smoothed]
params: {}
