# PPO fine-tuning of the pretrained VeteranAD planner in closed loop (DESIGN.md section 7; issue #6).
# First version: the actor/critic knobs only (policies/veteranad_actor.py); the PPO loop's sections come later.

actor:                        # packed action (mode k, refinement delta): plan = P_f[k] + delta
  temperature: 1.0            # k ~ Categorical(S_f / temperature); -> 0 is the pretrained argmax mode
  init_sigma: 0.3             # initial std of the refinement, pre-tanh (learned log_std, per waypoint coordinate)
  delta_max: [1.0, 0.5, 0.05] # [m, m, rad] delta = delta_max * tanh(u) on x, y, heading of every waypoint
  refinement_hidden: 64       # refinement head MLP width on Q_traj (0: one linear layer); its output layer starts at 0

critic:                       # ValueOperator: value MLP on VeteranAD's scene_feature (the actor's model, shared)
  hidden: 64                  # value MLP hidden width
  detach_trunk: true          # true: critic gradients reach only the value head, never the planner
