# colonmapper train data.covis=[...] data.val_benchmark=val.json model=r50_netvlad mining.positive=hard out=DIR
defaults:
  - common
  - model: r50_netvlad
  - mining: hard
  - optim: adam
  - augment: none
  - _self_
data:
  covis: ???
  cross_covis: null     # [cross_covis.npz,...]: pairs across two of the training sequences (two explorations of one
                        # patient): positives, never negatives; mining.positive_source=other trains on these alone
  val_benchmark: null   # frames the model never trains on (held-out sequences)
  monitor: null         # {name: benchmark.json}: held-out curves logged every epoch, never used to choose
train:
  batch_size: 4          # queries per step (each with 1 positive and 10 negatives)
  loss: triplet          # triplet (the paper's) | multisimilarity (Wang et al. 2019; pip install 'colonmapper[metric]')
  margin: 0.1            # triplet: on L2 distances
  ms_alpha: 2.0          # multisimilarity: positive weight (the loss's published defaults)
  ms_beta: 50.0          # multisimilarity: negative weight
  ms_base: 0.5           # multisimilarity: the similarity the pairs are measured against
  epochs: 30
  patience: 5
  validate_start: true   # validate the start before the first epoch (epoch -1): best.pt stays the start unless an epoch beats it
  amp: true              # CUDA only
  cpu_autocast: float32  # CPU steps: float32 | bfloat16 | auto (bfloat16 for ResNets where the processor has it:
                         # 1.7x a step, but the demo's one run validated lower, so not the default)
  cpu_layout: channels_last  # CPU steps' memory layout: channels_last (faster for every shipped backbone,
                         # benchmarks/precision.py) | contiguous (the default layout)
  seed: 0
  describe_batch: 64
  tb_triplets: 4
  checkpoint_every: 1    # last.pt also after every N mining rounds inside an epoch (0: at epoch ends only)
  bank_max_gib: 8.0      # training images kept decoded at input size; past this the least recently used are re-read
  netvlad_init_images: 200
  log_every: 10
calibrate: true        # fit mapping/localization thresholds of best.pt on the training data at the end
resume: true           # continue out/last.pt; a run started with other settings is refused (resume=force continues it)
out: ???
