# colonmapper pretrain out=DIR [patients=16]: a phantom-pretrained backbone (train/pretrain.py), the stand-in for
# ImageNet weights; then `colonmapper train model.pretrained=DIR/train/best.pt ...`
defaults:
  - common
  - model: r18_gem    # every model option (conf/model_defaults.yaml); the keys below set the pretraining's
  - augment@training.augment: colonoscopy   # the recipe's augmentation (conf/augment/colonoscopy.yaml)
  - mining@training.mining: easy            # every mining option (training.mining.*); the keys below set the recipe
  - optim@training.optim: adam
  - _self_
out: ???
resume: true
patients: 16           # training patients; one more is rendered for validation
first_seed: 1000       # patient seeds first_seed .. first_seed + patients (the demo's patient is 7)
first_seed_v2: 3000    # the same with phantom.version=2: the anatomical phantom's own pretraining patients
explorations: 2        # per patient: the ground-truth pairs between a patient's two explorations are positives too
val_step: 2            # validation queries: 1 withdrawal frame of val_step (intra and cross of the validation patient)
# the shipped backbone (models/weights/phantom_r18_gem.pt) is this recipe, 45 min on 2 CPU cores (+3 min rendering),
# started from phantom_v2 (phantom_r18_gem_v2.pt: patients=8 epochs=10 lr 2e-4, BatchNorm statistics training,
# from phantom_v1: explorations=1 val_step=5 phantom.image_size=128 phantom.frames_per_phase=250
# model.input_size=[96,96] model.pretrained=none, mining 800 queries, lr 3e-4: 13 min from random weights)
phantom:
  version: 1           # 2: the anatomical phantom (docs/phantom.md), patients from first_seed_v2
  image_size: 160
  frames_per_phase: 200
model:
  arch: resnet18
  crop: layer3
  aggregation: gem
  input_size: [160, 160]
  pretrained: phantom_v2
  bn_statistics: fixed   # the start's BatchNorm statistics kept (experiments/heads/heads.py: re-estimating them costs held-out mAP)
training:
  # easy positives: from random weights the hard ones did not fit (the loss stayed at the margin over 600 steps
  # on 4 phantom patients); easy ones do, as a curriculum before the paper's hard fine-tuning
  mining: {positive: easy, queries_per_epoch: 1000, remine_every: 1000, neg_pool: 1500, num_negatives: 5,
           negatives: {source: same}}
  optim: {lr: 1.0e-4, schedule: cosine, warmup_steps: 50}
  train: {epochs: 8, batch_size: 8, patience: 10, seed: 0}
