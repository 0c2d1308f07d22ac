# @package _global_
# Settings every command shares; Hydra writes nothing unless asked (no outputs/ folders).
defaults:
  - override /hydra/job_logging: none
  - override /hydra/hydra_logging: none
hydra:
  run:
    dir: .
  output_subdir: null
  sweep:             # -m: jobs run where the command runs (their out= says where they write); the sweep's record,
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S}   # multirun.yaml, goes here, and no empty folder per job
    subdir: .
  job:
    chdir: false
device: auto
precision: auto      # describing on a CPU: auto (bfloat16 where the processor has it: AVX512-BF16 / AMX), float32,
                     # bfloat16; descriptors are float32 and L2-normalised either way (CUDA: train.amp / AMP)
overwrite: false
verbose: false
seed: 0
