"""On-policy expert guidance in the PPO update (guidance.*): the loss toward the expert plans of the batch's own
states, its schedule and config checks, a heads-only run that carries the labels and learns from them, and
DAgger's aggregate of labelled states (guidance.aggregate_frames: ppo_dagger) that the heads are fitted on."""

from __future__ import annotations

import json
import re
import signal

import pytest
import torch
import torch.nn.functional as F
from helpers import load_benchmark, plausible_anchors
from tensordict import TensorDict
from test_ppo import TINY, assert_same_policy

from policies.veteranad_actor.distribution import AnchoredModeRefinement, nearest_modes
from policies.veteranad_actor.keys import PLAN_KEY, PLAN_STORED
from rl_veteranad.common.checkpoint import CheckpointError, load_checkpoint
from rl_veteranad.common.config import ConfigError, load_config
from rl_veteranad.train import ppo
from rl_veteranad.train.config import GuidanceConfig, PPOConfig
from rl_veteranad.train.ppo_dagger import LabelledStates
from rl_veteranad.train.ppo_objective import expert_guidance, guidance_weight

DELTA_MAX = torch.tensor([1.0, 0.5, 0.05])
VALID = torch.ones(4, dtype=torch.bool)  # every label a plan


def guidance_config(**fields) -> GuidanceConfig:
    return GuidanceConfig(**({"coef": 1.0, "final_fraction": 1.0, "mode_weight": 1.0, "mode_target": "nearest",
                              "plan_weight": 1.0, "brake_weight": 1.0,
                              "refined_mode": "nearest", "ppo": True, "aggregate_frames": 0, "fit_steps": 1,
                              "fit_minibatch_size": 1, "fit_lr": 1e-3, "fit_max_grad_norm": 1.0} | fields))


def distribution(mode_logits, delta_loc, mode_plans) -> AnchoredModeRefinement:
    return AnchoredModeRefinement(mode_logits, mode_plans, delta_loc, torch.full(mode_plans.shape[-2:], 0.3),
                                  DELTA_MAX)


def test_the_nearest_mode_is_the_one_of_least_mean_xy_distance():
    plans = plausible_anchors()[None].repeat(2, 1, 1, 1)  # (2, M, T, 3)
    expert = torch.stack([plans[0, 5] + torch.tensor([0.3, -0.2, 0.4]), plans[1, 11]])
    expert[1, :, 2] += 3.0  # the heading does not count
    assert nearest_modes(plans, expert).tolist() == [5, 11]
    distances = (plans[0, :, :, :2] - expert[0, :, :2]).norm(dim=-1).mean(-1)
    assert int(distances.argmin()) == 5


def test_the_guidance_loss_is_the_nearest_modes_cross_entropy_and_refined_l1():
    torch.manual_seed(0)
    plans = plausible_anchors()[None].repeat(4, 1, 1, 1)
    logits, loc = torch.randn(4, plans.shape[1]), 0.3 * torch.randn(plans.shape)
    expert = plans[:, 3] + torch.tensor([0.4, 0.2, 0.01])  # within delta_max of mode 3
    out = expert_guidance(distribution(logits, loc, plans), expert, VALID,
                          guidance_config(mode_weight=2.0, plan_weight=0.5))
    ce = torch.nn.functional.cross_entropy(logits, torch.full((4,), 3))
    l1 = (plans[:, 3] + DELTA_MAX * torch.tanh(loc[:, 3]) - expert).abs().mean()
    assert out["mode_ce"] == pytest.approx(float(ce)) and out["plan_l1"] == pytest.approx(float(l1))
    assert out["total"] == pytest.approx(2.0 * float(ce) + 0.5 * float(l1))
    assert out["chose_nearest"] == pytest.approx(float((logits.argmax(-1) == 3).float().mean()))


