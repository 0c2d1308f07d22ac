# resnet18 cropped at conv4 (layer3) + MixVPR (Ali-bey et al., WACV 2023)
defaults:
  - /model_defaults@_here_
  - _self_
name: r18_mixvpr
arch: resnet18
aggregation: mixvpr
input_size: [128, 128]
