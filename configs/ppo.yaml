# PPO fine-tuning of the pretrained VeteranAD planner in closed loop (docs/design.md section 7).
# The defaults are the general fine-tuning recipe at its full budget: refinement noise sigma 0.3 (pre-tanh), mode
# temperature 1, KL 0.1 toward the frozen initial actor, the perception frozen and the planning trained, for
# 64 x 1024 = 65,536 env steps (plans at 2 Hz), about an hour on two CPU cores.  No run shipped uses this budget:
# the shipped runs of this recipe stopped at iterations=24 (results/issue15_ppo/), and make demo's short recipe is
# iterations=12 eval.every=4 actor.init_sigma=0.1 actor.temperature=0.5 regularization.coef=0.01
# (rl_veteranad/demo.py; results/issue16_short_ppo/).  Neither has yet moved the closed loop beyond the spread
# between training seeds (the README's results table).
# Every key is typed and checked at start-up (rl_veteranad/train/config.py: PPOConfig).

actor:                        # packed action (mode k, refinement delta): plan = P_f[k] + delta
  temperature: 1.0            # k ~ Categorical(S_f / temperature); -> 0 is the pretrained argmax mode
  init_sigma: 0.3             # initial std of the refinement, pre-tanh (learned log_std, per waypoint coordinate)
  delta_max: [1.0, 0.5, 0.05] # [m, m, rad] delta = delta_max * tanh(u) on x, y, heading of every waypoint
  refinement_hidden: 64       # refinement head MLP width on Q_traj (0: one linear layer); its output layer starts at 0
  mode_residual_hidden: 64    # the residual added to each mode's logit, an MLP on its Q_traj (0: one linear layer);
                              # its output layer starts at 0, so the initial policy is the planner's
  refinement_bev: 0           # 0: the refinement reads each mode's Q_traj alone.  > 0: also F_BEV's cells around the
                              # ego (actor.refinement_window), embedded to this width, beside every mode's Q_traj
                              # (with optim.train=heads the collectors store the window beside the planner's outputs,
                              # 20 KB a frame at the default window)
  refinement_window: [4.0, 16.0, 8.0]  # [m] those cells: behind the ego, ahead of it, to either side (inside F_BEV's
                              # grid; where the pose probe reads the lateral offset to the lane)
  refinement_status: 0        # > 0: the refinement also reads the ego status (speed, acceleration, yaw rate, the
                              # driving command), embedded to this width: the planner's modes barely answer the command
  mode_residual_status: 0     # > 0: the residual on the mode logits also reads it (its own embedding, this width): the
                              # planner's scores pick a roundabout's wrong exit against a left-turn command
  mode_residual_bev: 0        # > 0: the residual on the mode logits also reads F_BEV's cells in refinement_window (its
                              # own embedding, this width): the car ahead and the lanes beside, which the status lacks
                              # (one seed with mode_weight=1: the highway collided as often; docs/experiments.md)
  refinement_agents: 0        # > 0: the refinement also reads a set of agent boxes, each row embedded and the rows
                              # max-pooled to this width: the crossing traffic the window in front may not show
  refinement_agents_from: detected  # detected: the planner's agent boxes (weighed by their validity) | privileged:
                              # the env's true agents, a diagnosis of whether the perception is the gap
  compile: false              # the collectors and val episodes plan with torch.compile's VeteranAD planning (minutes
                              # to compile cold in each worker process, seconds from inductor's disk cache; outputs
                              # within 1e-5 of eager) | false: eager

critic:                       # ValueOperator (policies/veteranad_actor/ make_critic)
  hidden: 64                  # value MLP hidden width
  inputs: privileged          # privileged: the env's true agents, ego status and privileged_state (an asymmetric
                              # critic; the actor stays camera-only) | scene_feature: the actor's own | both

# ---------------------------------------------------------------- the PPO loop (python -m rl_veteranad.train.ppo)
run_dir: runs/ppo             # checkpoints (last.pt, best.pt), logs (CSV + TensorBoard), config, learning curve
model: tiny                   # configs/model/<name>.yaml; the --init checkpoint must have been trained with it
anchors: null                 # null: the --init checkpoint's anchors; or a file (data/demos/anchors.pt) they must equal
scenarios: [highway, merge, roundabout, intersection]   # the training mix, round-robin over the workers
env:                          # env-config overrides (any configs/env/*.yaml key, e.g. env.duration=20), for training
                              # and evaluation; checked against the env's own config at start-up
  reward: {form: pdms}        # the step reward: pdms (weighted PDMS sub-scores) | progress (CaRL-style)
  plan: {invalid: clip}       # clip absurd exploratory plans instead of raising (raise | clip)
  compute_labels: false       # BEV / box / depth labels: the training envs compute them when aux.coef > 0
