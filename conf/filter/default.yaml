# The Bayes filter's options (localization/bayes.py), composed by `localize` and `suite` as their `filter` block
transition: fixed       # fixed: alpha and m below (the paper's) | fitted: the checkpoint's, fitted on its training
                        # data by colonmapper calibrate (train/calibrate.py)
alpha: 0.05
m: 2
top_k: 7
rest: 0.2
score_threshold: null   # null: from `thresholds` (the paper's: 0.5 NetVLAD / 0.9 GeM)
low_score: null         # null: from `thresholds` (the paper's: 0.3 NetVLAD / 0.5 GeM)
likelihood: auto        # auto: rank where the checkpoint has its fitted table, else paper (chosen on the validation
                        # patients, confirmed on the test patients: benchmarks/filter_selection.py; preset=paper: the
                        # paper's) | paper: the top-k rule | calibrated: p(same place | score), the checkpoint's isotonic
                        # fit | tempered: exp((s - max s) / tau) over the top_k nodes | rank: p(true node | score rank)
tau: null               # tempered: the temperature; null: the checkpoint's, fitted by maximum likelihood on its training data
likelihood_floor: 0.001 # tempered and rank: no node's likelihood goes below this
reject_k: 3
w: 3
p_sum_threshold: 0.5
decision: window_mode   # window_mode: accept on the highest p_sum, report the posterior's mode in that window (chosen
                        # as above) | p_sum (the paper's: argmax of the summed probability) | posterior
initial: uniform        # uniform | node:K (0.9 on node K, as the authors' scripts start; K<0 counts from the end)
