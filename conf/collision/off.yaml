# D2 collisions switched off.
enabled: false