iterations: 64                # collect -> GAE -> update cycles
seed: 0                       # torch seed and env seeds, re-derived every iteration (resume reproduces them)
threads: 2                    # torch CPU threads of the learner
device: auto                  # the learner's (GAE, the update): auto (CUDA when visible) | cpu | cuda[:N];
                              # the collectors and the val episodes run a CPU copy of the actor, synced every update

collector:
  backend: local              # local | ray (torchrl's RayCollector, one remote collector per worker; pip install .[ray])
  workers: 2                  # 1: in-process; >1: MultiSyncCollector over worker processes (OMP_NUM_THREADS=1)
  frames_per_batch: 1024      # frames per iteration, over all workers and scenarios
  reset_every_iteration: true # every iteration starts fresh episodes from seeds seed + 1000 * iteration
  timeout_s: 120              # [s] a batch not gathered within this (a batch takes ~25 s here): a worker stopped
                              # answering (the message names each worker's state)
  restarts: 2                 # a worker that died or hung: a new collector, with the learner's weights, collects
                              # the iteration again from its seeds; past this many in a run, the run stops
                              # (exit 75, last.pt holds the last finished iteration, --resume goes on)
  envs_per_scenario: 1        # envs of each scenario side by side in its worker (a SerialEnv): the actor plans for all
                              # of a worker's envs in one batch, which shares the planning's per-op cost among them
  scenes: true                # with optim.cache_perception: the collectors send each frame's perceived Scene with
                              # the batch (the tiny model's: 640 KB a frame), so the learner perceives no frame
                              # again (~7 s of a ~60 s iteration here); false: the learner perceives the batch
                              # (add_scenes), for a model whose scenes would not fit memory
  ray:                        # backend=ray only
    address: null             # null: start a local Ray instance; "auto" or "ray://host:10001": join a cluster
    num_cpus: null            # CPUs of the local instance (null: all); ignored when joining a cluster
    cpus_per_worker: 1        # Ray resources of each remote collector
    memory_gb: 2.0

loss:                         # torchrl ClipPPOLoss + GAE (normalize_advantage on)
  gamma: 0.99
  lmbda: 0.95
  clip_epsilon: 0.2
  entropy_coef: 0.0           # the refinement is a Gaussian: entropy bonus off by default
  critic_coef: 0.5

optim:
  lr: 1.0e-4                  # Adam, the actor
  perception_lr: 1.0e-4       # Adam, the perception parts not in optim.frozen (the aux losses train them)
  critic_lr: 1.0e-3           # Adam, the critic (its value targets are O(10): at 1e-4 it never caught up)
  lr_schedule: linear         # linear | constant; linear decays to lr * lr_final_fraction over all updates
  lr_final_fraction: 0.0
  epochs: 2                   # passes over each batch (the update costs ~1.3 s per 128 frames and pass)
  minibatch_size: 128
  max_grad_norm: 0.5          # clips the gradient of each group apart: the actor, the perception, the critic
  critic_warmup_iterations: 2 # the first N iterations update only the critic (its value head)
  critic_warmup_epochs: 10    # passes over the batch in those iterations (the value loss alone costs little)
  frozen: [image_encoder, image_to_bev, agent_decoder, bev_head]  # no gradients (of image_encoder, image_to_bev, bev_head,
                              # agent_decoder, planning): the RL gradient moves the planning only; the perception
                              # stays as imitation left it, and an update costs 0.65x (docs/experiments.md)
  max_non_finite_steps: 3     # a step with a NaN / inf loss or gradient is skipped (train/skipped_steps); this
                              # many in a row stop the run, last.pt keeping the last finished iteration
  train: planning             # what the RL gradient trains: planning (the planning and the heads; the perception as
                              # optim.frozen says) | heads (the planner frozen whole: the refinement head, the mode
                              # residual, log_std and the critic learn on the planner outputs the collectors store
                              # with each frame, 7 KB, 27 KB with actor.refinement_bev's window; an update is small
                              # MLPs only)
  cache_perception: true      # the perception runs once per frame and batch, not in every pass and for the KL
                              # targets: the RL gradient stops at the scene it perceived, so what of image_encoder,
                              # image_to_bev, agent_decoder is not frozen learns from the aux losses alone

