defaults:
  - common
  - _self_
# colonmapper convert src=FILE out=FILE: chosen by content
#   ColonMapper's release (best_model.pth, dvgl layout) or a cirtorch checkpoint (Morlana et al. 2021) -> model.pt
#   the authors' canonical map (graph.pkl, a pickle read without running it) -> map.npz
src: ???
checkpoint: null     # canonical maps: the converted checkpoint whose descriptors the map holds (its fingerprint)
sequence_root: null  # canonical maps: folder the image paths are relative to (default: their common folder)
out: ???
arch: resnet50       # dvgl layout: the backbone (resnet18 is recognised by its channels)
input_size: [480, 640]
