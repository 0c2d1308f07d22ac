defaults:
  - common
  - _self_
checkpoint: ???
out: ???             # .onnx -> ONNX (needs colonmapper[onnx]); any other suffix (.ts, .pt) -> TorchScript
format: auto         # auto (by the suffix of out) | torchscript | onnx
frame_size: null     # [height, width] of the frames the deployment feeds; null: the checkpoint's input size
