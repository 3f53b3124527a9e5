"""The VeteranAD PPO actor/critic (policies/veteranad_actor/): one packed distribution, ratio 1 at the first step.

A tiny model with random weights and test-only anchors (never runs/pretrain/best.pt); the PPO batch is collected
from the real merge env.
"""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

import pytest
import torch
import yaml
from helpers import M, T, camera_inputs, make_model, plausible_anchors, save_tiny_checkpoint, tiny_config
from tensordict import TensorDict
from torch import distributions as D
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

import envs  # noqa: F401
from envs.torchrl_env import make_torchrl_env
from policies.veteranad_actor.actor import (
    AgentSet,
    actor_params,
    ego_window,
    make_actor,
    observation_keys,
    run_planner,
)
from policies.veteranad_actor.checkpoint_state import heads_state, load_heads_state
from policies.veteranad_actor.config import ActorConfig, load_policy_config, CriticConfig
from policies.veteranad_actor.critic import add_next_scene_features, make_actor_critic, make_critic
from policies.veteranad_actor.distribution import ActionError, AnchoredModeRefinement
from policies.veteranad_actor.keys import (
    ACTION_KEY,
    EGO_STATUS_KEY,
    EGO_WINDOW_KEY,
    HEAD_AGENTS_KEY,
    LOG_PROB_KEY,
    PACKED_KEY,
    PLAN_KEY,
    PLAN_STORED,
    SCENE_KEY,
)
from policies.veteranad_actor.stored_inputs import add_scenes, stored_input_actor, storing_actor
from rl_veteranad.common.checkpoint import CheckpointError
from rl_veteranad.common.config import ConfigError
from rl_veteranad.model import VeteranAD
from rl_veteranad.model.perception import SCENE_STORED


# ------------------------------------------------------------------ helpers
def make_obs(B: int = 3, seed: int = 0) -> TensorDict:
    return TensorDict(camera_inputs(B, seed), batch_size=[B])


def sample(actor, td: TensorDict, seed: int) -> TensorDict:
    torch.manual_seed(seed)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        return actor(td.clone())


def stored_log_prob(actor, td: TensorDict) -> torch.Tensor:
    """The loss's path: rebuild the distribution from the observations, evaluate the stored packed action."""
    with torch.no_grad():
        return actor.get_dist(td.clone()).log_prob(td[PACKED_KEY])


def collect_eight_merge_frames(actor) -> TensorDict:
    """8 frames the sampling ``actor`` drove in merge, seed 0."""
    env = make_torchrl_env("merge", {"plan": {"invalid": "clip"}, "privileged_state": True})  # the critic's inputs
    env.set_seed(0)
    collector = Collector(env, actor, frames_per_batch=8, total_frames=8, exploration_type=ExplorationType.RANDOM,
                          auto_register_policy_transforms=False)
    batch = next(iter(collector))
    collector.shutdown()
    env.close()
    return batch


@pytest.fixture(scope="module")
def ppo_setup():
    model = make_model()
    actor, critic = make_actor_critic(model, "configs/ppo.yaml")
    batch = collect_eight_merge_frames(actor)
    gae = GAE(gamma=0.99, lmbda=0.95, value_network=critic, average_gae=False, deactivate_vmap=True)
    with torch.no_grad():
        add_next_scene_features(batch, actor)
        gae(batch)
    return model, actor, critic, batch


# ------------------------------------------------------------------ PPO: ratio 1 at the first step
def test_first_ppo_step_has_ratio_one_on_a_real_batch(ppo_setup):
    _, actor, critic, batch = ppo_setup
    assert batch.batch_size == (8,)
    assert batch[ACTION_KEY].shape == (8, T, 3) and batch[PACKED_KEY].shape == (8, 1 + 3 * T)
    assert not batch[LOG_PROB_KEY].requires_grad
    # the executed plan is P_f[k] + delta of the stored mode and delta
    mode, delta = batch[PACKED_KEY][:, 0].long(), batch[PACKED_KEY][:, 1:].view(8, T, 3)
    torch.testing.assert_close(batch[ACTION_KEY], batch["mode_plans"][torch.arange(8), mode] + delta)
    # exploration really sampled: random refinements, not the deterministic zero
    assert (delta.abs() > 0).any()

    loss = ClipPPOLoss(actor, critic, clip_epsilon=0.2, entropy_coeff=0.01)
    assert loss.tensor_keys.action == PACKED_KEY and loss.tensor_keys.sample_log_prob == LOG_PROB_KEY
    out = loss(batch.clone())
    assert out["clip_fraction"].item() == 0.0
    assert abs(out["kl_approx"].item()) < 1e-6
    # the importance ratio itself, on the loss's own path
    log_weight, _, _, _ = loss._log_weight(batch.clone(), adv_shape=batch["advantage"].shape[:-1])
    torch.testing.assert_close(log_weight.exp(), torch.ones_like(log_weight), atol=1e-5, rtol=0)
    for key in ("loss_objective", "loss_critic", "loss_entropy"):
        assert torch.isfinite(out[key]), key
    # the loss's log-prob path twice, under different RNG states: bit-identical (nothing is re-sampled)
    with torch.no_grad():
        torch.manual_seed(1)
        lp1, _, _ = loss._get_cur_log_prob(batch.clone())
        torch.manual_seed(2)
        lp2, _, _ = loss._get_cur_log_prob(batch.clone())
    assert torch.equal(lp1, lp2)
    # evaluated one frame at a time, as the collector ran it, the stored log-prob is reproduced EXACTLY; the
    # ~1e-6 left above is only the float rounding of a batched (B=8) vs single (B=1) VeteranAD forward
    for i in range(8):
        assert torch.equal(stored_log_prob(actor, batch[i]), batch[LOG_PROB_KEY][i]), i


