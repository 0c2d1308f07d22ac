# what the light source and the scope do to one place (benchmarks/learning.py measures each part)
defaults:
  - none
  - _self_
enabled: true
brightness: 0.3      # gain in [0.7, 1.3]
contrast: 0.3
gamma: 0.3
specular_p: 0.5      # half the images get up to 3 specular highlights
specular_max: 3
blur_p: 0.3
blur_sigma: 1.5      # pixels at the network input
roll_deg: 180.0      # the scope rolls freely about its axis
scale: 0.15          # zoom in [1, 1.15]
