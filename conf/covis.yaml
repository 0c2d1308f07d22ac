# colonmapper covis sequences=[DIR,...] out=DIR
defaults:
  - common
  - _self_
sequences: ???
out: ???
frames: null            # start:stop:step of each sequence
workers: 2              # sequences reconstructed in parallel processes
import_models: false    # true: read each sequence's existing COLMAP models (EndoMapper) instead
model_path: null        # with import_models: a COLMAP model folder (sparse/N, sparse/, results_txt/); null: found per sequence
                        # (not `model=`: Hydra reads that as the model config group)
calibration: null       # camera file: C3VD's omnidirectional values, a pinhole text file or intrinsics.json
pose_order: auto        # C3VD pose.txt: auto (decided per file) | row | column
colmap:
  overlap: 10           # sequential matching window
  loop_detection: false
  vocab_tree: null      # a vocabulary tree file: needed for loop detection
  max_num_features: 4096
  camera_model: auto    # auto: the calibration when there is one, else SIMPLE_RADIAL estimated
  min_shared_points: 1  # the paper
  min_model_size: 5
  num_threads: -1
  seed: 0               # COLMAP's random generator; null: COLMAP's own
  deterministic: false  # true: one thread throughout, so reruns give the same models (about 1.3x slower)
  mask: auto            # auto | none | path.png
