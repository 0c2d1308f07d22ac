# colonmapper live checkpoint=model.pt map=DIR/map.npz source=VIDEO reject=REJECT_DIR [out=DIR] [serve=8000]
# (leave map= out to grow the map while localizing: out=DIR receives it)
defaults:
  - common
  - filter: default   # the Bayes filter's options, as `localize` takes them (conf/filter/default.yaml)
  - matcher: sift     # without map=: the matcher that cuts nodes and verifies loop closures
  - mapping: default  # without map=: the node rules (conf/mapping/default.yaml)
  - _self_
  - preset: null      # preset=paper | public_code: the paper's rules / the authors' code (conf/preset/)
checkpoint: ???       # a checkpoint, an ONNX export or `phantom` (the shipped backbone)
map: null             # a map.npz of this model; null: grow the map on the stream (topological SLAM)
source: ???           # a video file, a frame folder or a camera index (0, 1, ...)
format: auto          # as localize: auto | folder | video | c3vd | endomapper | phantom
source_fps: null      # null: a video's own rate (a frame folder: folder_fps; a camera: what it reports)
folder_fps: 50.0      # the rate of a frame folder, which carries none: EndoMapper's
realtime: true        # true: a file plays at its rate and frames are dropped when behind | false: as fast as possible
threads: 1            # torch intra-op threads while live runs (null: torch's default, one per core). On 2 cores
                      # beside one busy process, 1 thread: p95 70 ms, nothing dropped; the default: p95 196 ms, 5 %
                      # dropped; quiet, the default is quicker (34 against 52 ms a frame) and both keep up at 1 of 5
                      # frames at 50 fps (benchmarks/live.py --part busy, docs/results.md "live")
pipeline: true        # without map=: describe the next frame (descriptor, SIFT features) while this one is matched:
                      # the same answers, 1.18-1.41x as fast on 2 cores (benchmarks/live.py --part pipeline). false:
                      # one frame at a time, as always with map= (a filter step is too quick to overlap)
warn_drop_rate: 0.05  # say so on the console when more than this share of due frames was dropped (the machine is busy)
every: 5              # localize 1 frame of `every` (the paper's 1 of 5)
reject: null          # folder of wall/fluid images (the paper used 25)
labels: null          # frame,label CSV (default: the source folder's labels.csv): regions of a grown map's nodes
thresholds: checkpoint  # checkpoint | paper (as localize)
stall_timeout: 10.0   # seconds without a frame before the source counts as stalled
max_frames: null      # stop after this many answered frames
allow_stretch: false  # accept frames whose aspect ratio differs from the model's input (they are stretched)
mask: auto            # without map=: the endoscope's mask for the matcher, as map takes it (auto | none | path.png)
loop:
  min_gap: 10         # a revisit is of a node at least this many nodes older than the open one
  min_matches: null   # matcher inliers that make a check pass (the best of the old node's keyframes: first, middle,
                      # last); null: match_factor x mapping.min_matches (14 at 256 px)
  match_factor: 1.4   # with min_matches null
  candidates: 2       # old nodes of the best descriptor scores each frame is checked against
  frames: 3           # a node revisits a scored candidate where this many of its frames pass (a chance match comes alone)
  track_nodes: 8      # a revisit found predicts the next ones for this many nodes (the withdrawal walks the entry back);
                      # 0: no track
  track_radius: 1     # the predicted old node and this many either side are checked by every frame
  track_factor: 1.0   # a predicted node's checks pass at track_factor x mapping.min_matches inliers (10 at 256 px)
  track_frames: 1     # ... in this many of the node's frames
  track_slope: -1.0   # old nodes per new node while one revisit gives no direction (-1: the withdrawal)
  fill: 4             # nodes between two revisits at most fill + 1 apart revisit the old nodes between theirs
                      # (0: none). All chosen on validation patients (benchmarks/live.py)
  verifier: null      # a loop verifier (JSON, benchmarks/live.py --save-verifier; `phantom`: the shipped one, for
                      # checkpoint=phantom): a node revisits the candidate of the highest probability at its threshold,
                      # the floors above then only shape its evidence. null: the floors decide (the learned one ties)
serve: null           # a port: serve the live page on http://127.0.0.1:PORT/?token=... (the URL printed on stderr)
serve_host: 127.0.0.1 # the address the page listens on; another one makes it reachable from the network
linger: 0.0           # seconds the page keeps serving after the stream ends
out: null             # a folder: frames.jsonl, summary.json (and map.npz when it grows); null: JSON lines on stdout
