# One probe model: noisy
kind: probes
seed: 0
names: [noisy]
params: {}