def test_the_out_of_reach_target_moves_the_mode_choice_only_where_the_driven_mode_goes_astray_across():
    """guidance.mode_target=out_of_reach: the cross-entropy toward the nearest mode where the argmax mode strays
    across from the expert plan by more than 0.95 x delta_max at some waypoint, toward the argmax mode itself where
    it does not, however far along (the expert's speed is not taught)."""
    plans = torch.zeros(2, 4, 8, 3)
    plans[..., 0] = torch.arange(1, 9) * torch.tensor([2.0, 4.0, 4.0, 6.0])[:, None]  # four speeds along x
    plans[:, 2, :, 1] = torch.linspace(0.5, 4.0, 8)  # mode 2 bends 4 m to the left, the others go straight
    expert = plans[:, 1].clone()  # straight on at mode 1's speed ...
    expert[1, :, 1] = torch.linspace(0.5, 4.0, 8)  # ... and, on frame 1, mode 2's turn left
    logits = torch.tensor([[2.0, 1.0, 0.0, -1.0], [0.0, 1.0, 0.0, 3.0]])  # the policy drives modes 0 and 3
    valid = torch.ones(2, dtype=torch.bool)
    config = guidance_config(mode_target="out_of_reach", plan_weight=0.0)
    out = expert_guidance(distribution(logits, torch.zeros_like(plans), plans), expert, valid, config)
    log_p = logits.log_softmax(-1)
    # frame 0: mode 0 goes straight as the expert does, only slower: kept; frame 1: mode 3 goes straight where the
    # expert turns 4 m across, past 0.95 x 0.5 m: the nearest mode, 2
    assert float(out["mode_ce"]) == pytest.approx(float(-(log_p[0, 0] + log_p[1, 2]) / 2), rel=1e-5)
    assert float(out["chose_nearest"]) == pytest.approx(0.5)
    nearest = expert_guidance(distribution(logits, torch.zeros_like(plans), plans), expert, valid,
                              guidance_config(plan_weight=0.0))
    # the default credits the expert's speed on frame 0 too (mode 1)
    assert float(nearest["mode_ce"]) == pytest.approx(float(-(log_p[0, 1] + log_p[1, 2]) / 2), rel=1e-5)
    with pytest.raises(ConfigError, match=r"guidance.mode_target"):
        load_config(PPOConfig, "ppo.yaml", overrides=["guidance.mode_target=lateral_reach"])


def test_frames_whose_label_is_no_plan_count_nothing():
    torch.manual_seed(2)
    plans = plausible_anchors()[None].repeat(4, 1, 1, 1)
    logits = torch.randn(4, plans.shape[1], requires_grad=True)
    loc = (0.3 * torch.randn(plans.shape)).requires_grad_()
    expert = plans[:, 3] + torch.tensor([0.4, 0.2, 0.01])
    expert[1:3, :, 0] -= 40.0  # off its route, PDM-Closed's plan leaps back: the env marks it no plan
    valid = torch.tensor([True, False, False, True])
    config = guidance_config()
    out = expert_guidance(distribution(logits, loc, plans), expert, valid, config)
    kept = expert_guidance(distribution(logits[valid], loc[valid], plans[valid]), expert[valid], valid[valid], config)
    for name in ("total", "mode_ce", "plan_l1", "chose_nearest"):
        assert float(out[name]) == pytest.approx(float(kept[name])), name
    assert float(out["valid_fraction"]) == pytest.approx(0.5)
    out["total"].backward()
    assert torch.equal(logits.grad[~valid], torch.zeros_like(logits.grad[~valid]))
    assert torch.equal(loc.grad[~valid], torch.zeros_like(loc.grad[~valid])) and loc.grad[valid].abs().sum() > 0
    none = expert_guidance(distribution(logits, loc, plans), expert, torch.zeros(4, dtype=torch.bool), config)
    assert none["total"] == 0.0 and none["valid_fraction"] == 0.0


