run_dir: /work/main/runs/abl16/no_depth_supervision
model: configs/model/ablations/tiny_no_depth_supervision.yaml
data:
  root: /work/main/data/abl16
  expert: pdm-closed
  scenarios:
  - highway
  - merge
  - roundabout
  - intersection
  train_seeds: 40
  val_seeds: 4
  shard_size: 4
  workers: 2
  env: {}
  train_seeds_by_scenario: {}
  train_plan_noise: 0.0
  worker_timeout_s: 120.0
anchors:
  num_anchors: 20
  seed: 0
  n_init: 10
training:
  epochs: 6
  batch_size: 16
  lr: 0.002
  weight_decay: 0.0001
  grad_clip: 1.0
  seed: 0
  threads: 2
  device: auto
  log_every: 10
  warmup_steps: 100
  sampling: shuffle
  imitation_target: driven
  max_non_finite_steps: 3
