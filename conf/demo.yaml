# colonmapper demo out=demo_out   (make demo)
defaults:
  - common
  - /bootstrap@_here_   # conf/bootstrap.yaml: the paired intervals of the report
  - _self_
out: demo_out
quick: false            # true: a tiny version of every stage (the test suite runs it)
patient_seed: 7
phantom_version: 1      # 1: the texture phantom; 2: the anatomical phantom (docs/phantom.md)
image_size: 256
frames_per_phase: 300
reject_seed_offset: 2000  # reject images from patient seed patient_seed + this: a patient no model trains on (phantom/roles.py)
validate_localization: true  # best.pt chosen by the validation patient's mAP and Bayes+R PR area (their mean)
suite: false            # true: also the trained model and its start on the held-out test cohort (colonmapper suite; renders it once, ~35 min)
links: auto             # the cluster links training reads: auto (colonmapper link) | groundtruth (stands in for a person)
colmap:
  deterministic: true   # seeded and single-threaded: every `make demo` reproduces the same summary.json
train:
  queries_per_epoch: 240
  remine_every: 120
  neg_pool: 600
  epochs: 4
  batch_size: 4
  lr: 1.0e-4
  input_size: 160       # the shipped backbone's input (experiments/backbones/backbones.py)
  positive: easy        # benchmarks/learning.py: hard positives undo the pretrained start on held-out patients
  pretrained: phantom   # the shipped phantom-pretrained ResNet-18 (models/weights); phantom_effl2: the shipped Lite2
                        # (3x slower to fine-tune here: the demo would pass 20 min); none: from scratch
  views: 2              # describe at 0 and 180 degrees, as the shipped backbone does (experiments/describe_time/rotations.py)
  augment: false
bootstrap:
  samples: 2000         # one patient's queries: more resamples than the suite's cohort needs