def test_an_expert_plan_beyond_the_refinements_reach_pulls_it_to_the_edge_and_no_further():
    """Past delta_max the L1 would push the pre-tanh mean on without end, where the log-prob of a sampled
    refinement (which inverts tanh) is lost; the target is the expert plan moved into 0.95 x delta_max."""
    plans = plausible_anchors()[None].repeat(4, 1, 1, 1)
    logits = torch.zeros(4, plans.shape[1])
    logits[:, 2] = 5.0  # the driven mode
    loc = torch.zeros(plans.shape, requires_grad=True)
    expert = plans[:, 2] + torch.tensor([30.0, -10.0, 1.0])  # far past delta_max on every coordinate
    config = guidance_config(mode_weight=0.0, refined_mode="driven")
    optimizer = torch.optim.Adam([loc], lr=0.2)
    for _ in range(300):
        optimizer.zero_grad()
        expert_guidance(distribution(logits, loc, plans), expert, VALID, config)["total"].backward()
        optimizer.step()
    reached = DELTA_MAX * torch.tanh(loc[:, 2].detach())
    torch.testing.assert_close(reached, (0.95 * DELTA_MAX * torch.tensor([1.0, -1.0, 1.0])).expand_as(reached),
                               atol=0.01, rtol=0.0)
    assert loc.detach().abs().max() < 2.5  # atanh(0.95) = 1.83: the log-prob of its samples stays exact
    dist = distribution(logits, loc.detach(), plans)
    u = loc.detach()[:, 2] + 0.3 * torch.randn_like(loc[:, 2])  # a draw at sigma 0.3, as the distribution draws
    packed = torch.cat([torch.full((4, 1), 2.0), (DELTA_MAX * torch.tanh(u)).flatten(1)], dim=-1)
    expected = (torch.distributions.Normal(loc.detach()[:, 2], 0.3).log_prob(u)
                - torch.log(DELTA_MAX * (1 - torch.tanh(u) ** 2))).sum((-2, -1)) + dist.categorical.log_prob(
        torch.full((4,), 2))
    torch.testing.assert_close(dist.log_prob(packed), expected, atol=1e-3, rtol=1e-4)



def test_the_frames_where_the_expert_brakes_beyond_reach_weigh_brake_weight():
    """guidance.brake_weight: a frame whose expert stops where the driven mode drives on (its 4 s waypoint under
    half the mode's and past the refinement's reach) weighs brake_weight in both terms' weighted means; an expert a
    little slower than the mode, or near it, weighs 1."""
    plans = plausible_anchors()[None].repeat(4, 1, 1, 1)
    logits, loc = torch.randn(4, plans.shape[1]), 0.3 * torch.randn(plans.shape)
    logits[:, 2] += 10.0  # the policy drives mode 2
    driven = plans[:, 2]
    assert float(driven[0, -1, 0]) > 4.0  # it drives ahead
    expert = driven + torch.tensor([0.2, 0.1, 0.01])
    expert[0] = 0.0  # a stop
    expert[1, :, 0] = 0.9 * driven[1, :, 0]  # a little slower
    dist = distribution(logits, loc, plans)
    target = dist.reachable(torch.full((4,), 2), expert, 0.95)
    l1 = (driven + DELTA_MAX * torch.tanh(loc[:, 2]) - target).abs().mean((-2, -1))
    ce = F.cross_entropy(logits, nearest_modes(plans, expert), reduction="none")
    for weight in (1.0, 3.0):
        out = expert_guidance(dist, expert, VALID, guidance_config(refined_mode="driven", brake_weight=weight))
        weights = torch.tensor([weight, 1.0, 1.0, 1.0])
        assert float(out["plan_l1"]) == pytest.approx(float((weights * l1).sum() / weights.sum()), rel=1e-5)
        assert float(out["mode_ce"]) == pytest.approx(float((weights * ce).sum() / weights.sum()), rel=1e-5)
        assert float(out["braking_fraction"]) == pytest.approx(0.25)
    with pytest.raises(ConfigError, match=r"guidance.brake_weight"):
        guidance_config(brake_weight=-1.0)

def test_the_driven_mode_variant_refines_the_argmax_mode_toward_the_expert_and_keeps_the_nearest_modes_ce():
    plans = plausible_anchors()[None].repeat(4, 1, 1, 1)
    logits, loc = torch.randn(4, plans.shape[1]), 0.3 * torch.randn(plans.shape)
    logits[:, 5] += 10.0  # the policy drives mode 5; the expert plan lies near mode 3
    expert = plans[:, 3] + torch.tensor([0.4, 0.2, 0.01])
    nearest = expert_guidance(distribution(logits, loc, plans), expert, VALID, guidance_config())
    driven = expert_guidance(distribution(logits, loc, plans), expert, VALID, guidance_config(refined_mode="driven"))
    assert driven["mode_ce"] == nearest["mode_ce"]  # the cross-entropy still names the nearest mode
    # mode 5 lies farther from the expert plan than its refinement reaches: the L1 pulls to the edge of its reach
    target = plans[:, 5] + (expert - plans[:, 5]).clamp(-0.95 * DELTA_MAX, 0.95 * DELTA_MAX)
    l1 = (plans[:, 5] + DELTA_MAX * torch.tanh(loc[:, 5]) - target).abs().mean()
    assert driven["plan_l1"] == pytest.approx(float(l1)) and driven["plan_l1"] > nearest["plan_l1"]
    with pytest.raises(ConfigError, match=r"guidance.refined_mode"):
        load_config(PPOConfig, "ppo.yaml", overrides=["guidance.refined_mode=best"])


