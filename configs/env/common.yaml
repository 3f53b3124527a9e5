# Settings shared by every veteranad/* scenario (docs/design.md sections 3-5).
# Scenario files (highway.yaml, ...) override these; the command line overrides both.
simulation_frequency: 10      # [Hz] simulator and tracker rate
policy_frequency: 2           # [Hz] one plan every 0.5 s
duration: 40                  # [s] time limit of an episode (truncation)
route_length: 600             # [m] the episode's route, from the ego's start
vehicles_count: 20            # other vehicles at reset
other_vehicles_type: envs.scenarios.TrafficVehicle   # highway-env's IDMVehicle, kept from reversing
other_vehicles_check_collisions: false   # as highway-fast: only the ego checks collisions (O(N) not O(N^2))
perception_range: 80.0        # [m] agents farther than this are not observed nor scored
agents_max: 16                # rows of `agents` / `agent_boxes`
bev:                          # ego-frame BEV label grid; cell (i, j) centre: x = x_min + (i+0.5) res, y = y_min + (j+0.5) res
  x_min: -32.0                # [m] behind the ego
  x_max: 96.0                 # [m] ahead (a 4 s plan at 24 m/s reaches 96 m)
  y_min: -32.0                # [m] right
  y_max: 32.0                 # [m] left
  resolution: 1.0             # [m]
cameras: tiny                 # camera rig (configs/env/cameras/<name>.yaml), or null for no images
privileged_state: false       # observation privileged_state (envs/driving_env.py PRIVILEGED_STATE_FIELDS), for PPO's critic
compute_labels: true          # bev_semantics / agent_boxes in info (off for pure RL throughput)
expert_plan_label: false      # info["expert_plan"]: the PDM-Closed plan from the observed state (costs one plan per step)
plan:
  invalid: raise              # raise | clip: what to do with a physically absurd plan (non-finite always raises)
  max_speed: 45.0             # [m/s] implied by consecutive poses
  max_lateral: 60.0           # [m] |y| of any pose in the ego frame
  max_backward: 2.0           # [m] a plan may not reverse by more than this
reward:
  form: pdms                  # pdms: NC*DAC*(5 EP + 5 TTC + 2 C)/12 | progress: CaRL-style EP * NC * DAC * penalties
  progress_reference: speed_limit   # speed_limit: EP normalized by driving the route's limit | pdm_closed: by the PDM-Closed plan (costly)
  ttc_penalty: 0.5            # progress form: factor (1 - ttc_penalty) when TTC fails
  comfort_penalty: 0.2        # progress form: factor (1 - comfort_penalty) when comfort fails
  terminal_penalty: 0.0       # subtracted on an at-fault collision or leaving the road
  comfort_window: 15          # ego states (1.5 s) over which step comfort is judged
lane_departure:               # an early failure signal for RL (RAD, 2025): end the episode before a drift leaves the road
  terminate: false            # true: a departure terminates the episode (info lane_departure), less the penalty below
  reference: route            # route: the route's centreline | lanes: the nearest lane's (where lane changes are driving)
  max_distance: 2.0           # [m] of the ego's centre from the reference centreline (RAD's 2 m)
  max_heading: 40.0           # [deg] between the ego's heading and the reference's (RAD's 40 degrees)
  penalty: 1.0                # subtracted from the reward of the step it ends
command_lookahead: 40.0       # [m] along the route, for the driving command
command_turn_threshold: 0.35  # [rad] route heading change that makes the command left/right
seed_splits:                  # disjoint seed ranges [start, stop)
  train: [0, 1000000]
  val: [1000000, 1100000]
  test: [2000000, 2100000]
