name: adam
lr: 1.0e-05
weight_decay: 0.0
momentum: 0.9