@pytest.mark.parametrize("mode_weight, plan_weight", [(1.0, 1.0), (0.0, 1.0), (1.0, 0.0)])
def test_descending_the_guidance_loss_picks_the_expert_mode_and_refines_toward_the_expert(mode_weight, plan_weight):
    """A few Adam steps on the loss alone: the nearest mode becomes the argmax, and its mean refined plan closes
    the gap to the expert plan; a term weighted 0 moves nothing of its own parameters."""
    torch.manual_seed(1)
    plans = plausible_anchors()[None].repeat(8, 1, 1, 1)
    logits = torch.zeros(8, plans.shape[1], requires_grad=True)
    loc = torch.zeros(plans.shape, requires_grad=True)
    expert = plans[:, 7] + torch.tensor([0.6, -0.3, 0.02])
    config = guidance_config(mode_weight=mode_weight, plan_weight=plan_weight)
    start = expert_guidance(distribution(logits, loc, plans), expert, VALID.repeat(2), config)
    optimizer = torch.optim.Adam([logits, loc], lr=0.05)
    for _ in range(40):
        optimizer.zero_grad()
        expert_guidance(distribution(logits, loc, plans), expert, VALID.repeat(2), config)["total"].backward()
        optimizer.step()
    end = expert_guidance(distribution(logits, loc, plans), expert, VALID.repeat(2), config)
    if mode_weight:
        assert end["chose_nearest"] == 1.0 and torch.softmax(logits, -1)[:, 7].min() > 0.5
    else:
        assert torch.equal(logits, torch.zeros_like(logits))
    if plan_weight:
        assert end["plan_l1"] < 0.2 * start["plan_l1"]
        assert torch.equal(loc[:, :7], torch.zeros_like(loc[:, :7]))  # only the nearest mode is refined
    else:
        assert torch.equal(loc, torch.zeros_like(loc))


def test_the_guidance_weight_decays_linearly_to_its_final_fraction():
    config = guidance_config(coef=2.0, final_fraction=0.25)
    assert [guidance_weight(config, i, 5) for i in range(5)] == pytest.approx([2.0, 1.625, 1.25, 0.875, 0.5])
    assert guidance_weight(guidance_config(coef=0.0), 3, 5) == 0.0


@pytest.mark.parametrize("overrides, message", [
    (["guidance.ppo=false"], "guidance.ppo=false leaves out the PPO objective, and guidance.coef=0 the expert's: "
                             "nothing would train the actor; set guidance.coef > 0 (DAgger), or guidance.ppo=true"),
    (["guidance.coef=1", "guidance.final_fraction=1.5"], "guidance.final_fraction=1.5 must lie in [0, 1]"),
    (["guidance.coef=-1"], "guidance.coef must be at least 0, got -1"),
    (["guidance.aggregate_frames=1000", "optim.train=heads"], "guidance.aggregate_frames=1000 keeps the "
     "expert-labelled states, but guidance.coef=0 computes no labels: set guidance.coef > 0"),
    (["guidance.aggregate_frames=1000", "guidance.coef=1"], "guidance.aggregate_frames=1000 keeps each labelled "
     "frame's stored planner outputs (7 KB of the tiny model's), which only optim.train=heads stores"),
    (["guidance.fit_lr=0"], "guidance.fit_lr must be > 0, got 0"),
    (["guidance.fit_steps=0"], "guidance.fit_steps must be at least 1, got 0"),
])
def test_a_guidance_config_that_cannot_train_is_refused(overrides, message):
    with pytest.raises(ConfigError, match=re.escape(message)):
        load_config(PPOConfig, "ppo.yaml", overrides=overrides)


