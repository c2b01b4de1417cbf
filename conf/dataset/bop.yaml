# BOP layout (scene_gt.json, scene_camera.json, depth/, mask_visib/; models in millimetres).
_target_: jaxeval.datasets.bop.BOP
name: ycbv_bop
root: ???
split: test
units: mm
