"""The optimizer of python -m rl_veteranad.train.ppo and its schedule (docs/design.md 7): the trainable parameters by
group (the actor, the perception, the critic), each with its own learning rate and gradient clip, Adam over them
with a linearly decaying (or constant) learning rate, and the passes over each batch (the critic warm-up's or
PPO's)."""

from __future__ import annotations

import torch
from torch import nn

from policies.veteranad_actor.actor import actor_params
from rl_veteranad.train.config import PERCEPTION_MODULES, PPOConfig


def trainable_parameters(*modules: nn.Module) -> list[nn.Parameter]:
    """Each trainable parameter once (the actor and the critic share the planner)."""
    seen, out = set(), []
    for module in modules:
        for p in module.parameters():
            if p.requires_grad and id(p) not in seen:
                seen.add(id(p))
                out.append(p)
    return out


def parameter_groups(actor, critic) -> dict[str, list[nn.Parameter]]:
    """The trainable parameters by optimizer group, each with its own learning rate and gradient clip: ``actor``
    (the planning, the refinement head, log_std), ``perception`` (VeteranAD's perception parts not frozen; left
    out when there are none) and ``critic`` (its own: every critic reads detached or privileged inputs, so its
    value head shares nothing with the actor)."""
    model = actor_params(actor).model
    perception = trainable_parameters(*(getattr(model, part) for part in PERCEPTION_MODULES
                                        if isinstance(getattr(model, part, None), nn.Module)))
    taken = {id(p) for p in perception}
    groups = {"actor": [p for p in trainable_parameters(actor) if id(p) not in taken], "perception": perception}
    taken |= {id(p) for p in groups["actor"]}
    groups["critic"] = [p for p in trainable_parameters(critic) if id(p) not in taken]
    return {name: group for name, group in groups.items() if group or name != "perception"}


def warming_up_the_critic(cfg: PPOConfig, iteration: int) -> bool:
    """Whether ``iteration`` is one of the first ``optim.critic_warmup_iterations``, which update the critic alone
    (its value loss, without running the actor)."""
    return iteration < cfg.optim.critic_warmup_iterations


def epochs_at(cfg: PPOConfig, iteration: int) -> int:
    """Passes over the batch at ``iteration``: the critic warm-up's (value loss alone, cheap) or PPO's."""
    ocfg = cfg.optim
    return ocfg.critic_warmup_epochs if warming_up_the_critic(cfg, iteration) else ocfg.epochs


def total_updates(cfg: PPOConfig) -> int:
    minibatches = max(cfg.collector.frames_per_batch // cfg.optim.minibatch_size, 1)
    return sum(epochs_at(cfg, i) * minibatches for i in range(cfg.iterations))


def make_optimizer(cfg: PPOConfig, groups: dict[str, list[nn.Parameter]]):
    """Adam over the ``parameter_groups`` with their learning rates (optim.lr, optim.perception_lr,
    optim.critic_lr), and their schedule (linear decay to lr * lr_final_fraction over all updates, or constant)."""
    ocfg = cfg.optim
    rates = {"actor": ocfg.lr, "perception": ocfg.perception_lr, "critic": ocfg.critic_lr}
    optimizer = torch.optim.Adam([{"params": params, "lr": rates[name]} for name, params in groups.items()],
                                 eps=1e-5)
    total = max(total_updates(cfg), 1)
    floor = ocfg.lr_final_fraction
    schedule = (lambda step: max(1.0 - step / total, floor)) if ocfg.lr_schedule == "linear" else (lambda step: 1.0)
    return optimizer, torch.optim.lr_scheduler.LambdaLR(optimizer, schedule)