def test_gradients_reach_logits_refinement_log_std_and_critic(ppo_setup):
    model, actor, critic, batch = ppo_setup
    loss = ClipPPOLoss(actor, critic, clip_epsilon=0.2, entropy_coeff=0.01, functional=False)
    params = actor_params(actor)
    value_head = critic.module
    for p in list(actor.parameters()) + list(critic.parameters()):
        p.grad = None
    out = loss(batch.clone())
    (out["loss_objective"] + out["loss_entropy"] + out["loss_critic"]).backward()
    nonzero = lambda module: any(p.grad is not None and p.grad.abs().sum() > 0 for p in module.parameters())
    assert nonzero(model.planning.score_head)          # mode logits S_f: used only by the Categorical
    assert params.refinement.out.weight.grad.abs().sum() > 0  # the zero-initialized output layer learns
    assert params.log_std.grad.abs().sum() > 0
    assert nonzero(value_head)

    # the critic is its value head alone, on the env's state: its loss never moves the planner
    assert {id(p) for p in critic.parameters()} == {id(p) for p in value_head.parameters()}
    for p in list(actor.parameters()) + list(critic.parameters()):
        p.grad = None
    loss(batch.clone())["loss_critic"].backward()
    assert nonzero(value_head) and not nonzero(model)


# ------------------------------------------------------------------ no re-sampling of the stored mode
def test_log_prob_of_stored_action_is_unchanged_by_resampling():
    actor = make_actor(make_model(1), ActorConfig(temperature=1.0, init_sigma=0.5))
    obs = make_obs(3)
    stored = sample(actor, obs, seed=0)
    first = stored_log_prob(actor, stored)
    torch.testing.assert_close(first, stored[LOG_PROB_KEY].detach())
    modes = set()
    for seed in range(1, 8):
        again = sample(actor, stored, seed=seed)  # re-samples mode and delta on a copy
        modes.update(again[PACKED_KEY][:, 0].tolist())
        assert torch.equal(stored_log_prob(actor, stored), first)
    assert len(modes) > 1  # the re-samples did pick other modes
    # the stored sample itself was left alone
    assert torch.equal(stored_log_prob(actor, stored), first)


def test_log_prob_matches_categorical_plus_tanh_normal():
    g = torch.Generator().manual_seed(0)
    B, dmax = 4, torch.tensor([1.0, 0.5, 0.05])
    logits, plans = torch.randn(B, M, generator=g), torch.randn(B, M, T, 3, generator=g)
    loc, scale = torch.randn(B, M, T, 3, generator=g) * 0.3, torch.rand(B, T, 3, generator=g) + 0.2
    dist = AnchoredModeRefinement(logits, plans, loc, scale, delta_max=dmax)
    packed = dist.sample()
    mode, delta = packed[:, 0].long(), packed[:, 1:].view(B, T, 3)
    reference = D.TransformedDistribution(D.Normal(loc[torch.arange(B), mode], scale),
                                          [D.TanhTransform(), D.AffineTransform(0.0, dmax)])
    expected = D.Categorical(logits=logits).log_prob(mode) + reference.log_prob(delta).sum((-2, -1))
    torch.testing.assert_close(dist.log_prob(packed), expected, atol=1e-3, rtol=1e-4)
    assert dist.log_prob(packed).shape == (B,) and dist.entropy().shape == (B,)
    assert torch.isfinite(dist.entropy()).all()


def test_a_diverged_policy_samples_a_placeholder_whose_log_prob_is_nan():
    # what torchrl's PPO loss does when the analytic entropy is not finite: sample, then take the log-prob; a
    # policy whose weights blew up must reach the loss as NaN (a skipped step), not fail in the sampler
    B, dmax = 3, torch.tensor([1.0, 0.5, 0.05])
    logits, plans = torch.randn(B, M), torch.randn(B, M, T, 3)
    logits[1, 4] = float("nan")
    dist = AnchoredModeRefinement(logits, plans, torch.zeros(B, M, T, 3), torch.ones(B, T, 3), delta_max=dmax)
    packed = dist.sample((2,))
    assert packed.shape == (2, B, 1 + T * 3) and torch.equal(packed, torch.zeros_like(packed))
    assert torch.isnan(dist.log_prob(packed)[:, 1]).all() and not torch.isfinite(dist.entropy()).all()


# ------------------------------------------------------------------ the untrained actor is the pretrained planner
def test_low_noise_actor_executes_the_pretrained_argmax_plan():
    model = make_model(2)
    obs = make_obs(3, seed=2)
    with torch.no_grad():
        out = run_planner(model, *(obs[k] for k in ("images", "camera_intrinsics", "camera_to_ego",
                                                    "ego_status")))
    argmax_plan = out["trajectories"][torch.arange(3), out["scores"].argmax(-1)]

    cold = make_actor(model, ActorConfig(temperature=1e-6, init_sigma=1e-6))
    for seed in range(3):
        torch.testing.assert_close(sample(cold, obs, seed)[ACTION_KEY], argmax_plan, atol=1e-4, rtol=0)
    for actor in (cold, make_actor(model, ActorConfig())):  # the deterministic mode is exact at any noise
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            det = actor(obs.clone())
        assert torch.equal(det[ACTION_KEY], argmax_plan)
        assert torch.equal(det[PACKED_KEY][:, 0].long(), out["scores"].argmax(-1))
        assert torch.equal(det[PACKED_KEY][:, 1:], torch.zeros(3, 3 * T))
    # unbatched observations (one env, as a collector gives them) work too
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        single = cold(obs[0].clone())
    assert single[ACTION_KEY].shape == (T, 3)
    torch.testing.assert_close(single[ACTION_KEY], argmax_plan[0], atol=1e-4, rtol=1e-4)


# ------------------------------------------------------------------ errors and config
def test_bad_packed_actions_are_refused_with_a_clear_error():
    actor = make_actor(make_model(3), ActorConfig(delta_max=[1.0, 0.5, 0.05]))
    stored = sample(actor, make_obs(2), seed=0)
    dist = actor.get_dist(stored.clone())
    good = stored[PACKED_KEY]
    with pytest.raises(ActionError, match="shape"):
        dist.log_prob(stored[ACTION_KEY])  # the executed plan, not the packed action
    with pytest.raises(ActionError, match="shape"):
        dist.log_prob(good[:, :-1])
    outside = good.clone()
    outside[0, 3] = 0.06  # heading delta beyond 0.05 rad
    with pytest.raises(ActionError, match="outside the bound"):
        dist.log_prob(outside)
    for bad_mode in (M, -1, 1.5):
        wrong = good.clone()
        wrong[0, 0] = bad_mode
        with pytest.raises(ActionError, match="mode index"):
            dist.log_prob(wrong)


