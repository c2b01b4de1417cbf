# D5 efficiency (PROTOCOL.md 9): a scene is met when its whole reconstruction takes under scene_seconds.
# Timings come from models run inline (model=adapter / model=baseline), from timing.parquet beside a
# folder model's meshes (written by `jaxeval reconstruct`), or from logs named here.
enabled: true
scene_seconds: 2.0
timing_logs: {}           # {model name: path of a timing log (.parquet | .csv | .json)}
