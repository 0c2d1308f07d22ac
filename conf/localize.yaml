# colonmapper localize checkpoint=model.pt map=DIR/map.npz sequence=SEQ frames=::5 reject=REJECT_DIR out=DIR
defaults:
  - common
  - _self_
  - preset: null      # preset=public_code: the authors' public code's rules (docs/fidelity.md)  (after _self_: it overrides these defaults)
checkpoint: null
descriptors: null     # instead of a checkpoint: a descriptor store of the query frames
aggregation: netvlad  # with descriptors=: which paper thresholds apply (netvlad | gem)
map: ???
sequence: ???
format: auto
frames: "::5"         # the paper's protocol: 1 frame of 5
labels: null          # frame,label CSV or the authors' 'n: label' lines (default: the sequence's labels.csv)
labels_frames: null   # the frames the authors' image numbers count: 4981::5 (image k = frame 4981 + 5k)
label_map: null       # annotator text -> region (JSON/YAML mapping or CSV text,label)
reject: null          # folder of wall/fluid images (the paper used 25)
thresholds: checkpoint  # checkpoint: the checkpoint's calibrated set when it has one, else the paper's | paper
si_threshold: null    # null: from `thresholds` (the paper's: 0.55 NetVLAD / 0.85 GeM)
si_reject: max        # SI+R: max (paper: the highest score is a reject image's) | top3 (the Bayes filter's rule)
hloc_pairs: 0         # k > 0: also write pairs-localize.txt, each query's k most similar map images (hloc's pairs format)
pr_public_grid: false # also the authors' PR sweep (0.01 grid, 3-decimal scores, Bayes truncated): pr_auc_public_grid
filter:
  alpha: 0.05
  m: 2
  top_k: 7
  rest: 0.2
  score_threshold: null   # null: from `thresholds` (the paper's: 0.5 NetVLAD / 0.9 GeM)
  low_score: null         # null: from `thresholds` (the paper's: 0.3 NetVLAD / 0.5 GeM)
  likelihood: paper       # paper: the top-k rule | calibrated: p(same place | score), the checkpoint's isotonic fit
  reject_k: 3
  w: 3
  p_sum_threshold: 0.5
  decision: p_sum         # p_sum (paper: argmax of the summed probability) | posterior | window_mode
  initial: uniform        # uniform | node:K (0.9 on node K, as the authors' scripts start; K<0 counts from the end)
out: ???