def test_privileged_critic_reads_the_true_state_only_and_ignores_row_order_and_padding(ppo_setup):
    model, actor, critic, batch = ppo_setup
    assert critic.in_keys == ["agents", "ego_status", "privileged_state"]  # configs/ppo.yaml: inputs privileged
    flat = batch.reshape(-1)
    inputs = flat.select(*critic.in_keys).clone()
    with torch.no_grad():
        values = critic(inputs.clone())["state_value"]
        assert values.shape == (flat.numel(), 1) and torch.isfinite(values).all()
        torch.testing.assert_close(values, flat["state_value"])  # what GAE wrote
        # the agents are a set: reordering the rows or writing NaN into a padded one changes nothing
        shuffled = inputs.clone()
        agents = shuffled["agents"].flip(-2)
        agents[..., 0, :] = torch.where(agents[..., 0, -1:] > 0.5, agents[..., 0, :], torch.nan)
        shuffled["agents"] = agents
        torch.testing.assert_close(critic(shuffled)["state_value"], values)
        # the route ahead moves the value
        moved = inputs.clone()
        moved["privileged_state"] = moved["privileged_state"] + 5.0
        assert not torch.allclose(critic(moved)["state_value"], values)
    # "both" reads the actor's scene feature too; scene_feature alone is the actor-side value head
    assert make_critic(model, CriticConfig(inputs="both")).in_keys[-1] == "scene_feature"
    assert make_critic(model, CriticConfig(inputs="scene_feature")).in_keys == ["scene_feature"]
    with pytest.raises(ValueError, match="critic.inputs.*privileged"):
        load_policy_config({"critic": {"inputs": "cameras"}})


def test_the_policy_on_stored_scenes_is_the_policy_on_the_cameras(ppo_setup):
    model, actor, critic, batch = ppo_setup
    stored = batch.clone()
    add_scenes(stored, actor, chunk=3)  # chunks of 3 over the 8 frames: the last one is short
    assert stored[SCENE_KEY, "F_BEV"].shape[:1] == batch.shape
    at_once = batch.clone()
    add_scenes(at_once, actor, chunk=batch.numel())
    for name in SCENE_STORED:  # the chunk size is a matter of speed alone
        assert torch.equal(stored[SCENE_KEY, name], at_once[SCENE_KEY, name]), name
    learner = stored_input_actor(actor, SCENE_KEY)
    assert actor_params(learner) is actor_params(actor)  # the same parameters
    assert "images" not in learner.in_keys and ("scene", "F_BEV") in learner.in_keys
    without_cameras = stored.exclude("images", "camera_intrinsics", "camera_to_ego")
    with torch.no_grad():
        on_cameras = actor.get_dist(batch.clone()).log_prob(batch[PACKED_KEY])
        on_scenes = learner.get_dist(without_cameras.clone()).log_prob(batch[PACKED_KEY])
    torch.testing.assert_close(on_scenes, on_cameras, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(on_scenes, batch[LOG_PROB_KEY], atol=1e-4, rtol=1e-4)  # what the collector stored
    # the gradient reaches the planning through the stored scene, and nothing before it
    for p in model.parameters():
        p.grad = None
    learner.get_dist(without_cameras.clone()).log_prob(batch[PACKED_KEY]).sum().backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.planning.parameters())
    assert all(p.grad is None for p in model.image_encoder.parameters())


def test_the_scenes_a_collector_writes_are_the_ones_the_learner_would_perceive(ppo_setup):
    _, actor, _, _ = ppo_setup
    writing = storing_actor(actor, SCENE_KEY)
    assert actor_params(writing) is actor_params(actor)  # the same parameters: the weight sync reaches it
    collected = collect_eight_merge_frames(writing)
    assert collected[SCENE_KEY, "F_BEV"].shape[:1] == (8,) and ("next", SCENE_KEY) not in collected.keys(True)
    perceived = collected.exclude(SCENE_KEY)
    add_scenes(perceived, actor)
    for name in SCENE_STORED:  # one frame at a time in the collector, in chunks in add_scenes
        torch.testing.assert_close(collected[SCENE_KEY, name], perceived[SCENE_KEY, name], atol=1e-5, rtol=1e-5)
    with torch.no_grad():
        on_scenes = stored_input_actor(actor, SCENE_KEY).get_dist(collected.exclude("images").clone())
    torch.testing.assert_close(on_scenes.log_prob(collected[PACKED_KEY]), collected[LOG_PROB_KEY], atol=1e-5,
                               rtol=1e-5)


def test_the_heads_on_the_planner_outputs_a_collector_writes_are_the_policy_on_the_cameras(ppo_setup):
    model, actor, _, _ = ppo_setup
    writing = storing_actor(actor, PLAN_KEY)
    assert actor_params(writing) is actor_params(actor)
    collected = collect_eight_merge_frames(writing)
    assert collected[PLAN_KEY, "trajectories"].shape == (8, M, T, 3)
    assert collected[PLAN_KEY, "features"].shape == (8, M, model.cfg.channels)
    learner = stored_input_actor(actor, PLAN_KEY)
    assert learner.in_keys == [(PLAN_KEY, name) for name in PLAN_STORED]  # no camera, no scene
    stored = collected.select(*learner.in_keys)
    with torch.no_grad():
        on_cameras = actor.get_dist(collected.clone())
        on_outputs = learner.get_dist(stored.clone())
    torch.testing.assert_close(on_outputs.log_prob(collected[PACKED_KEY]), collected[LOG_PROB_KEY], atol=1e-5,
                               rtol=1e-5)
    torch.testing.assert_close(on_outputs.mode_logits, on_cameras.mode_logits, atol=1e-5, rtol=1e-5)
    # the gradient reaches the heads and log_std, and nothing of the planner
    params = actor_params(actor)
    for p in actor.parameters():
        p.grad = None
    with torch.no_grad():  # a residual and a refinement that depend on Q_traj, so both carry a gradient
        params.mode_residual.out.weight.normal_(std=0.1)
        params.refinement.out.weight.normal_(std=0.1)
    learner.get_dist(stored.clone()).log_prob(collected[PACKED_KEY]).sum().backward()
    for head in (params.mode_residual, params.refinement):
        assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in head.parameters())
    assert params.log_std.grad.abs().sum() > 0
    assert all(p.grad is None for p in model.parameters())
    with torch.no_grad():
        params.mode_residual.out.weight.zero_()
        params.refinement.out.weight.zero_()


