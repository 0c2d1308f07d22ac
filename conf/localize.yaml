# colonmapper localize checkpoint=model.pt map=DIR/map.npz sequence=SEQ frames=::5 reject=REJECT_DIR out=DIR
defaults:
  - common
  - _self_
checkpoint: null
descriptors: null     # instead of a checkpoint: a descriptor store of the query frames
aggregation: netvlad  # with descriptors=: which paper thresholds apply (netvlad | gem)
map: ???
sequence: ???
format: auto
frames: "::5"         # the paper's protocol: 1 frame of 5
labels: null
reject: null          # folder of wall/fluid images (the paper used 25)
si_threshold: null    # null: 0.55 NetVLAD / 0.85 GeM
filter:
  alpha: 0.05
  m: 2
  top_k: 7
  rest: 0.2
  score_threshold: null   # null: 0.5 NetVLAD / 0.9 GeM
  low_score: null         # null: 0.3 NetVLAD / 0.5 GeM
  reject_k: 3
  w: 3
  p_sum_threshold: 0.5
out: ???
