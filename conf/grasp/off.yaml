# Grasp transfer off.
enabled: false
