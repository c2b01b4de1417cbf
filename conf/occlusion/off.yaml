# D4 occlusion switched off.
enabled: false
