# @package _global_
# Every rule as github.com/jmorlana/ColonMapper has it (docs/fidelity.md): `colonmapper map|localize ... preset=public_code`.
# The authors start some runs at a chosen node: add filter.initial=node:K (node:-1 = the last node).
mapping:
  compare: all            # skip when similar to any image of the node
  n_skip: 7
  n_skip_count: public    # the 7th similar frame is matched
  min_frame_gap: 4        # an addition needs > 3 frames since the last update ...
  min_gap_rule: close     # ... or the node closes
  on_failed_match: drop
  keep_last_node: false
filter:
  likelihood: paper
  decision: p_sum
  w: 3
si_reject: max
thresholds: paper       # the authors' constants, whatever the checkpoint was calibrated to
pr_public_grid: true
