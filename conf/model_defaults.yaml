# What every descriptor shares unless its option says otherwise (conf/model/<name>.yaml compose this file;
# checkpoints whose config lacks a key get it from here). The paper: ResNet cropped at conv4, layer1 frozen.
crop: layer3          # the last backbone stage kept: layer1 .. layer4
pretrained: none      # imagenet (torchvision weights in the torch cache) | none | path/to/weights.pth
freeze: layer1        # paper: layer1 frozen (only when the backbone starts from pretrained weights)
freeze_bn: false
bn_statistics: train  # train (BatchNorm statistics follow the training batches) | fixed (every BatchNorm keeps the
                      # start's statistics; its scale and shift still learn)
num_clusters: 64      # NetVLAD
gem_p: 3.0            # GeM
gem_prenorm: true     # GeM on L2-normalised local features
mix_depth: 4          # MixVPR: feature-mixer blocks
mix_mlp_ratio: 1.0    # MixVPR: hidden width / positions
mix_out_channels: 256 # MixVPR: descriptor = out_channels x out_rows
mix_out_rows: 4
boq_dim: 128          # BoQ: local features projected to this (32 per attention head)
boq_queries: 16       # BoQ: learned queries per block
boq_layers: 2         # BoQ: blocks
boq_rows: 8           # BoQ: descriptor = dim x rows
projection: none      # none | linear
out_dim: 256          # with projection=linear
input_size: [480, 640]
views: 1              # describe time (eval mode): the mean descriptor of the input turned by 0 / 180 degrees (2) or
                      # by quarter turns (4, square input_size only); a colonoscope rolls, a convolution does not
mean: [0.485, 0.456, 0.406]
std: [0.229, 0.224, 0.225]
