# colonmapper link covis=[covis/SEQ/covis.npz,...] checkpoint=model.pt out=DIR
# Which COLMAP clusters of a sequence image the same colon place (linking/link.py): what a person links by
# hand for training (cluster_links.csv), decided from descriptor similarity, matcher verification and priors.
defaults:
  - common
  - matcher@link.matcher: sift
  - _self_
covis: ???              # one covis.npz per sequence (the covis stage's output)
checkpoint: null        # .pt or .onnx; null: tiny-image descriptors (a baseline needing no model)
out: ???                # DIR/<sequence>/cluster_links.csv and links.json, DIR/summary.json, DIR/pr.png
into_covis: false       # true: also write cluster_links.csv (and positives.csv) beside each covis.npz (never over one)
link:
  images_per_cluster: 20  # evenly spaced images describe (and verify) a cluster
  top_images: 3           # a pair's similarity: mean of the best 3 image-to-cluster similarities, both ways
  verify: true            # (b) the matcher on the image pairs of the most similar clusters
  candidates: 6           # each cluster verifies its 6 most similar clusters (the others get no verification)
  verify_rank: 2          # a pair's evidence: the 2nd best inlier count over all its image pairs (one lucky pair is not)
  verify_floor: 10        # what unrelated clusters' 2nd best reaches by chance: no evidence below this
  temporal_prior: true    # (c) clusters that follow each other in time (COLMAP broke between neighbours)
  temporal_gap: 6         # frames between one cluster's image and the other's nearest: from here on, not neighbours
  temporal_full: 5        # neighbours this close are surely one place (views 5 frames apart share tissue); the prior
                          # falls linearly to 0 at temporal_gap (a longer break: the scope may have turned away)
  run_gap: 10             # a cluster's frames further apart than this are runs of their own (mirror, alignment)
  mirror_prior: true      # (c) entry and withdrawal pass the same place in opposite order around the cecum
  mirror_sigma: 0.12      # tolerance of the mirrored position, as a fraction of a phase
  turn: auto              # the turning point: auto (the labels' cecum when labelled, else the middle) | a frame
  alignment: true         # (d) the mirror re-placed through the matched frames of the pairs the other parts are sure of
  anchor_threshold: 0.58  # with alignment: pairs whose confidence without it reaches this pin the map
  alignment_sigma: 0.035  # with alignment: tolerance of the placed position, as a fraction of the withdrawal
  # the parts' weights, temporal_full, temporal_gap, anchor_threshold and threshold: chosen on the phantom's
  # validation patients (benchmarks/link_verifier.py; the earlier weights 1, 1, 0.5, 0.5 kept recall 0.46 there)
  weights: {descriptor: 1.0, verification: 1.0, temporal: 3.0, mirror: 0.5, alignment: 1.0}
  positive_inliers: 0     # N > 0: also write positives.csv, frame pairs of linked clusters sharing >= N matcher inliers
                          # (entry and withdrawal views of one place: training's positives across passes); 0: none
  positive_radius: 4      # with positives: frames within 4 of each verified pair are matched too (more positives)
  threshold: 0.3659       # a link is kept when its confidence (weighted mean of the parts above) reaches this: the
                          # lowest reaching precision 0.95 on the validation patients
  verifier: null          # a learned link verifier (a JSON file of linking/verifier.py, fitted on labelled links)
                          # instead of weights/threshold; confidence is then its probability of one place. On the
                          # phantom it does not beat the weights above (benchmarks/link_verifier.py)
  gt_overlap: 0.3         # ground truth (phantom, C3VD): clusters sharing this much tissue are the same place
