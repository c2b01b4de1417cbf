# Scene-level metrics off.
enabled: false
