# python -m rl_veteranad.pretrain: expert demonstrations -> K-means anchors -> imitation (DESIGN.md sections 6, 8).

data:                         # rl_veteranad/data.py: collection into memory-mapped TensorDict shards (resumable)
  root: data/demos            # dataset directory; one dataset per env config (another config is refused)
  expert: pdm-closed          # the demonstrator, a built-in policy
  scenarios: [highway, merge, roundabout, intersection]
  train_seeds: 24             # episodes per scenario, the first seeds of the train split
  val_seeds: 4                # episodes per scenario, the first seeds of the val split
  shard_size: 4               # episodes per shard (one worker task, held in memory: ~93 KB a frame)
  workers: 2                  # collection worker processes; 1 runs in-process
  env: {}                     # env-config overrides for collection (e.g. cameras: paper); part of the dataset's identity

anchors:                      # rl_veteranad/anchors.py: K-means over the train frames' future plans
  num_anchors: 20             # M, the paper's 20 anchored trajectories
  seed: 0                     # KMeans random_state
  n_init: 10                  # KMeans restarts; the best inertia wins
