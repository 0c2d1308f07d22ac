# resnet18 cropped at conv4 (layer3) + gem
defaults:
  - /model_defaults@_here_
  - _self_
name: r18_gem
arch: resnet18
aggregation: gem
input_size: [128, 128]
