# Offline matcher (no weights): SIFT + ratio test + RANSAC inliers.
# min_matches calibrated on the phantom (README, "Mapping"): the paper's 100 is for LoFTR matches.
name: sift
ratio: 0.8
ransac_px: 2.0
min_matches: 15        # at 256 px; see the README (Mapping) for the calibration
