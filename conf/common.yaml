# @package _global_
# Settings every command shares; Hydra writes nothing unless asked (no outputs/ folders).
defaults:
  - override /hydra/job_logging: none
  - override /hydra/hydra_logging: none
hydra:
  run:
    dir: .
  output_subdir: null
  sweep:
    dir: multirun
    subdir: ${hydra.job.num}
device: auto
overwrite: false
verbose: false
seed: 0
