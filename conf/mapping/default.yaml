# The node-creation rules (mapping/nodes.py), composed by `map` and `live` as their `mapping` block
s_skip: null        # null: from `thresholds` (the paper's: NetVLAD 0.6, GeM 0.92)
n_skip: 7           # EndoMapper 7, C3VD 10
min_matches: null   # null: the matcher's calibrated value
max_images: 10
min_images: 3
compare: last       # last (paper) | all (public code)
match_against: last # last (paper) | middle (public code, C3VD)
min_frame_gap: 0    # public code: 4 (stream frames since the node's last addition)
min_gap_rule: skip  # skip: a frame too soon is skipped | close: it closes the node (public code)
n_skip_count: paper # paper: match after n_skip skips | public: match the n_skip-th similar frame
on_failed_match: drop  # drop (paper): the next frame starts a node | start: the failed frame starts it
keep_last_node: true   # public code: false (the node open at the end is never inserted)