@pytest.mark.slow
def test_dagger_on_the_heads_reads_the_expert_plans_the_rollouts_carry(tiny_checkpoint, tmp_path, monkeypatch):
    """guidance.ppo=false, heads only: the batch carries each state's PDM-Closed plan at the root (the frame
    observed) and under next (the one after), the weight decays on schedule and the update logs the guidance."""
    batches = []
    statistics = ppo.batch_statistics
    monkeypatch.setattr(ppo, "batch_statistics", lambda batch: batches.append(batch.clone()) or statistics(batch))
    run = ["--init", str(tiny_checkpoint), f"run_dir={tmp_path}", *TINY, "iterations=3", "eval.perception_episodes=0",
           "optim.train=heads", "guidance.coef=1", "guidance.ppo=false", "guidance.final_fraction=0.5",
           "optim.lr=1e-2"]
    assert ppo.main(run) == 0
    batch = batches[0]
    assert batch["expert_plan"].shape == (2, 8, 8, 3)
    assert (batch["expert_plan"][..., 0] > 0).all()  # a plan ahead, not an empty label
    going_on = ~batch["next", "done"][:, :-1].squeeze(-1)
    assert torch.equal(batch["expert_plan"][:, 1:][going_on], batch["next", "expert_plan"][:, :-1][going_on])
    history = json.loads((tmp_path / "history.json").read_text())["train"]
    assert [h["guidance_weight"] for h in history] == pytest.approx([1.0, 0.75, 0.5])
    assert "guidance_plan_l1" not in history[0]  # the critic warm-up runs no actor
    assert history[1]["guidance_plan_l1"] > 0 and history[1]["guidance_mode_ce"] > 0
    assert "loss_objective" in history[1]  # computed for the log, left out of the update (guidance.ppo=false)


