defaults:
  - common
  - _self_
checkpoint: ???
sequence: ???        # a path or a list of paths
format: auto
frames: null
out: ???             # a .npz store or an hloc .h5 file (one sequence), or a folder of them
store: auto          # auto (by out's suffix: .h5/.hdf5 -> hloc) | npz (reused by map/localize) | hloc (global_descriptor per image)
batch_size: 32
num_workers: null      # null: 2 decoding processes with CUDA, in-process on CPU
