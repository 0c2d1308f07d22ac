# Offline matcher (no weights): SIFT + ratio test + RANSAC inliers.
# min_matches calibrated on the phantom (docs/results.md, "mapping_stats"): the paper's 100 is for LoFTR matches.
name: sift
ratio: 0.8
ransac_px: 2.0
max_features: 2000     # SIFT keypoints per image
root: false            # true: RootSIFT descriptors (Hellinger kernel); measured in benchmarks/link_matchers.py
image_size: null       # frames resized to this height before matching (min_matches scales with it); null: as they are
min_matches: 10        # at 256 px; calibration: benchmarks/mapping_stats.py (docs/results.md)
