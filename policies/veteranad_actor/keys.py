"""The TensorDict keys the actor, the critic and the PPO loop share."""

from __future__ import annotations

PACKED_KEY = "packed_action"

ACTION_KEY = "action"

LOG_PROB_KEY = "sample_log_prob"

VALUE_KEY = "state_value"

DIST_KEYS = ("mode_logits", "mode_plans", "delta_loc", "delta_scale")

FEATURE_KEY = "scene_feature"  # written by the actor beside DIST_KEYS, read by the critic

SCENE_KEY = "scene"  # a batch's stored perception (add_scenes, storing_actor), read by stored_input_actor

PLAN_KEY = "planner"  # a batch's stored planner outputs (storing_actor), read by stored_input_actor

PLAN_STORED = ("trajectories", "scores", "features", "scene_feature")  # P_f, S_f, Q_traj and the scene feature

EGO_WINDOW_KEY = "ego_window"  # F_BEV's cells around the ego (actor.refinement_window), what a refinement with
# actor.refinement_bev reads: stored beside PLAN_STORED for it (20 KB a frame of the tiny model's at the default window)

EGO_STATUS_KEY = "ego_status"  # the observed ego status, what the refinement (actor.refinement_status) and the mode
# residual (actor.mode_residual_status) read beside the planner's outputs

HEAD_AGENTS_KEY = "head_agents"  # the agent boxes (..., N, 8) the refinement reads (actor.refinement_agents): the
# planner's detections or the env's true agents, stored beside PLAN_STORED for it

TRUE_AGENTS_KEY = "agents"  # the env's observation of the true agents (envs.labels.AGENT_FIELDS rows)

MODE_RESIDUAL = "mode_residual"  # ActorParams' residual on the mode logits, absent from checkpoints before it

# the env's true state, for the critic (the true agents also for a diagnostic refinement: refinement_agents_from
# privileged)
PRIVILEGED_KEYS = (TRUE_AGENTS_KEY, "ego_status", "privileged_state")

CRITIC_INPUTS = {"scene_feature": (FEATURE_KEY,), "privileged": PRIVILEGED_KEYS,
                 "both": (*PRIVILEGED_KEYS, FEATURE_KEY)}
