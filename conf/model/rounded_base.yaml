# One probe model: rounded_base
kind: probes
seed: 0
names: [rounded_base]
params: {}
