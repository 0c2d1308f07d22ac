# colonmapper suite checkpoints=[phantom,runs/x/best.pt] out=DIR: every model on a held-out cohort of phantom patients
# (retrieval intra / cross and the paper's three localization experiments, per patient and pooled, with paired
# bootstrap intervals for each comparison). The cohort is rendered once into cohort.dir and reused.
defaults:
  - common
  - /bootstrap@_here_   # conf/bootstrap.yaml: the paired intervals' resampling
  - filter: default   # the Bayes filter's options, as `localize` takes them (filter.decision=window_mode, ...)
  - _self_
  - preset: null      # preset=paper | public_code: the paper's rules / the authors' code (conf/preset/)
cohort:
  dir: .cache/suite_cohort  # rendered patients, benchmarks and canonical maps; reused while its settings match
  test_seeds: [500, 501, 502, 503, 504, 505]  # measured only: never trained, pretrained or validated on
  val_seeds: [450, 451]     # where settings are chosen (split=val)
  reject_offset: 5000       # the reject images of patient s are rendered from seed s + reject_offset
  image_size: 256
  frames_per_phase: 400     # per exploration: entry then withdrawal, 400 frames each
  reject_count: 25          # wall / fluid / red-out images per patient (the paper's 25)
  retrieval_step: 2         # retrieval queries and database: 1 frame of 2
  query_step: 5             # localization queries: 1 frame of 5 (the paper's)
  overlap: 0.5              # ground-truth overlap that makes a retrieval positive (and a node the true node)
  length_mm: null           # null: each patient's own colon length (tests use a short one)
  min_matches: 10           # SIFT inliers that add a frame to a node at 256 px (benchmarks/mapping_stats.py)
  phantom_version: 1        # 1: the texture phantom; 2: the anatomical phantom, whose dir and seeds are v2's below
  v2:                       # the anatomical phantom's cohort: seeds disjoint from every version-1 cohort
    dir: .cache/suite_cohort_v2
    test_seeds: [800, 801, 802, 803, 804, 805]
    val_seeds: [750, 751]
split: test                 # test: the held-out patients | val: the validation patients (choose settings there)
checkpoints: [phantom]      # .pt / .onnx files, `phantom` (the shipped backbone), `untrained`, `handcrafted`
names: null                 # display names (default: the file stem, or the parent folder for best.pt)
baselines: [untrained, handcrafted]
input_size: null            # one square input for every network (e.g. 128); null: each at its own
compare: null               # [[A,B],...] by name; null: every model against the first checkpoint
center: none                # retrieval only: none (the paper's) | sequence (as eval: descriptors minus their
                            # exploration's mean over the benchmark frames; localization stays uncentred)
thresholds: checkpoint      # checkpoint | paper (as localize)
si_reject: max              # max | top3 (as localize)
out: ???
