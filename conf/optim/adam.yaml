name: adam
lr: 1.0e-05
weight_decay: 0.0
momentum: 0.9
schedule: constant     # constant | cosine (decay to min_lr_ratio over all epochs)
warmup_steps: 0        # linear warm-up over this many optimiser steps
min_lr_ratio: 0.01
