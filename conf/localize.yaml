# colonmapper localize checkpoint=model.pt map=DIR/map.npz sequence=SEQ frames=::5 reject=REJECT_DIR out=DIR
defaults:
  - common
  - filter: default   # the Bayes filter's options: conf/filter/default.yaml (filter.alpha=..., filter.decision=...)
  - /index@index      # how map images are searched: conf/index.yaml (index.kind=auto|exact|flat|ivf|hnsw, index.k=...)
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
out: ???
