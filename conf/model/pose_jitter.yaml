# One probe model: pose_jitter
kind: probes
seed: 0
names: [pose_jitter]
params: {}