def labelled_frames(first: float, frames: int = 4) -> TensorDict:
    """A batch of (2 envs, frames / 2 steps) whose every tensor holds its frame's number, from ``first`` on."""
    number = first + torch.arange(frames, dtype=torch.float32).reshape(2, frames // 2)
    shapes = {"trajectories": (20, 8, 3), "scores": (20,), "features": (20, 16), "scene_feature": (16,)}
    stored = {name: number[..., *(None,) * len(shapes[name])].expand(2, frames // 2, *shapes[name]).clone()
              for name in PLAN_STORED}
    return TensorDict({PLAN_KEY: stored, "expert_plan": number[..., None, None].expand(2, frames // 2, 8, 3).clone(),
                       "expert_plan_valid": torch.ones(2, frames // 2, dtype=torch.bool),
                       "other": torch.zeros(2, frames // 2)}, batch_size=[2, frames // 2])


def test_the_aggregate_keeps_the_newest_iterations_on_disk_and_reopens_as_the_run_left_it(tmp_path):
    states = LabelledStates(tmp_path, capacity=8)
    for iteration in range(3):
        states.add(iteration, labelled_frames(first=10 * iteration))
    # 12 frames in three iterations of 4: the oldest iteration is dropped, from memory and from disk
    assert len(states) == 8 and sorted(states.parts) == [1, 2]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["iteration_00001.pt", "iteration_00002.pt"]
    assert "other" not in states.parts[1].keys()  # only what the heads read, and the label
    drawn = states.sample(64, torch.Generator().manual_seed(0))
    numbers = drawn["expert_plan"][:, 0, 0]
    assert set(numbers.tolist()) == {10.0, 11.0, 12.0, 13.0, 20.0, 21.0, 22.0, 23.0}  # every frame, none of the first
    for name in PLAN_STORED:  # each drawn frame's stored outputs stay with its own label
        assert torch.equal(drawn[PLAN_KEY, name].flatten(1).amin(1), numbers)
    assert torch.equal(states.sample(64, torch.Generator().manual_seed(0))["expert_plan"], drawn["expert_plan"])

    # a run that finished 2 iterations: iteration 2's file is of an unfinished one, to be collected again
    reopened = LabelledStates.open(tmp_path, capacity=8, start_iteration=2)
    assert sorted(reopened.parts) == [1] and torch.equal(reopened.parts[1]["expert_plan"],
                                                          states.parts[1]["expert_plan"])
    assert len(LabelledStates.open(tmp_path, capacity=8, start_iteration=3)) == 8
    one = LabelledStates.open(tmp_path, capacity=2, start_iteration=3)  # a smaller aggregate keeps the newest whole
    assert sorted(one.parts) == [2] and not (tmp_path / "iteration_00001.pt").exists()
    # a file written before the label's validity was kept is refused, not fitted on as if every label were a plan
    old = tmp_path / "old"
    LabelledStates(old, capacity=8).add(0, labelled_frames(first=0).exclude("expert_plan_valid").update(
        {"expert_plan_valid": torch.ones(2, 2, dtype=torch.bool)}))
    stored = torch.load(old / "iteration_00000.pt", weights_only=True)
    del stored["expert_plan_valid"]
    torch.save(stored, old / "iteration_00000.pt")
    with pytest.raises(CheckpointError, match=re.escape("lacks ['expert_plan_valid'] (written before the label's "
                                                        "validity was kept): start the run afresh in a new run_dir")):
        LabelledStates.open(old, capacity=8, start_iteration=1)


DAGGER = [*TINY, "iterations=3", "eval.perception_episodes=0", "optim.train=heads", "guidance.coef=1",
          "guidance.ppo=false", "guidance.aggregate_frames=40", "guidance.fit_steps=10",
          "guidance.fit_minibatch_size=8", "guidance.fit_lr=1e-2"]


@pytest.mark.slow
def test_dagger_fits_the_heads_on_every_labelled_state_so_far_and_resumes_as_the_uninterrupted_run(
        tiny_checkpoint, tmp_path, monkeypatch):
    straight = tmp_path / "straight"
    assert ppo.main(["--init", str(tiny_checkpoint), f"run_dir={straight}", *DAGGER]) == 0
    history = json.loads((straight / "history.json").read_text())["train"]
    # 16 frames an iteration, at most 40 kept: the third iteration's batch drops the first's
    assert [h["dagger_frames"] for h in history] == [16, 32, 32]
    assert sorted(p.name for p in (straight / "dagger").iterdir()) == ["iteration_00001.pt", "iteration_00002.pt"]
    assert all(h["dagger_skipped_steps"] == 0 and h["dagger_lr"] == pytest.approx(1e-2) for h in history)
    assert history[2]["dagger_plan_l1"] < history[0]["dagger_plan_l1"]  # the heads learn the expert's correction
    assert all("guidance_plan_l1" not in h for h in history)  # the guidance is the fit's, not the minibatches'
    start, end = load_checkpoint(tiny_checkpoint), load_checkpoint(straight / "last.pt")
    assert all(torch.equal(end["model_state"][name], value) for name, value in start["model_state"].items())
    moved = [name for name, value in end["actor_state"].items() if not torch.equal(value, end["reference"][
        "actor_state"][name])]
    # the planner frozen; the fit moves both heads (log_std: the KL regularization's, which the fit leaves alone)
    assert {name.split(".")[0] for name in moved} == {"refinement", "mode_residual", "log_std"}, moved

    statistics = ppo.batch_statistics

    def interrupting_statistics(*args, **kwargs):
        signal.raise_signal(signal.SIGTERM)  # stops the run once its first iteration is done
        return statistics(*args, **kwargs)

    cut = tmp_path / "cut"
    monkeypatch.setattr(ppo, "batch_statistics", interrupting_statistics)
    assert ppo.main(["--init", str(tiny_checkpoint), f"run_dir={cut}", *DAGGER]) == 143
    monkeypatch.setattr(ppo, "batch_statistics", statistics)
    assert ppo.main(["--resume", f"run_dir={cut}", *DAGGER]) == 0
    assert_same_policy(load_checkpoint(cut / "last.pt"), end)


def test_the_heads_fit_benchmark_lays_an_iterations_frames_env_by_env_in_the_collectors_order():
    """benchmarks/heads_fit.py tells each stored frame's scenario from the run's collector layout: the workers'
    [envs, steps] batches one after another, each worker's envs as ppo_collectors.worker_scenarios deals them."""
    heads_fit = load_benchmark("heads_fit")
    cfg = load_config(PPOConfig, "ppo.yaml", overrides=["collector.workers=2", "collector.envs_per_scenario=2"])
    scenarios = heads_fit.frame_scenarios(cfg, 1024)
    assert scenarios.shape == (1024,)
    blocks = scenarios.reshape(4, 256)  # two envs of 128 steps each
    assert (blocks == blocks[:, :1]).all()
    assert [cfg.scenarios[i] for i in blocks[:, 0].tolist()] == ["highway", "roundabout", "merge", "intersection"]
    one_worker = load_config(PPOConfig, "ppo.yaml", overrides=["collector.workers=1"])
    assert heads_fit.frame_scenarios(one_worker, 8).tolist() == [0, 0, 1, 1, 2, 2, 3, 3]
    with pytest.raises(ValueError, match="1020 frames does not split over the run's 8 envs"):
        heads_fit.frame_scenarios(cfg, 1020)
