# resnet18 cropped at conv4 (layer3) + netvlad
defaults:
  - /model_defaults@_here_
  - _self_
name: r18_netvlad
arch: resnet18
aggregation: netvlad
input_size: [128, 128]
