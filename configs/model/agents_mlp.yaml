# AgentsMLP (rl_veteranad/model/agents_mlp.py): the PPO-from-scratch baseline on the PRIVILEGED agents table + ego_status,
# no cameras.  Every knob of AgentsMLPConfig; a key it does not know is refused.
planner: agents_mlp           # which planner class this config describes (absent: VeteranAD)
agents: 16                    # rows of the agents table (the env's agents_max)
modes: 20                     # M anchored plans (the anchors file's)
steps: 8                      # T poses at 0.5 s
channels: 64                  # C of scene_feature (the critic's input) and of the per-mode features
hidden: 128                   # hidden width of the agent, scene and mode MLPs
layers: 2                     # hidden layers of each MLP
position_scale: 32.0          # [m] positions enter the MLPs divided by this (as configs/model/tiny.yaml)
speed_scale: 10.0             # [m/s] likewise speeds
