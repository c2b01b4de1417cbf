# Reconstructions from a folder: recon_root/<model>/[<scene_id>/]<object_id>.<ext>.
# recon_root defaults to the folder dataset's ROOT/recon; models: null evaluates every subfolder.
kind: folder
recon_root: null
models: null
units: m                     # m | cm | mm | auto (picked from object size, recorded per row); scenes.json and model.json may set units per file
