# resnet50 cropped at conv4 (layer3) + netvlad
defaults:
  - /model_defaults@_here_
  - _self_
name: r50_netvlad
arch: resnet50
aggregation: netvlad
pretrained: imagenet
