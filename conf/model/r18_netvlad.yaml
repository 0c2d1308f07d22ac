# resnet18 cropped at conv4 (layer3) + netvlad
name: r18_netvlad
arch: resnet18
crop: layer3
pretrained: none     # imagenet (torchvision weights in the torch cache) | none | path/to/weights.pth
freeze: layer1        # paper: layer1 frozen
freeze_bn: false
aggregation: netvlad
num_clusters: 64
gem_p: 3.0
projection: none      # none | linear
out_dim: 256
input_size: [128, 128]
mean: [0.485, 0.456, 0.406]
std: [0.229, 0.224, 0.225]
