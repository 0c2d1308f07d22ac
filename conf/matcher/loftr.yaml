# kornia LoFTR; weights: outdoor | indoor (kornia hub) | path to a local checkpoint
name: loftr
weights: outdoor
confidence: 0.2
image_size: 256
coarse_threshold: null
min_matches: 100
