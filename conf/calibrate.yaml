# colonmapper calibrate checkpoint=DIR/best.pt covis=[covis/SEQ/covis.npz,...]: fit the thresholds of mapping and
# localization to a checkpoint from its training data, and store them in it (train/calibrate.py says how)
defaults:
  - common
  - _self_
checkpoint: ???
covis: ???             # the covisibility files the checkpoint trained on (positives, admissible negatives)
out: null              # calibration.json and calibration.png (default: beside the checkpoint)
calibration:
  max_frames: 1200     # per sequence: more are subsampled evenly
  max_total_frames: 25600  # over all sequences (fewer per sequence where they hold more): the scores are a frames^2
                           # matrix, 2.6 GB here (the 16-patient pretraining's 32 x 800 frames)
  max_scores: 1000000  # positive and negative node scores each: more are subsampled (the thresholds and the isotonic
                       # likelihood are fitted on them; 25,600 frames give about 80 million negatives)
  max_tau_queries: 4096  # queries the temperature tau is fitted on (subsampled; all queries: 5 minutes at 25,600)
  node_size: 8         # images per pseudo-node (a node's score is its best image's; the demo's maps hold 8.5 on average)
  node_frames: 12      # transition fit: images per pseudo-node (300-frame phantom withdrawals map to 24 nodes)
  query_step: 5        # transition fit: 1 query image of 5 (the paper's query rate)
  min_gap: 20          # transition fit: nodes within this many images of the query are its own passage, masked
  s_skip_quantile: 0.5 # of consecutive-frame similarities
  floor: 0.01          # the calibrated likelihood stays inside [floor, 1 - floor]
  bins: 60
  min_pairs: 20
