# D3 stability (PROTOCOL.md 5): resting-pose candidates, tilt filter, perturbed MJX rollouts.
# Angles in degrees, lengths in metres. jaxeval.metrics.stability.config_from_dict reads this group.
enabled: true
thresholds_deg: [5.0, 20.0]  # keep candidates within each tilt of the scene pose (5: D3, 20: sensitivity);
                             # a single number works too, so `-m stability.thresholds_deg=5,20` sweeps
perturb_deg: 5.0         # each kept candidate is tilted by this ...
n_perturb: 8             # ... about horizontal axes at 360 / n_perturb degree steps
return_tol_deg: 2.0      # a rollout returns if its final yaw-invariant tilt to the candidate is below this
rest_lin_vel: 0.02       # m/s, and nearly at rest
rest_ang_vel: 0.3        # rad/s
merge_deg: 1.0           # hull facets with normals closer than this are one (coplanar) facet
chunk: 256               # rollouts per kernel launch (fixed shape, multiple of 8; 2048-8192 on a GPU)
# simulation (MuJoCo MJX; see ../shared/docs/MJX_NOTES.md)
timestep: 0.005          # s
duration: 2.0            # s per rollout (rounded, rocking shapes need >= 1.5 s)
solver: newton           # newton | cg
iterations: 4            # >= 2 (1 is unstable with warmstart)
ls_iterations: 8
friction: [0.8, 0.005, 0.0001]  # sliding, torsional, rolling (object and plane)
condim: 3
density: 1000.0          # kg/m^3, uniform
maxhullvert: 64          # qhull cap on the collision hull
mass_fill: voxel         # voxel | hull: mass model of meshes that are not watertight (row flagged)
voxel_resolution: 64     # voxels along the largest extent for mass_fill=voxel
# which objects are tested (rests_on_table): the others (stacked, leaning) are flagged and excluded
table_contact_tol: 0.01      # lowest point at most this far above the table plane
table_support_band: 0.005    # points this close to the lowest point form the footprint (COM over it)
table_max_penetration: 0.03  # deeper below the plane means the plane or the pose is wrong
cache_size: 256          # prepared objects kept in memory (ground-truth meshes recur across scenes)
