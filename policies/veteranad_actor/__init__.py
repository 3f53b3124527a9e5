"""The VeteranAD RL policy (docs/design.md section 7): one distribution over a packed (mode, refinement) action.

Its modules: keys, config, distribution, actor, stored_inputs, critic, checkpoint_state.

The planner is VeteranAD or any other of rl_veteranad/model/planners.py (AgentsMLP on the privileged ``agents``): the
actor reads the planner's own ``observation_shapes`` keys (and the true ``agents`` for the diagnostic refinement of
``actor.refinement_agents_from: privileged``) and its forward's scores, trajectories, features and scene_feature,
so one actor, critic and PPO loop serve them all.

Action semantics.  VeteranAD gives M refined trajectories P_f (B, M, T, 3) and their logits S_f (B, M).  The
actor samples

    k     ~ Categorical(logits = S_f / temperature + r)   r = ResidualHead(Q_traj) per mode, zero at initialization
    u     ~ Normal(mu_k, sigma)                     mu = ResidualHead(Q_traj), zero at initialization
    delta = delta_max * tanh(u)                     bounded, per waypoint coordinate (x, y, heading)
    plan  = P_f[k] + delta                          the env's "action", ego frame (T, 3)

and stores the PACKED sample ``packed_action`` (..., 1 + T*3) = [k, delta.flatten()].  The distribution
``AnchoredModeRefinement`` evaluates

    log_prob(packed) = log Categorical(k) + sum log N(atanh(delta / delta_max) | mu_k, sigma) - log|d delta / d u|

on the STORED mode k: PPO's re-evaluation never re-samples the mode, so the importance ratio is exactly 1
before any update (chaining two probabilistic modules re-samples the mode; docs/design.md section 7: ratio 0.73).

torchrl wiring (``make_actor``): a ``ProbabilisticActor`` with out_keys ``["packed_action", "action"]``.  The
distribution is built with ``with_plan=True``, so its sample / mode / deterministic_sample return the pair
(packed, plan) that fills both keys, and ``log_prob(packed, plan=None)`` ignores the plan.  The log-prob is
written to ``"sample_log_prob"``.  ClipPPOLoss picks the first sample key, ``packed_action``, as its action key
(``actor.dist_sample_keys[0]``), so the loss evaluates the stored (mode, delta).

Critic (``make_critic``, ``critic.inputs``): a ``ValueOperator``, one of
- ``scene_feature``: a value MLP on the actor's VeteranAD scene feature (Q_traj averaged over the modes), which
  the actor writes beside its distribution params (detached).  It never runs the trunk: a second VeteranAD forward
  per value, as a critic with its own pass over the trunk needs, tripled the learner's cost (measured: GAE on 256
  frames + 256 next frames plus the loss's value calls, ~10 s of a ~50 s iteration on two cores), and its gradients
  would move the planner.  GAE needs V of the "next" observations, which the collector never ran the actor on:
  ``add_next_scene_features`` copies them from the following frame (next[t] == obs[t+1] within an episode) and
  runs the trunk only where an episode ended or the batch was cut.
- ``privileged``: an asymmetric critic (Pinto et al. 2018; CaRL's "value measurements") on what the simulator
  knows and the cameras do not: the true ``agents`` table, ``ego_status`` and ``privileged_state`` (the route
  ahead in the ego frame, route progress, time left, the last step's sub-scores; env config
  ``privileged_state: true``).  The actor stays camera-only (but for that diagnostic refinement); the critic is
  needed in training only, where the env has the state anyway, and it needs no trunk pass for the "next" values.
- ``both``: the privileged inputs and the scene feature.

Stored inputs (``storing_actor`` / ``stored_input_actor``): the collectors' actor can write, beside its action,
what a learner that keeps part of the policy frozen reads in place of the cameras, and the learner runs the same
parameters on it: the Scene the frozen perception saw (SCENE_KEY; the learner runs the planning) or the frozen
planner's outputs P_f, S_f, Q_traj and the scene feature (PLAN_KEY, ``optim.train: heads``; the learner runs the
mode residual, the refinement head and log_std, small MLPs: RAD-2's scorer over a frozen generator, ResiP's bounded
residual over a frozen policy).  ``ActorConfig.compile`` plans with ``VeteranAD.compiled_planning`` wherever no
gradient is taken (the collectors, the val episodes).

For the PPO loop: VeteranAD's input checks are data-dependent, so torch.vmap cannot run the critic; build the
advantage with ``GAE(..., value_network=critic, deactivate_vmap=True)`` (ClipPPOLoss's default estimator uses
vmap).  Pass ``auto_register_policy_transforms=False`` to torchrl's Collector (the actor needs no InitTracker).
Re-evaluating a batch of B frames reproduces the collected (B=1) log-probs to float rounding (~1e-6 in the log
ratio); frame by frame it is bit-exact (tests/test_veteranad_actor.py).
"""
