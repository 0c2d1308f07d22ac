name: sgd
lr: 1.0e-03
weight_decay: 0.0
momentum: 0.9
