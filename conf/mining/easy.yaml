# The paper's mining (mining/hard.yaml) with the easy positive: the most similar image of the pool of 10
defaults:
  - hard
  - _self_
positive: easy
