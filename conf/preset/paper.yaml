# @package _global_
# The paper's rules exactly (docs/fidelity.md): its fixed thresholds, the top-k likelihood, argmax p_sum, the max
# reject rule for SI+R: `colonmapper localize ... preset=paper` (and `suite ... preset=paper`).
filter:
  alpha: 0.05
  m: 2
  top_k: 7
  rest: 0.2
  likelihood: paper
  decision: p_sum
  w: 3
  p_sum_threshold: 0.5
  initial: uniform
si_reject: max
thresholds: paper
