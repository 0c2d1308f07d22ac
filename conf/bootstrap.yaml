# Paired bootstrap intervals (evaluation/bootstrap.py), shared by `suite` and `eval`: a resample draws patients with
# replacement, then contiguous blocks of queries inside each; both models are scored on the same resample
bootstrap:
  samples: 1000
  block: 10                 # contiguous frames (queries) per resampled block
  level: 0.9
  seed: 0
