# Aria Digital Twin, one sequence (jaxeval.datasets.adt.ADTDataset). Ground truth from the sequence's
# instances.json / scene_objects.csv / aria_trajectory.csv; camera, depth and segmentation from its VRS
# files through projectaria-tools (source: provider, untested here) or from the exported
# calibration.json, depth/<t>.png, segmentation/<t>.npy (source: files). FISHEYE624 is undistorted to
# a pinhole of pinhole_size / pinhole_focal with projectaria-tools.
_target_: jaxeval.datasets.adt.ADTDataset
name: adt
sequence: ???               # the sequence folder
models_root: ???            # ADT object library: <prototype_name>.glb (metres)
timestamps: null            # device-time ns of the frames to use (null: every exported / captured frame)
camera: camera-rgb
source: auto                # auto | provider | files
pinhole_size: [512, 512]    # undistorted image (width, height)
pinhole_focal: null         # pixels (null: the fisheye's focal length)
depth_kind: z               # z: depth along the optical axis | ray: distance along the pixel ray
min_pixels: 50              # objects of a frame: visible instances with at least this many pixels
object_id: name             # name: ADT instance name | uid: ADT instance uid
max_time_gap_ms: 50.0       # the trajectory pose must be this close to the frame
