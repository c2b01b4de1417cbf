# D1 accuracy (PROTOCOL.md 2-3): Chamfer family after scale estimation and ICP from all starts.
name: d1_accuracy
d1_threshold_mm: 5.0        # D1 met if cd <= this
fscore_taus_mm: [5.0, 10.0]
normal_consistency: true
