# Users' own data: ROOT/gt/<object_id>.<ext>, ROOT/recon/<model>/[<scene_id>/]<object_id>.<ext>,
# optional ROOT/scenes.json. Run with: jaxeval dataset=folder dataset.root=DIR
_target_: jaxeval.datasets.folder.FolderDataset
name: folder
root: ???
units: m                     # m | cm | mm | auto (picked from object size, recorded per row); scenes.json and model.json may set units per file
