"""On-policy expert guidance in the PPO update (guidance.*): the loss toward the expert plans of the batch's own
states, its schedule and config checks, and a heads-only run that carries the labels and learns from them."""

from __future__ import annotations

import json
import re

import pytest
import torch
from helpers import plausible_anchors
from test_ppo import TINY

from policies.veteranad_actor.distribution import AnchoredModeRefinement, nearest_modes
from rl_veteranad.common.config import ConfigError, load_config
from rl_veteranad.train import ppo
from rl_veteranad.train.config import GuidanceConfig, PPOConfig
from rl_veteranad.train.ppo_objective import expert_guidance, guidance_weight

DELTA_MAX = torch.tensor([1.0, 0.5, 0.05])


def guidance_config(**fields) -> GuidanceConfig:
    return GuidanceConfig(**({"coef": 1.0, "final_fraction": 1.0, "mode_weight": 1.0, "plan_weight": 1.0,
                              "ppo": True} | fields))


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
    out = expert_guidance(distribution(logits, loc, plans), expert, guidance_config(mode_weight=2.0, plan_weight=0.5))
    ce = torch.nn.functional.cross_entropy(logits, torch.full((4,), 3))
    l1 = (plans[:, 3] + DELTA_MAX * torch.tanh(loc[:, 3]) - expert).abs().mean()
    assert out["mode_ce"] == pytest.approx(float(ce)) and out["plan_l1"] == pytest.approx(float(l1))
    assert out["total"] == pytest.approx(2.0 * float(ce) + 0.5 * float(l1))
    assert out["chose_nearest"] == pytest.approx(float((logits.argmax(-1) == 3).float().mean()))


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
    start = expert_guidance(distribution(logits, loc, plans), expert, config)
    optimizer = torch.optim.Adam([logits, loc], lr=0.05)
    for _ in range(40):
        optimizer.zero_grad()
        expert_guidance(distribution(logits, loc, plans), expert, config)["total"].backward()
        optimizer.step()
    end = expert_guidance(distribution(logits, loc, plans), expert, config)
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
