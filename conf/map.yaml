# colonmapper map checkpoint=model.pt sequence=SEQ frames=600:1200 out=DIR
defaults:
  - common
  - matcher: sift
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
mapping:
  s_skip: null        # null: from `thresholds` (the paper's: NetVLAD 0.6, GeM 0.92)
  n_skip: 7           # EndoMapper 7, C3VD 10
  min_matches: null   # null: the matcher's calibrated value
  max_images: 10
  min_images: 3
  compare: last       # last (paper) | all (public code)
  match_against: last # last (paper) | middle (public code, C3VD)
  min_frame_gap: 0    # public code: 4 (stream frames since the node's last addition)
  min_gap_rule: skip  # skip: a frame too soon is skipped | close: it closes the node (public code)
  n_skip_count: paper # paper: match after n_skip skips | public: match the n_skip-th similar frame
  on_failed_match: drop  # drop (paper): the next frame starts a node | start: the failed frame starts it
  keep_last_node: true   # public code: false (the node open at the end is never inserted)
out: ???
