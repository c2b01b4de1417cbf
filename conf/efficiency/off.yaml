# D5 efficiency switched off.
enabled: false
scene_seconds: 2.0
timing_logs: {}
