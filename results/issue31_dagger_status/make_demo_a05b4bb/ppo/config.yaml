actor:
  temperature: 0.5
  init_sigma: 0.1
  delta_max:
  - 2.0
  - 2.0
  - 0.2
  refinement_hidden: 64
  mode_residual_hidden: 64
  refinement_bev: 64
  refinement_window:
  - 4.0
  - 16.0
  - 8.0
  refinement_status: 16
  mode_residual_status: 0
  mode_residual_bev: 0
  refinement_agents: 0
  refinement_agents_from: detected
  compile: false
critic:
  hidden: 64
  inputs: privileged
run_dir: runs/demo/ppo
model: tiny
anchors: null
scenarios:
- highway
- merge
- roundabout
- intersection
env:
  reward:
    form: progress
  plan:
    invalid: clip
  compute_labels: false
iterations: 8
seed: 0
threads: 2
device: auto
collector:
  backend: local
  workers: 2
  frames_per_batch: 1024
  reset_every_iteration: true
  ray:
    address: null
    num_cpus: null
    cpus_per_worker: 1.0
    memory_gb: 2.0
  timeout_s: 120.0
  restarts: 2
  scenes: true
  envs_per_scenario: 2
loss:
  gamma: 0.99
  lmbda: 0.95
  clip_epsilon: 0.2
  entropy_coef: 0.0
  critic_coef: 0.5
optim:
  lr: 0.0001
  perception_lr: 0.0001
  critic_lr: 0.001
  lr_schedule: linear
  lr_final_fraction: 0.0
  epochs: 2
  minibatch_size: 128
  max_grad_norm: 0.5
  critic_warmup_iterations: 0
  critic_warmup_epochs: 10
  frozen:
  - image_encoder
  - image_to_bev
  - agent_decoder
  - bev_head
  cache_perception: true
  max_non_finite_steps: 3
  train: heads
regularization:
  kind: none
  coef: 0.1
aux:
  coef: 0.0
  frames: 32
guidance:
  coef: 1.0
  final_fraction: 1.0
  mode_weight: 0.0
  mode_target: nearest
  plan_weight: 1.0
  refined_mode: driven
  brake_weight: 1.0
  ppo: false
  aggregate_frames: 30000
  fit_steps: 250
  fit_minibatch_size: 256
  fit_lr: 0.001
  fit_max_grad_norm: 1.0
eval:
  every: 4
  episodes: 3
  workers: 2
  perception_episodes: 0
  env: {}
  best_by: pdms
