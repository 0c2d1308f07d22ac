# resnet50 cropped at conv4 (layer3) + gem
name: r50_gem
arch: resnet50
crop: layer3
pretrained: imagenet     # imagenet (torchvision weights in the torch cache) | none | path/to/weights.pth
freeze: layer1        # paper: layer1 frozen
freeze_bn: false
aggregation: gem
num_clusters: 64
gem_p: 3.0
projection: none      # none | linear
out_dim: 256
input_size: [480, 640]
mean: [0.485, 0.456, 0.406]
std: [0.229, 0.224, 0.225]
