# colonmapper map checkpoint=model.pt sequence=SEQ frames=600:1200 out=DIR
defaults:
  - common
  - matcher: sift
  - mapping: default  # the node rules: conf/mapping/default.yaml (mapping.n_skip=..., mapping.min_matches=...)
  - _self_
  - preset: null      # preset=public_code: every rule as the authors' public code has it (docs/fidelity.md)  (after _self_: it overrides these defaults)
checkpoint: ???
sequence: null
format: auto
frames: null
labels: null          # frame,label CSV or the authors' 'n: label' lines (default: the sequence's labels.csv)
labels_frames: null   # the frames the authors' image numbers count: 4981::5 (image k = frame 4981 + 5k)
label_map: null       # annotator text -> region (JSON/YAML mapping or CSV text,label) for labels and node_labels
mask: auto            # auto | none | path.png
thresholds: checkpoint  # checkpoint: the checkpoint's calibrated s_skip when it has one, else the paper's | paper
canonical: null       # an existing map.npz: re-extract its images' descriptors with this checkpoint
node_labels: null     # node-range labels ('transverse: 10-25, 40-44', the authors' files) instead of majority labels
out: ???
