# resnet18 cropped at conv4 (layer3) + BoQ, bag of learnable queries (Ali-bey et al., CVPR 2024)
defaults:
  - /model_defaults@_here_
  - _self_
name: r18_boq
arch: resnet18
aggregation: boq
input_size: [128, 128]
