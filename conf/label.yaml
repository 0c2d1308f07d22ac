# colonmapper label covis=covis/SEQ/covis.npz checkpoint=phantom out=DIR [query_covis=covis/OTHER/covis.npz]
# A local page (127.0.0.1) to label the paper's benchmark by hand (linking/labelling.py): queries per COLMAP
# cluster, candidates of other clusters (or of query_covis's sequence against covis's: cross) ranked by the
# checkpoint and verified by the matcher; every answer saved at once to DIR/answers.json, positives.csv and
# cluster_links.csv; a reopened page continues where it stopped. Then:
#   colonmapper benchmark protocol=paper database_covis=covis/SEQ/covis.npz positives_csv=DIR/positives.csv out=b.json
defaults:
  - common
  - matcher@matcher: sift   # the verifier whose inliers rank the candidates and whose matches are drawn
  - _self_
covis: ???              # the database sequence's covis.npz (the covis stage's output)
query_covis: null       # cross: queries from this sequence's clusters; null: intra (other clusters of covis)
checkpoint: phantom     # ranks the candidates (.pt or .onnx)
out: ???                # DIR/draft.json, answers.json, positives.csv, cluster_links.csv
queries_per_cluster: 3  # the paper's 3
shortlist: 30           # most similar images verified by the matcher per query
candidates: 10          # of those, the ones with most inliers shown to the person
mask: auto              # the endoscope's mask for the matcher: auto | none | a PNG
port: 8765              # 0: any free port
host: 127.0.0.1         # the address the page listens on; another one makes it reachable from the network
page: true              # false: only write the draft (no page is served)
