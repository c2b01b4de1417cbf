# D1 accuracy (PROTOCOL.md 2-3): Chamfer family after scale estimation and ICP from all starts.
# Sampling (n_points, sampling) is top-level and the alignment is the `align` group: shared inputs.
threshold_mm: 5.0           # D1 met if cd <= this
fscore_taus_mm: [5.0, 10.0]
normal_consistency: true
