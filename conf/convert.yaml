defaults:
  - common
  - _self_
src: ???             # best_model.pth of the published ColonMapper release
out: ???
arch: resnet50
input_size: [480, 640]
