# python -m rl_veteranad.train.pretrain: expert demonstrations -> K-means anchors -> imitation (docs/design.md sections 6, 8).

run_dir: runs/pretrain        # checkpoints (last.pt, best.pt), logs (CSV + TensorBoard), config, anchor plot
model: tiny                   # configs/model/<name>.yaml (paper: the GPU config)

data:                         # rl_veteranad/data/: collection into memory-mapped TensorDict shards (resumable)
  root: data/demos            # dataset directory; one dataset per env config (another config is refused)
  expert: pdm-closed          # the demonstrator, a built-in policy
  scenarios: [highway, merge, roundabout, intersection]
  train_seeds: 40             # episodes per scenario, the first seeds of the train split
  train_seeds_by_scenario: {} # {scenario: episodes} instead of train_seeds (docs/experiments.md)
  train_plan_noise: 0.0       # [rad] std of a rotation of every executed expert plan in train (DART); 0: none
  val_seeds: 4                # episodes per scenario, the first seeds of the val split
  shard_size: 4               # episodes per shard (one worker task, held in memory: ~135 KB a frame)
  workers: 2                  # collection worker processes; 1 runs in-process
  worker_timeout_s: 120       # [s] no shard finished for this long: a worker hung, its pool is killed and the
                              # unfinished shards are collected again (twice at most); a shard takes ~10 s here
  env: {}                     # env-config overrides for collection (e.g. cameras: paper); part of the dataset's identity

anchors:                      # rl_veteranad/data/anchors.py: K-means over the train frames' future plans
  num_anchors: 20             # M, the paper's 20 anchored trajectories
  seed: 0                     # KMeans random_state
  n_init: 10                  # KMeans restarts; the best inertia wins

training:                     # the paper: AdamW lr 2e-4, weight decay 1e-4, batch 32, 16 epochs (on GPUs)
  epochs: 6
  batch_size: 16
  lr: 2.0e-3                  # AdamW, cosine-annealed to 0 over the run after the warmup (docs/experiments.md)
  warmup_steps: 100           # optimizer steps of linear warmup from 0
  sampling: shuffle           # shuffle | balanced: each scenario drawn equally often, with replacement
  imitation_target: driven    # driven: the future the expert drove | planned: its plan (needed with plan noise)
  weight_decay: 1.0e-4
  grad_clip: 1.0              # max gradient norm
  max_non_finite_steps: 3     # a step with a NaN / inf loss or gradient is skipped (train/skipped_steps); this many in a
                              # row stop the run (exit 65), last.pt keeping the last finished epoch
  seed: 0                     # model init and the per-epoch shuffles
  threads: 2                  # torch CPU threads
  device: auto                # auto (cuda when visible) | cpu | cuda
  log_every: 10               # optimizer steps between training-loss log lines
