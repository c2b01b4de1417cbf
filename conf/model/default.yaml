# The default run's models: every built-in probe (known answers, conf/model/probes.yaml) and the
# built-in weight-free RGB-D baseline run inline through the adapter harness (a real image-to-mesh
# model, timed for D5; conf/model/baseline.yaml). model=probes drops the baseline.
defaults:
  - probes
  - _self_
also:
  - {kind: baseline, name: baseline}
