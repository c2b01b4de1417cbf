# One probe model: oracle
kind: probes
seed: 0
names: [oracle]
params: {}
