# colonmapper benchmark protocol=groundtruth query=SEQ database=SEQ out=bench.json
defaults:
  - common
  - _self_
name: null              # the eval table's column; default: the file stem of out
protocol: groundtruth   # groundtruth (phantom / C3VD coverage) | paper (COLMAP clusters + manual links)
query: null
database: null
query_frames: null      # start:stop:step
database_frames: null
overlap: 0.5
min_frame_gap: 50
database_covis: null    # paper protocol: covis file of the database sequence
query_covis: null       # paper protocol, cross: covis file of the query sequence
positives_csv: null
queries_per_cluster: 3
link_positives: false   # paper protocol: true makes every image of a linked cluster a positive (default: labelled pairs only)
out: ???
