"""PPO moves the policy the way its advantages say (rl_veteranad/train/ppo_objective.py, policies/veteranad_actor/).

On a fixed batch sampled from a tiny random VeteranAD actor, the advantages favour one mode and, within it, one
direction of the refinement (forward).  A few updates of the project's own loss and optimizer (ClipPPOLoss, Adam over
``parameter_groups``) must raise that mode's probability and move its mean refinement that way; with the
advantages' sign flipped both must move the other way.  A cut gradient (a head that does not learn) leaves both
where they were, and the assertions fail.  Both ``optim.train`` modes: the heads on the stored planner outputs,
and the planning on the stored scenes.
"""

from __future__ import annotations

import pytest
import torch
from helpers import camera_inputs, make_model
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from envs.driving_env import PRIVILEGED_STATE_FIELDS
from policies.veteranad_actor.actor import actor_params
from policies.veteranad_actor.critic import make_actor_critic
from policies.veteranad_actor.keys import PACKED_KEY
from rl_veteranad.common.config import load_config
from rl_veteranad.train.config import PPOConfig
from rl_veteranad.train.ppo_objective import make_loss
from rl_veteranad.train.ppo_optimizer import make_optimizer, parameter_groups
from rl_veteranad.train.ppo_policy import collector_policy, freeze, learner_actor

FAVOURED = 3  # the mode the advantages favour
UPDATES = 10


def favoured_probability_and_refinement(learner, batch: TensorDict) -> tuple[float, float]:
    """The mean probability of the FAVOURED mode, and its mean refinement of x (delta_max tanh(mu), metres)."""
    with torch.no_grad():
        dist = learner.get_dist(batch.select(*learner.in_keys).clone())
        x = (dist.delta_max[..., 0] * torch.tanh(dist.delta_loc[:, FAVOURED, :, 0])).mean()
        return dist.categorical.probs[:, FAVOURED].mean().item(), x.item()


def updated(train: str, sign: float, lr: float, frames: int) -> tuple[tuple[float, float], tuple[float, float]]:
    """(probability, refinement) of the FAVOURED mode before and after UPDATES steps on advantages of ``sign``."""
    cfg = load_config(PPOConfig, "ppo.yaml", overrides=[f"optim.train={train}", f"optim.lr={lr}",
                                                           "regularization.kind=none", "threads=1"])
    model = make_model(seed=1)
    actor, critic = make_actor_critic(model, cfg)
    observations = TensorDict(camera_inputs(frames, seed=2), batch_size=[frames])
    torch.manual_seed(0)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        # flat logits: every mode is sampled often enough for the advantages to tell them apart
        # with what each mode's learner reads: the planner outputs (heads) or the scenes (planning)
        batch = collector_policy(cfg, actor)(observations.clone())
    freeze(cfg, model)
    learner = learner_actor(cfg, actor)
    mode = batch[PACKED_KEY][:, 0].long()
    delta_x = batch[PACKED_KEY][:, 1:].unflatten(-1, (-1, 3))[..., 0].mean(-1)
    # the favoured mode: good, every other: bad; a plan refined forward: good, backward: bad
    batch["advantage"] = sign * ((mode == FAVOURED).float() * 2 - 1 + (delta_x > 0).float() * 2 - 1)[:, None]
    batch["value_target"] = torch.zeros(frames, 1)
    batch["state_value"] = torch.zeros(frames, 1)
    # the privileged critic's inputs: it learns beside the actor, but the advantages are given
    batch["agents"] = torch.zeros(frames, 16, 8)
    batch["privileged_state"] = torch.zeros(frames, len(PRIVILEGED_STATE_FIELDS))
    loss_module, _ = make_loss(cfg, learner, critic)
    groups = parameter_groups(learner, critic)
    optimizer, _ = make_optimizer(cfg, groups)
    before = favoured_probability_and_refinement(learner, batch)
    for _ in range(UPDATES):
        out = loss_module(batch)
        optimizer.zero_grad()
        (out["loss_objective"] + out["loss_critic"]).backward()
        optimizer.step()
    return before, favoured_probability_and_refinement(learner, batch)


@pytest.mark.slow
# the planning: 0.3 M parameters, a smaller step; and fewer frames, each a forward and backward of the planning
@pytest.mark.parametrize("train, lr, frames", [("heads", 1e-2, 128), ("planning", 1e-3, 64)])
def test_ppo_raises_the_favoured_mode_and_refines_it_the_favoured_way(train, lr, frames):
    (p0, x0), (p1, x1) = updated(train, 1.0, lr, frames)
    assert p1 > p0 * 1.1, (p0, p1)
    assert x1 > x0 + 0.01, (x0, x1)
    (q0, y0), (q1, y1) = updated(train, -1.0, lr, frames)
    assert (q0, y0) == pytest.approx((p0, x0))  # the same batch and start
    assert q1 < q0 / 1.1, (q0, q1)
    assert y1 < y0 - 0.01, (y0, y1)


def test_the_heads_mode_moves_only_the_heads():
    cfg = load_config(PPOConfig, "ppo.yaml", overrides=["optim.train=heads"])
    model = make_model()
    actor, critic = make_actor_critic(model, cfg)
    freeze(cfg, model)
    groups = parameter_groups(learner_actor(cfg, actor), critic)
    params = actor_params(actor)
    heads = {id(p) for module in (params.refinement, params.mode_residual) for p in module.parameters()}
    assert {id(p) for p in groups["actor"]} == heads | {id(params.log_std)}
    assert "perception" not in groups and not any(p.requires_grad for p in model.parameters())
