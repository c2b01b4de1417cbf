# D3 stability switched off (rows get d3_status = "disabled").
defaults:
  - default
  - _self_
enabled: false