regularization:               # toward the frozen pretrained policy (a frozen copy of the initial actor)
  kind: kl                    # kl: KL(current || frozen) on the batch's packed actions | bc: L1 of deterministic plans | none
  coef: 0.1

aux:                          # the imitation's perception losses (rl_veteranad/model/losses.py) during PPO
  coef: 0.0                   # times the model config's weighted L_BEV + L_agent [+ L_heatmap + L_depth] on the
                              # labels the training envs give with each frame; they train the perception parts not
                              # in optim.frozen.  0: off (the labels are not computed)
  frames: 32                  # of each (shuffled) minibatch, the first this many frames: the aux forward and
                              # backward through the perception costs ~4x the PPO loss's per frame

guidance:                     # on-policy expert guidance (DAgger's idea in the PPO update): the training envs label
                              # every visited state with PDM-Closed's plan from it (env expert_plan_label, one plan a
                              # step), and the update adds coef x the imitation loss toward it on the batch's states
  coef: 0.0                   # 0: off (no labels are computed)
  final_fraction: 1.0         # the weight decays linearly to coef x this over the iterations (DAPG decays its own)
  mode_weight: 1.0            # cross-entropy of the mode logits toward the mode mode_target names
  mode_target: nearest        # nearest (that mode everywhere) | out_of_reach (that mode only where the driven mode
                              # strays across from the expert plan past 0.95 x delta_max, the driven mode itself
                              # elsewhere: the mode choice is taught where to go, not the expert's speed)
  plan_weight: 1.0            # L1 [m, m, rad] of a mode's mean refined plan (P_f[k] + delta_max tanh(mu_k)) to it,
                              # moved into 0.95 x delta_max of P_f[k] (what the refinement can reach); frames whose
                              # label is no plan (env expert_plan_valid false) count in neither term
  refined_mode: nearest       # the mode that L1 pulls: nearest (the one nearest the expert plan, the imitation's
                              # winner-takes-all) | driven (the argmax mode: the plan the policy executes, refined
                              # toward the expert within delta_max)
  brake_weight: 1.0           # the frames where the expert brakes beyond the refined mode's reach (its 4 s waypoint
                              # under half the mode's P_f and more than 0.95 x delta_max short of it: a stop at a
                              # junction the mode drives through) weigh this many times the others in both terms
                              # (a weighted mean): the status recipe's intersection collisions came after such
                              # states, the refinement braking a fraction of what its reach allowed (one seed at
                              # 5 collided as often and waited more: docs/experiments.md)
  ppo: true                   # false: no clipped surrogate and no entropy bonus (the critic still learns): DAgger on
                              # the policy's own states, the baseline that says what the reward adds to the expert
  aggregate_frames: 0         # 0: the imitation loss joins each PPO minibatch, on that batch's states only.  > 0:
                              # DAgger's aggregate (rl_veteranad/train/ppo_dagger.py): every iteration's labelled
                              # frames are kept (<run_dir>/dagger/, the newest this many), and after each PPO update
                              # the heads are fitted toward the expert on all of them (optim.train=heads only)
  fit_steps: 64               # Adam steps on the aggregate after each update (a fresh Adam every iteration)
  fit_minibatch_size: 256     # frames drawn from the aggregate per step
  fit_lr: 1.0e-3              # the fit's step size, times the guidance weight (coef, decaying to final_fraction)
  fit_max_grad_norm: 1.0      # clips the fit's gradient (the PPO update's max_grad_norm is its own)

eval:
  every: 8                    # iterations between closed-loop evaluations (and at the last iteration)
  episodes: 3                 # val-seed episodes per scenario, deterministic actor
  workers: 2                  # processes the val episodes run in, one thread each (1: in the learner's process,
                              # on its threads; measured on the demo's 12 episodes: 24 s in 2, 31 s in 1)
  perception_episodes: 1      # VeteranAD's perception measured on the stored expert drives of this many val seeds
                              # per scenario (<run_dir>/val_frames, made once): val/perception/* (0: off)
  env: {}                     # extra env overrides for evaluation only
  best_by: at_fault_then_pdms # best.pt keeps the val with the fewest at-fault collisions, then the highest PDMS
                              # (per-step PDMS barely charges a collision: the episode ends there) | pdms
