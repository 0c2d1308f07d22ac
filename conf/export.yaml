defaults:
  - common
  - _self_
checkpoint: ???
out: ???             # .onnx -> ONNX (needs colonmapper[onnx]); any other suffix (.ts, .pt) -> TorchScript
format: auto         # auto (by the suffix of out) | torchscript | onnx | checkpoint (a colonmapper checkpoint again)
frame_size: null     # [height, width] of the frames the deployment feeds; null: the checkpoint's input size
views: null          # 1, 2 or 4: describe at that many rolls (model.views); null: the checkpoint's. Thresholds fitted at
                     # other views are left out (colonmapper calibrate fits them again)
