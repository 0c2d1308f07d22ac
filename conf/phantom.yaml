# colonmapper phantom out=DIR patient.seed=7 explorations=2 image_size=256 frames_per_phase=600
defaults:
  - common
  - _self_
out: ???
version: 1            # 1: the texture phantom; 2: the anatomical phantom (docs/phantom.md: its sources and realism)
patient:
  seed: 7
  length_mm: null
explorations: 2
image_size: 256
frames_per_phase: 600
frames: null          # optional start:stop:step snippet of each exploration
camera:
  model: fisheye      # fisheye (equidistant) | pinhole
  fov_deg: 140.0
trajectory:           # multipliers of the average speed; angles in degrees; lateral_offset a fraction of the radius
  entry_speed: 1.0
  withdrawal_speed: 1.0
  jitter_deg: 6.0
  look_around_deg: 18.0
  roll_deg: 25.0
  lateral_offset: 0.3
  pauses: true
  back_and_forth: true
  retroflexion: true
  retroflexion_fraction: 0.08   # of the withdrawal spent retroflexed
nuisances:
  wall_closeup: true
  redout: true
  fluid: true
  motion_blur: true
  overexposed: true
  underexposed: true
nuisance_rate: 1.0    # multiplier of event frequencies
deformation:
  enabled: true
  amplitude_mm: 5.0
  peristalsis: 0.04
appearance:
  vary: true
fluid_pools: 3
reject:
  count: 25
  seed_offset: 1000
workers: 2
fps: 10.0
