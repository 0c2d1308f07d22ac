# the paper's training: no augmentation
enabled: false
