# colonmapper map checkpoint=model.pt sequence=SEQ frames=600:1200 out=DIR
defaults:
  - common
  - matcher: sift
  - _self_
checkpoint: ???
sequence: null
format: auto
frames: null
labels: null          # frame,label CSV (default: the sequence's labels.csv when present)
mask: auto            # auto | none | path.png
canonical: null       # an existing map.npz: re-extract its images' descriptors with this checkpoint
mapping:
  s_skip: null        # null: the model's value (NetVLAD 0.6, GeM 0.92)
  n_skip: 7           # EndoMapper 7, C3VD 10
  min_matches: null   # null: the matcher's calibrated value
  max_images: 10
  min_images: 3
  compare: last       # last (paper) | all (public code)
  match_against: last # last (paper) | middle (public code, C3VD)
  min_frame_gap: 0    # public code: 3
out: ???