# ------------------------------------------------------------------ a refinement that reads F_BEV
def test_a_bev_refinement_reads_the_cells_around_the_ego_only_and_starts_at_the_planners_policy():
    model = make_model()
    plain, bev = make_actor(model), make_actor(model, ActorConfig(refinement_bev=8))
    params = actor_params(bev)
    assert params.reads_bev and not actor_params(plain).reads_bev
    # actor.refinement_window's default: 4 m behind to 16 m ahead, 8 m to either side, at 2 m cells
    rows, columns = ego_window(model.cfg.bev, ActorConfig().refinement_window)
    bev_grid = model.cfg.bev
    assert (rows.stop - rows.start, columns.stop - columns.start) == (10, 8)
    assert rows.start * bev_grid.resolution + bev_grid.x_min == -4.0
    assert columns.start * bev_grid.resolution + bev_grid.y_min == -8.0
    obs = make_obs(2)
    with torch.no_grad():  # zero at initialization: the same policy as without it
        assert torch.equal(bev.get_dist(obs.clone()).delta_loc, plain.get_dist(obs.clone()).delta_loc)
        params.refinement.out.weight.normal_(std=0.5)
        out = run_planner(model, *(obs[k] for k in ("images", "camera_intrinsics", "camera_to_ego", "ego_status")),
                          with_scene=True)
        refinement = params.distribution_params(params.with_head_inputs(out))[2]
        inside, outside = out["F_BEV"].clone(), out["F_BEV"].clone()
        inside[..., rows.start + 2, columns.start + 3] += 1.0
        outside[..., rows.stop, :] += 1.0  # the row just ahead of the window, and everything beside it
        outside[..., :, columns.stop:] += 1.0
        moved = params.distribution_params(params.with_head_inputs(out | {"F_BEV": inside}))[2]
        unmoved = params.distribution_params(params.with_head_inputs(out | {"F_BEV": outside}))[2]
        # every mode reads the same window: each one's refinement moves
        assert ((moved - refinement).abs().amax(dim=(-2, -1)) > 1e-3).all()
        assert torch.equal(unmoved, refinement)
        # the actor's own forward perceives and reads the same
        torch.testing.assert_close(bev.get_dist(obs.clone()).delta_loc, refinement, atol=1e-5, rtol=1e-5)


def test_the_refinement_window_is_configurable_inside_f_bevs_grid_and_refused_past_it():
    model = make_model()
    params = actor_params(make_actor(model, ActorConfig(refinement_bev=8, refinement_window=[2.0, 32.0, 16.0])))
    bev_grid = model.cfg.bev
    assert (params.ego_bev.rows.start * bev_grid.resolution + bev_grid.x_min,
            params.ego_bev.rows.stop * bev_grid.resolution + bev_grid.x_min) == (-2.0, 32.0)
    assert (params.ego_bev.columns.start * bev_grid.resolution + bev_grid.y_min,
            params.ego_bev.columns.stop * bev_grid.resolution + bev_grid.y_min) == (-16.0, 16.0)
    with torch.no_grad():
        out = run_planner(model, *(make_obs(2)[k] for k in ("images", "camera_intrinsics", "camera_to_ego",
                                                            "ego_status")), with_scene=True)
    assert params.with_head_inputs(out)[EGO_WINDOW_KEY].shape == (2, model.cfg.channels, 17, 16)
    assert params.ego_bev.embed[1].in_features == model.cfg.channels * 17 * 16
    with pytest.raises(ValueError, match=r"actor.refinement_window=\[4.0, 100.0, 8.0\] reaches past F_BEV's grid "
                                         r"\(x -32.0 to 96.0 m, y -32.0 to 32.0 m\): choose a window inside it"):
        make_actor(model, ActorConfig(refinement_bev=8, refinement_window=[4.0, 100.0, 8.0]))
    for window in ([4.0, 16.0], [-1.0, 16.0, 8.0], [4.0, 16.0, 0.0]):
        with pytest.raises(ConfigError, match=r"actor.refinement_window must be \[behind, ahead, side\] in metres"):
            ActorConfig(refinement_window=window)


def test_a_bev_refinement_on_stored_scenes_or_stored_planner_outputs_is_the_policy_on_the_cameras(ppo_setup):
    model, _, _, batch = ppo_setup
    actor = make_actor(model, ActorConfig(refinement_bev=8))
    with torch.no_grad():
        actor_params(actor).refinement.out.weight.normal_(std=0.5)
    stored = batch.clone()
    add_scenes(stored, actor)
    learner = stored_input_actor(actor, SCENE_KEY)
    with torch.no_grad():
        on_cameras = actor.get_dist(batch.clone())
        on_scenes = learner.get_dist(stored.exclude("images", "camera_intrinsics", "camera_to_ego").clone())
    assert on_cameras.delta_loc.abs().amax() > 0.1
    torch.testing.assert_close(on_scenes.delta_loc, on_cameras.delta_loc, atol=1e-5, rtol=1e-5)
    # the collector that stores scenes writes what the learner reads, with the refinement's own samples
    collected = collect_eight_merge_frames(storing_actor(actor, SCENE_KEY))
    with torch.no_grad():
        replayed = learner.get_dist(collected.exclude("images").clone())
    torch.testing.assert_close(replayed.log_prob(collected[PACKED_KEY]), collected[LOG_PROB_KEY], atol=1e-4,
                               rtol=1e-4)
    # the heads-only collector stores F_BEV's window around the ego beside the planner's outputs, and the heads
    # on them replay the same policy
    collected = collect_eight_merge_frames(storing_actor(actor, PLAN_KEY))
    rows, columns = ego_window(model.cfg.bev, ActorConfig().refinement_window)
    assert collected[PLAN_KEY, EGO_WINDOW_KEY].shape[-3:] == (model.cfg.channels, rows.stop - rows.start,
                                                             columns.stop - columns.start)
    with torch.no_grad():
        replayed = stored_input_actor(actor, PLAN_KEY).get_dist(collected.select(PLAN_KEY).clone())
    torch.testing.assert_close(replayed.log_prob(collected[PACKED_KEY]), collected[LOG_PROB_KEY], atol=1e-4,
                               rtol=1e-4)



