# The paper's mining: 1 positive per query (hard: the least similar of 10 random covisible images), 10 hardest negatives
positive: hard          # easy | semihard | hard
pos_pool: 10
positive_source: any     # any | other: positives only from another sequence than the query's (cross_covis)
labelled_share: null     # share of each epoch's queries from frames with a labelled positive (positives.csv); null: uniform
neg_pool: 5000
num_negatives: 10
negatives:
  source: same          # same | other | both
queries_per_epoch: 5000
remine_every: 1000
fp16_bank: auto         # fp16 descriptor bank when it would exceed 2 GiB
min_shared_points: 1
gt_min_overlap: 30      # ground-truth covisibility files: overlap (%) that makes a positive
