defaults:
  - common
  - _self_
checkpoint: ???
sequence: ???        # a path or a list of paths
format: auto
frames: null
out: ???             # a .npz store (one sequence) or a folder of stores
batch_size: 32
num_workers: null      # null: 2 decoding processes with CUDA, in-process on CPU