def test_a_status_refinement_answers_the_command_and_replays_on_stored_inputs(ppo_setup, tmp_path, tiny_checkpoint):
    """actor.refinement_status: the refinement reads the observed ego status (the driving command among it) beside
    Q_traj and the window; it starts at the planner's policy, moves with the command, is stored with the planner's
    outputs and replays on them and on stored scenes, and a checkpoint of it drives as the actor it saved."""
    from policies.checkpoint_policy import CheckpointPolicy
    from rl_veteranad.common.checkpoint import load_checkpoint, save_checkpoint

    model, _, _, batch = ppo_setup
    config = ActorConfig(refinement_bev=8, refinement_status=8)
    actor = make_actor(model, config)
    params = actor_params(actor)
    assert params.reads_status and not actor_params(make_actor(model)).reads_status
    assert params.plan_stored == (*PLAN_STORED, EGO_WINDOW_KEY, EGO_STATUS_KEY)
    with torch.no_grad():
        assert actor.get_dist(batch.clone()).delta_loc.abs().amax() == 0  # the last layer is zero
        params.refinement.out.weight.normal_(std=0.5)
        turned = batch.clone()
        turned["ego_status"][..., 3:] = torch.tensor([1.0, 0.0, 0.0])  # every frame told to turn left
        straight = batch.clone()
        straight["ego_status"][..., 3:] = torch.tensor([0.0, 1.0, 0.0])
        moved = actor.get_dist(turned).delta_loc - actor.get_dist(straight).delta_loc
    assert moved.abs().amax() > 0.01
    collected = collect_eight_merge_frames(storing_actor(actor, PLAN_KEY))
    torch.testing.assert_close(collected[PLAN_KEY, EGO_STATUS_KEY], collected["ego_status"])
    with torch.no_grad():
        replayed = stored_input_actor(actor, PLAN_KEY).get_dist(collected.select(PLAN_KEY).clone())
        scenes = batch.clone()
        add_scenes(scenes, actor)
        on_scenes = stored_input_actor(actor, SCENE_KEY).get_dist(
            scenes.exclude("images", "camera_intrinsics", "camera_to_ego").clone())
        on_cameras = actor.get_dist(batch.clone())
    torch.testing.assert_close(replayed.log_prob(collected[PACKED_KEY]), collected[LOG_PROB_KEY], atol=1e-4,
                               rtol=1e-4)
    torch.testing.assert_close(on_scenes.delta_loc, on_cameras.delta_loc, atol=1e-5, rtol=1e-5)
    path = tmp_path / "status.pt"
    save_checkpoint(path, {**load_checkpoint(tiny_checkpoint), "kind": "ppo", "critic_state": {},
                           "actor_state": heads_state(actor_params(make_actor(make_model(), config))),
                           "config": {"actor": {"refinement_bev": 8, "refinement_status": 8}}})
    policy = CheckpointPolicy(path)
    assert policy.actor_config.refinement_status == 8 and actor_params(policy.actor).reads_status

def test_a_status_mode_residual_answers_the_command_and_replays_on_stored_inputs(ppo_setup):
    """actor.mode_residual_status: the residual on the mode logits reads the ego status on its own embedding (the
    refinement need not); it starts at the planner's scores, a left-turn command moves the logits and not the
    refinement, and the status is stored with the planner's outputs, where the logits replay."""
    model, _, _, batch = ppo_setup
    actor = make_actor(model, ActorConfig(temperature=0.5, mode_residual_status=8))
    params = actor_params(actor)
    assert params.reads_status and params.ego_status is None
    assert params.plan_stored == (*PLAN_STORED, EGO_STATUS_KEY)
    assert params.mode_residual.net[0].in_features == model.cfg.channels + 8
    with torch.no_grad():
        planned = params.planned(tuple(batch[k] for k in observation_keys(model)), with_scene=False)
        torch.testing.assert_close(actor.get_dist(batch.clone()).mode_logits, planned["scores"] / 0.5)
        params.mode_residual.out.weight.normal_(std=0.5)
        turned = batch.clone()
        turned["ego_status"][..., 3:] = torch.tensor([1.0, 0.0, 0.0])  # every frame told to turn left
        straight = batch.clone()
        straight["ego_status"][..., 3:] = torch.tensor([0.0, 1.0, 0.0])
        left, ahead = actor.get_dist(turned), actor.get_dist(straight)
    assert (left.mode_logits - ahead.mode_logits).abs().amax() > 0.01
    assert torch.equal(left.delta_loc, ahead.delta_loc)
    collected = collect_eight_merge_frames(storing_actor(actor, PLAN_KEY))
    torch.testing.assert_close(collected[PLAN_KEY, EGO_STATUS_KEY], collected["ego_status"])
    with torch.no_grad():
        replayed = stored_input_actor(actor, PLAN_KEY).get_dist(collected.select(PLAN_KEY).clone())
    torch.testing.assert_close(replayed.log_prob(collected[PACKED_KEY]), collected[LOG_PROB_KEY], atol=1e-4,
                               rtol=1e-4)


