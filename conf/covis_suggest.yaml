# colonmapper covis suggest covis=OUT/seq/covis.npz out=DIR [checkpoint=model.pt]
defaults:
  - common
  - _self_
covis: ???
checkpoint: null
top: 20
out: ???
