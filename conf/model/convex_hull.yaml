# One probe model: convex_hull
kind: probes
seed: 0
names: [convex_hull]
params: {}
