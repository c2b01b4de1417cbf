# The built-in weight-free RGB-D baseline (jaxeval.adapters.baseline.DepthExtrusion), run inline
# through the adapter harness and timed (D5). README "D5 efficiency" states its completion rule.
kind: baseline
name: baseline
warmup: 1                 # untimed calls before the first timed one (compilation, caches)
sample_interval_s: 0.005  # host RSS / device memory sampling period during a call
params:                   # DepthExtrusion fields (metres)
  max_pixels: 3000
  erode_px: 1
  jump_m: 0.01
  min_component: 0.1
  min_pixels: 30
  min_thickness_m: 0.002
  mirror: true
  table: true
