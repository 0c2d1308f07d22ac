# resnet50 cropped at conv4 (layer3) + gem
defaults:
  - /model_defaults@_here_
  - _self_
name: r50_gem
arch: resnet50
aggregation: gem
pretrained: imagenet
