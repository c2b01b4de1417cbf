# YCB-Video, original layout (NNNNNN-color/-depth/-label.png, -meta.mat).
_target_: jaxeval.datasets.ycbv.YCBVideo
name: ycbv
root: ../shared/data/ycbv_frames
models_root: ../shared/data/ycb_models
frames: null
model_layout: auto