def test_a_bev_mode_residual_reads_the_window_and_replays_on_stored_inputs(ppo_setup):
    """actor.mode_residual_bev: the residual on the mode logits reads F_BEV's window around the ego on its own
    embedding; it starts at the planner's scores, a changed window moves the logits, and the
    window is stored with the planner's outputs (once, for both heads), where the logits replay."""
    model, _, _, batch = ppo_setup
    actor = make_actor(model, ActorConfig(temperature=0.5, mode_residual_bev=8, refinement_bev=4))
    params = actor_params(actor)
    assert params.reads_bev and not params.reads_status and params.plan_stored == (*PLAN_STORED, EGO_WINDOW_KEY)
    assert params.mode_residual.net[0].in_features == model.cfg.channels + 8
    assert params.refinement.net[0].in_features == model.cfg.channels + 4
    with torch.no_grad():
        planned = params.planned(tuple(batch[k] for k in observation_keys(model)), with_scene=True)
        torch.testing.assert_close(params.distribution_params(planned)[0], planned["scores"] / 0.5)
        params.mode_residual.out.weight.normal_(std=0.5)
        params.refinement.out.weight.normal_(std=0.5)
        before = params.distribution_params(planned)
        moved = params.distribution_params(planned | {EGO_WINDOW_KEY: planned[EGO_WINDOW_KEY].flip(-1)})
    assert (moved[0] - before[0]).abs().amax() > 0.01
    moved_alone = actor_params(make_actor(model, ActorConfig(mode_residual_bev=8)))
    assert moved_alone.ego_bev is None and moved_alone.reads_bev
    collected = collect_eight_merge_frames(storing_actor(actor, PLAN_KEY))
    with torch.no_grad():
        replayed = stored_input_actor(actor, PLAN_KEY).get_dist(collected.select(PLAN_KEY).clone())
    torch.testing.assert_close(replayed.log_prob(collected[PACKED_KEY]), collected[LOG_PROB_KEY], atol=1e-4,
                               rtol=1e-4)


def test_a_bev_refinement_checkpoint_drives_as_the_actor_it_saved(tmp_path, tiny_checkpoint):
    from policies.checkpoint_policy import CheckpointPolicy
    from rl_veteranad.common.checkpoint import load_checkpoint, save_checkpoint

    actor = make_actor(make_model(), ActorConfig(refinement_bev=8))
    with torch.no_grad():
        actor_params(actor).refinement.out.weight.normal_(std=0.5)
    path = tmp_path / "bev.pt"
    save_checkpoint(path, {**load_checkpoint(tiny_checkpoint), "kind": "ppo", "critic_state": {},
                           "actor_state": heads_state(actor_params(actor)),
                           "config": {"actor": {"refinement_bev": 8}}})
    policy = CheckpointPolicy(path)
    assert policy.actor_config.refinement_bev == 8 and actor_params(policy.actor).reads_bev
    obs = make_obs(1)
    plan = policy.act({k: obs[k][0].numpy() for k in policy.keys})
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        expected = actor(obs.clone())[ACTION_KEY][0]
    torch.testing.assert_close(torch.from_numpy(plan), expected, atol=1e-5, rtol=1e-5)
    assert (torch.from_numpy(policy.last_modes.refined) - torch.from_numpy(policy.last_modes.plans)).abs().amax() > 0.01


def test_a_planner_without_f_bev_refuses_a_bev_refinement():
    from rl_veteranad.model.planners import build_planner

    model = build_planner("agents_mlp", plausible_anchors())
    with pytest.raises(ValueError, match=r"actor.refinement_bev=8 reads F_BEV, which this planner \(AgentsMLP\) "
                                         r"does not make: set actor.refinement_bev=0"):
        make_actor(model, ActorConfig(refinement_bev=8))
    with pytest.raises(ValueError, match=r"actor.mode_residual_bev=8 reads F_BEV, which this planner \(AgentsMLP\) "
                                         r"does not make: set actor.mode_residual_bev=0"):
        make_actor(model, ActorConfig(mode_residual_bev=8))


def test_the_agent_set_ignores_the_rows_order_and_the_empty_rows_and_answers_a_moved_agent():
    torch.manual_seed(0)
    agent_set = AgentSet(16)
    with torch.no_grad():
        agent_set.embed[-2].bias.fill_(0.1)  # some rows' embeddings then stay positive, as a trained one's
    boxes = torch.zeros(2, 6, 8)
    boxes[:, :3] = torch.tensor([[12.0, 3.5, 1.5, 4.5, 1.8, 0.5, -8.0, 1.0], [-6.0, 0.0, 0.0, 4.5, 1.8, 20.0, 0.0, 1.0],
                                 [30.0, -7.0, -3.0, 4.5, 1.8, -15.0, 1.0, 0.9]])
    boxes[1, 3] = torch.tensor([5.0, 5.0, 0.0, 4.5, 1.8, 0.0, 0.0, 0.0])  # an empty row that holds numbers
    with torch.no_grad():
        pooled = agent_set(boxes)
        shuffled = agent_set(boxes[:, [2, 0, 5, 1, 4, 3]])
        moved = boxes.clone()
        moved[:, 0, :2] = torch.tensor([4.0, -3.5])  # the crossing car now right in front, on the other side
        answered = agent_set(moved)
        nobody = agent_set(torch.zeros(1, 6, 8))
    assert pooled.shape == (2, 16)
    torch.testing.assert_close(shuffled, pooled)
    torch.testing.assert_close(pooled[1], pooled[0])  # the row with validity 0 counts for nothing
    assert (answered - pooled).abs().amax() > 1e-3 and pooled.abs().amax() > 0
    assert torch.equal(nobody, torch.zeros(1, 16))


@pytest.mark.parametrize("agents_from", ["detected", "privileged"])
def test_an_agents_refinement_reads_its_boxes_and_replays_on_stored_inputs(ppo_setup, agents_from):
    """actor.refinement_agents: the refinement reads a set of agent boxes (the planner's detections, or the env's
    true agents: an input key of its own); it starts at the planner's plan, moved agents move the refinement and not
    the mode logits, and the boxes are stored with the planner's outputs, where the policy replays."""
    model, _, _, batch = ppo_setup
    actor = make_actor(model, ActorConfig(refinement_agents=8, refinement_agents_from=agents_from))
    params = actor_params(actor)
    assert params.plan_stored == (*PLAN_STORED, HEAD_AGENTS_KEY) and not params.reads_status
    assert params.input_keys == observation_keys(model) + (["agents"] if agents_from == "privileged" else [])
    assert params.refinement.net[0].in_features == model.cfg.channels + 8
    observations = tuple(batch[k] for k in params.input_keys)
    with torch.no_grad():
        planned = params.planned(observations, with_scene=False)
        expected = planned["agent_boxes"] if agents_from == "detected" else batch["agents"]
        assert torch.equal(planned[HEAD_AGENTS_KEY], expected) and expected.shape[-1] == 8
        assert torch.equal(params.distribution_params(planned)[2], torch.zeros(8, M, T, 3))
        params.refinement.out.weight.normal_(std=0.5)
        params.agent_set.embed[-2].bias.fill_(0.1)
        before = params.distribution_params(planned)
        boxes = planned[HEAD_AGENTS_KEY].clone()
        boxes[..., 0] += 10.0  # every agent 10 m further ahead
        boxes[..., 7] = 1.0
        after = params.distribution_params(planned | {HEAD_AGENTS_KEY: boxes})
    assert (after[2] - before[2]).abs().amax() > 1e-3 and torch.equal(after[0], before[0])
    collected = collect_eight_merge_frames(storing_actor(actor, PLAN_KEY))
    if agents_from == "privileged":
        torch.testing.assert_close(collected[PLAN_KEY, HEAD_AGENTS_KEY], collected["agents"])
    with torch.no_grad():
        replayed = stored_input_actor(actor, PLAN_KEY).get_dist(collected.select(PLAN_KEY).clone())
    torch.testing.assert_close(replayed.log_prob(collected[PACKED_KEY]), collected[LOG_PROB_KEY], atol=1e-4,
                               rtol=1e-4)
    with pytest.raises(ConfigError, match=r"reads agent boxes that the stored scenes \(optim.cache_perception\) do "
                                          r"not keep: set optim.train=heads .*optim.cache_perception=false, or "
                                          r"actor.refinement_agents=0"):
        stored_input_actor(actor, SCENE_KEY)


