# the paper's training: no augmentation. Every key of the augmentation, off (the other options compose this one)
enabled: false
brightness: 0.0      # multiplicative gain drawn in [1 - b, 1 + b]
tint: 0.0            # per-channel gain (white balance), each channel's drawn in [1 - t, 1 + t]
contrast: 0.0        # contrast about the image mean, factor in [1 - c, 1 + c]
gamma: 0.0           # exponent drawn in [1 - g, 1 + g]
specular_p: 0.0      # probability that an image gets specular highlights
specular_max: 3      # at most this many highlights
blur_p: 0.0          # probability of a Gaussian blur
blur_sigma: 1.5      # its largest sigma, in pixels at the network input
roll_deg: 0.0        # rotation about the optical axis drawn in [-r, r]
scale: 0.0           # zoom drawn in [1, 1 + s] (a crop of the centre, resized back)
