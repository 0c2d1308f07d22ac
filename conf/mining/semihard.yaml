# The paper's mining (mining/hard.yaml) with the semi-hard positive: the median of the pool of 10 by similarity
defaults:
  - hard
  - _self_
positive: semihard