def test_a_planner_that_detects_nothing_refuses_a_detected_agents_refinement_and_takes_the_true_agents():
    from rl_veteranad.model.planners import build_planner

    model = build_planner("agents_mlp", plausible_anchors())
    with pytest.raises(ValueError, match=r"actor.refinement_agents=8 with refinement_agents_from=detected reads the "
                                         r"planner's agent boxes, which AgentsMLP does not detect: set "
                                         r"actor.refinement_agents_from=privileged or actor.refinement_agents=0"):
        make_actor(model, ActorConfig(refinement_agents=8))
    params = actor_params(make_actor(model, ActorConfig(refinement_agents=8, refinement_agents_from="privileged")))
    assert params.input_keys == observation_keys(model)  # it reads the true agents already


@pytest.mark.slow
def test_the_compiled_planning_plans_as_eager_once_per_process_and_batch_size(monkeypatch):
    """actor.compile: the same plans within 1e-5, one graph with no break (fullgraph), compiled once per batch size
    and never pickled (a worker process compiles its own).  aot_eager traces the graph as inductor gets it without
    inductor's minutes of C++ compilation; inductor's own outputs: benchmarks/model_latency.py --compile."""
    import pickle

    from rl_veteranad.model import veteranad

    monkeypatch.setitem(veteranad.PLANNING_COMPILE, "backend", "aot_eager")
    torch._dynamo.reset()
    torch.manual_seed(0)  # two planning steps: dynamo traces the loop unrolled, and the plumbing is the same
    model = VeteranAD.from_config(tiny_config(steps=2), plausible_anchors(steps=2))
    eager, compiled = make_actor(model), make_actor(model, ActorConfig(compile=True))
    compiles = []
    real_compile = torch.compile
    monkeypatch.setattr(torch, "compile", lambda module, **kw: compiles.append(module) or real_compile(module, **kw))
    for B in (1, 2, 1):
        obs = make_obs(B, seed=B)
        with torch.no_grad():
            a, b = eager.get_dist(obs.clone()), compiled.get_dist(obs.clone())
        torch.testing.assert_close(b.mode_plans, a.mode_plans, atol=1e-5, rtol=0)
        torch.testing.assert_close(b.mode_logits, a.mode_logits, atol=1e-5, rtol=0)
    assert compiles == [model.planning]  # one compiled module; dynamo keeps a graph per batch size
    assert "_compiled_planning" in model.__dict__
    assert "_compiled_planning" not in pickle.loads(pickle.dumps(model)).__dict__
    assert not any("_compiled" in key for key in model.state_dict())
    # with a gradient (a learner on the cameras) the planning runs eager: the compiled graphs are inference ones
    compiled.get_dist(make_obs(1).clone()).mode_logits.sum().backward()
    assert model.planning.score_head[-1].weight.grad is not None
    torch._dynamo.reset()


def test_config_file_and_refusals():
    actor_cfg, critic_cfg = load_policy_config("configs/ppo.yaml")
    sections = yaml.safe_load(Path("configs/ppo.yaml").read_text())
    assert dataclasses.asdict(actor_cfg) == sections["actor"] and dataclasses.asdict(critic_cfg) == sections["critic"]
    # a mapping sets what it names and keeps the defaults elsewhere; one bound is the bound of x, y and heading
    actor_cfg, critic_cfg = load_policy_config({"actor": {"temperature": 0.5, "delta_max": 0.2},
                                                "critic": {"hidden": 32}})
    assert (actor_cfg.temperature, actor_cfg.delta_max, critic_cfg.hidden) == (0.5, [0.2, 0.2, 0.2], 32)
    defaults = ActorConfig()
    assert (actor_cfg.init_sigma, actor_cfg.refinement_hidden) == (defaults.init_sigma, defaults.refinement_hidden)
    with pytest.raises(ValueError, match="unknown config key .actor.sigma."):
        load_policy_config({"actor": {"sigma": 0.1}})
    with pytest.raises(ValueError, match="temperature"):
        ActorConfig(temperature=0.0)
    with pytest.raises(ValueError, match="delta_max"):
        ActorConfig(delta_max=[1.0, -1.0, 0.1])
    # log_std starts at the configured sigma; the refinement head's output starts at zero
    params = actor_params(make_actor(make_model(), ActorConfig(init_sigma=0.25)))
    torch.testing.assert_close(params.log_std.exp(), torch.full((T, 3), 0.25))
    assert params.refinement.out.weight.abs().sum() == 0 and params.refinement.out.bias.abs().sum() == 0
    # PPO's frozen reference policy is a deep copy: equal tensors at first, none of them shared
    before = {k: v.clone() for k, v in params.state_dict().items()}
    clone = copy.deepcopy(params)
    assert clone is not params and clone.model is not params.model and clone.temperature == params.temperature
    assert list(clone.state_dict()) == list(before)
    assert all(torch.equal(clone.state_dict()[k], v) for k, v in before.items())
    with torch.no_grad():
        for p in clone.parameters():
            p.add_(1.0)
    assert all(torch.equal(params.state_dict()[k], v) for k, v in before.items())
    assert not torch.equal(clone.log_std, params.log_std)


