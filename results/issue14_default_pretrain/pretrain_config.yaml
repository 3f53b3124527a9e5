run_dir: runs/default
model: tiny
data:
  root: data/default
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
