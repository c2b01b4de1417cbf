# D2 collisions (PROTOCOL.md 4): GT pairs closer than pair_distance_mm; verdict = FCL surface
# intersection OR containment (winding numbers, closed containers only); depth and volume reported.
enabled: true
pair_distance_mm: 10.0       # pairs: GT meshes at their scene poses closer than this
n_samples: 2048              # surface samples per mesh for containment and penetration depth
max_components: 64           # one vertex per connected component (largest first) tested for containment
winding_threshold: 0.5       # inside if |generalised winding number| > this
volume: true                 # intersection volume (manifold3d) of colliding watertight pairs
threads: 2                   # manifold3d volume thread pool across pairs
processes: 0                 # FCL (BVH builds + queries) in N worker processes (0: in-process; python-fcl holds the GIL)
tile: 256                    # faces per kernel tile (memory O(points x tile))
max_points_per_launch: 32768 # batch x padded points per kernel launch
aabb_margin_mm: 1.0          # samples within the other mesh's box grown by this go to the kernel