def test_model_from_checkpoint_round_trip(tmp_path):
    from rl_veteranad.model.planners import model_from_checkpoint

    model = make_model(4)
    loaded = model_from_checkpoint(save_tiny_checkpoint(tmp_path / "tiny.pt", model))
    state, loaded_state = model.state_dict(), loaded.state_dict()
    assert list(loaded_state) == list(state)
    for name, value in state.items():
        assert torch.equal(loaded_state[name], value), name


def test_next_scene_features_equal_the_trunk_on_the_next_observations(ppo_setup):
    model, actor, critic, batch = ppo_setup
    nxt = batch["next"]
    with torch.no_grad():
        direct = run_planner(model, *(nxt[k] for k in ("images", "camera_intrinsics", "camera_to_ego",
                                                         "ego_status")))["scene_feature"]
        # copied from the following frame within an episode, run where an episode ended or the batch ends
        torch.testing.assert_close(nxt["scene_feature"], direct, atol=1e-4, rtol=1e-4)
        # a scene-feature critic's GAE bootstraps from its value of exactly those features
        scene_critic = make_critic(model, CriticConfig(inputs="scene_feature"))
        valued = batch.clone()
        GAE(gamma=0.99, lmbda=0.95, value_network=scene_critic, average_gae=False, deactivate_vmap=True)(valued)
        torch.testing.assert_close(valued["next", "state_value"], scene_critic.module(direct), atol=1e-4, rtol=1e-4)
        # the privileged critic's from its value of the next true state
        torch.testing.assert_close(nxt["state_value"], critic.module(*(nxt[k] for k in critic.in_keys)))
    # the frames differ (the check is not comparing a feature with itself)
    assert (nxt["scene_feature"] - batch["scene_feature"]).abs().max() > 1e-3


def test_heads_state_loads_back_and_a_mismatched_one_is_refused_naming_the_key():

    actor, critic = make_actor_critic(make_model())
    params = actor_params(actor)
    state = {k: v.clone() + 1 for k, v in params.state_dict().items() if not k.startswith("model.")}
    load_heads_state(params, {"actor_state": state}, "actor_state", "ckpt.pt")
    assert torch.equal(params.log_std, state["log_std"])
    with pytest.raises(CheckpointError, match=r"ckpt.pt lacks 'critic_state'; it was not written by rl_veteranad"):
        load_heads_state(critic.module, {"actor_state": state}, "critic_state", "ckpt.pt")
    with pytest.raises(CheckpointError, match=r"ckpt.pt: its actor_state does not fit the actor/critic \(missing "
                                              r"\['log_std'\], unexpected \['bogus'\]\)"):
        load_heads_state(params, {"actor_state": {**{k: v for k, v in state.items() if k != "log_std"},
                                                  "bogus": torch.zeros(1)}}, "actor_state", "ckpt.pt")
    with pytest.raises(CheckpointError, match=r"its actor_state does not fit the actor/critic \(Error"):
        load_heads_state(params, {"actor_state": {**state, "log_std": torch.zeros(3)}}, "actor_state", "ckpt.pt")


def test_heads_keep_the_parameter_names_and_order_of_saved_checkpoints():
    actor, critic = make_actor_critic(make_model())
    heads = [name for name, _ in actor_params(actor).named_parameters() if not name.startswith("model.")]
    # optimizer states are saved by parameter position, so the order is part of the checkpoint format
    assert heads == ["log_std", "refinement.out.weight", "refinement.out.bias", "refinement.net.0.weight",
                     "refinement.net.0.bias", "mode_residual.out.weight", "mode_residual.out.bias",
                     "mode_residual.net.0.weight", "mode_residual.net.0.bias"]
    # the default critic, the privileged one, is what the shipped ppo checkpoints hold
    assert [name for name in critic.module.state_dict() if not name.startswith("model.")] == [
        "agent_encoder.0.weight", "agent_encoder.0.bias", "agent_encoder.2.weight", "agent_encoder.2.bias",
        "net.0.weight", "net.0.bias", "net.2.weight", "net.2.bias", "net.4.weight", "net.4.bias"]
    scene_critic = make_critic(actor_params(actor).model, CriticConfig(inputs="scene_feature"))
    assert [name for name in scene_critic.module.state_dict() if not name.startswith("model.")] == [
        "net.0.weight", "net.0.bias", "net.1.weight", "net.1.bias", "net.3.weight", "net.3.bias"]
    assert actor_params(actor).refinement.out.weight.abs().sum() == 0  # mu == 0 at initialization
    assert actor_params(actor).mode_residual.out.weight.abs().sum() == 0  # the planner's own logits


def test_an_actor_state_from_before_the_mode_residual_loads_as_the_policy_it_saved():
    model = make_model()
    saved, _ = make_actor_critic(model)
    with torch.no_grad():
        actor_params(saved).refinement.out.bias.fill_(0.3)
    old = {k: v for k, v in heads_state(actor_params(saved)).items() if not k.startswith("mode_residual.")}
    actor, _ = make_actor_critic(model)
    params = actor_params(actor)
    with torch.no_grad():  # a residual that had learned something before the load
        params.mode_residual.out.bias.fill_(1.0)
        params.mode_residual.out.weight.normal_()
    load_heads_state(params, {"actor_state": old}, "actor_state", "old.pt")
    obs = make_obs(2)
    with torch.no_grad():
        loaded, reference = actor.get_dist(obs.clone()), saved.get_dist(obs.clone())
    torch.testing.assert_close(loaded.mode_logits, reference.mode_logits, rtol=0, atol=0)
    torch.testing.assert_close(loaded.delta_loc, reference.delta_loc, rtol=0, atol=0)
    half = {**old, "mode_residual.out.bias": torch.zeros(1)}  # a part of it only: not from before it
    with pytest.raises(CheckpointError, match=r"missing \['mode_residual.out.weight'"):
        load_heads_state(params, {"actor_state": half}, "actor_state", "half.pt")
