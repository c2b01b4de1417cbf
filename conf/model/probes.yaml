# Built-in probe models that degrade the ground truth in known ways (jaxeval.datasets.probes).
kind: probes
seed: 0
names: [oracle, noisy, smoothed, inflated, convex_hull, flat_base_removed]
params:
  noisy: {sigma: 0.001}
  inflated: {offset: 0.006}
