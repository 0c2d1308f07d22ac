defaults:
  - common
  - _self_
checkpoint: ???
out: ???             # TorchScript file
