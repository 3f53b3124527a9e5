"""The PPO objective of python -m rl_veteranad.train.ppo: torchrl's ClipPPOLoss and GAE, the regularization toward the
frozen initial policy, the expert guidance on the batch's own states, the auxiliary perception losses, and the
statistics of a collected batch."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from envs.metrics import STEP_SCORES
from policies.veteranad_actor.actor import observation_keys
from policies.veteranad_actor.distribution import AnchoredModeRefinement, nearest_modes
from policies.veteranad_actor.keys import PACKED_KEY
from rl_veteranad.model.losses import perception_label_keys, perception_losses, weighted_total
from rl_veteranad.train.config import GuidanceConfig, PPOConfig


class RegularizedClipPPOLoss(ClipPPOLoss):
    """ClipPPOLoss that keeps the current distribution and log-prob of the stored packed actions it computed, so
    the regularization toward the frozen policy needs no second forward of the actor.  ``_get_cur_log_prob`` is
    the hook torchrl names for this (its own error message: "implement your own logic in _get_cur_log_prob");
    ClipPPOLoss has no public accessor for the distribution of its last forward."""

    def _get_cur_log_prob(self, tensordict):
        log_prob, dist, is_composite = super()._get_cur_log_prob(tensordict)
        self.last_log_prob, self.last_dist = log_prob, dist
        return log_prob, dist, is_composite


def make_loss(cfg: PPOConfig, actor, critic) -> tuple[RegularizedClipPPOLoss, GAE]:
    lcfg = cfg.loss
    loss = RegularizedClipPPOLoss(actor, critic, clip_epsilon=lcfg.clip_epsilon, entropy_coeff=lcfg.entropy_coef,
                                  critic_coeff=lcfg.critic_coef, normalize_advantage=True, functional=False)
    # torchrl's GAE bootstraps through ("next", "terminated") only: a truncated step keeps V(next)
    gae = GAE(gamma=lcfg.gamma, lmbda=lcfg.lmbda, value_network=critic, average_gae=False, deactivate_vmap=True)
    return loss, gae


@torch.no_grad()
def add_frozen_targets(kind: str, frozen, batch: TensorDictBase, chunk: int = 64) -> None:
    """Once per batch: the frozen policy's log-prob of each stored packed action (kl) or its deterministic plan
    (bc), written to ``frozen_log_prob`` / ``frozen_plan``."""
    if kind == "none":
        return
    flat = batch.reshape(-1)
    keys = frozen.in_keys
    out = []
    for start in range(0, flat.numel(), chunk):
        part = flat[start:start + chunk]
        dist = frozen.get_dist(part.select(*keys).clone())
        out.append(dist.log_prob(part[PACKED_KEY]) if kind == "kl" else dist.deterministic_sample[1])
    values = torch.cat(out).reshape(batch.shape + out[0].shape[1:])
    batch.set("frozen_log_prob" if kind == "kl" else "frozen_plan", values)


def regularization(kind: str, loss: RegularizedClipPPOLoss, minibatch: TensorDictBase) -> torch.Tensor:
    """The regularization toward the frozen pretrained policy on a minibatch, after ``loss(minibatch)``.

    kl: KL(current || frozen) by the k3 estimator on the stored packed actions (log-prob differences):
        r = p_frozen / p_current, KL ~ mean(r - 1 - log r) >= 0.
    bc: L1 of the current deterministic plan (argmax mode + mean refinement; differentiable in P_f and mu) to
        the frozen policy's deterministic plan.
    """
    if kind == "kl":
        current = loss.last_log_prob
        log_r = minibatch["frozen_log_prob"].reshape(current.shape) - current
        return (log_r.exp() - 1 - log_r).mean()
    return (loss.last_dist.mean_plan() - minibatch["frozen_plan"]).abs().mean()


# the share of delta_max the guidance's L1 pulls a refinement to at most: past the bound it would push the
# pre-tanh mean mu on without end (a DAgger fit reached mu = 34), where tanh rounds to 1, so that the log-prob of
# a sampled refinement, which inverts tanh, is lost and PPO's ratio turns non-finite; atanh(0.95) = 1.8
GUIDANCE_REACH = 0.95


def expert_guidance(dist: AnchoredModeRefinement, expert_plan: torch.Tensor, valid: torch.Tensor,
                    cfg: GuidanceConfig) -> dict[str, torch.Tensor]:
    """The imitation loss toward the expert plans of a minibatch's own states (DAgger's labels, in the PPO update),
    on the current distribution (``loss.last_dist`` after ``loss(minibatch)``): the cross-entropy of the mode logits
    toward the mode each expert plan labels (``mode_targets``: the nearest one, or that one only where the driven
    mode goes astray across) and the L1 of a mode's mean refined plan to the expert plan moved into
    GUIDANCE_REACH x delta_max of that mode (guidance.refined_mode: the nearest mode, or the argmax mode the policy
    drives), weighted by guidance.mode_weight and guidance.plan_weight into ``total``; each the mean over the frames
    whose label is ``valid`` (EXPERT_PLAN_VALID_KEY: a plan the env would take), zero where none is.
    ``chose_nearest``: how often the argmax mode is already the credited one, and ``valid_fraction`` (no
    gradient)."""
    valid = valid.reshape(dist.mode_logits.shape[:-1]).to(expert_plan.dtype)
    nearest = nearest_modes(dist.mode_plans.detach(), expert_plan)
    credited = mode_targets(dist, expert_plan, nearest, cfg)
    refined = refined_modes(dist, nearest, cfg)
    braking = brakes_beyond_reach(dist, refined, expert_plan)
    weight = valid * torch.where(braking, cfg.brake_weight, 1.0).to(valid.dtype)
    total_weight = weight.sum().clamp(min=1.0)
    mode_ce = (F.cross_entropy(dist.mode_logits.flatten(0, -2), credited.flatten(), reduction="none")
               * weight.flatten()).sum() / total_weight
    target = dist.reachable(refined, expert_plan, GUIDANCE_REACH)  # P_f detached: the planning still follows it
    plan_l1 = ((dist.mean_plan(refined) - target).abs().mean((-2, -1)) * weight).sum() / total_weight
    chose = (dist.mode_logits.argmax(-1) == credited).to(valid.dtype)
    count = valid.sum().clamp(min=1.0)
    return {"total": cfg.mode_weight * mode_ce + cfg.plan_weight * plan_l1, "mode_ce": mode_ce, "plan_l1": plan_l1,
            "chose_nearest": (chose * valid).sum() / count, "valid_fraction": valid.mean(),
            "braking_fraction": (braking.to(valid.dtype) * valid).sum() / count}


def brakes_beyond_reach(dist: AnchoredModeRefinement, mode: torch.Tensor, expert_plan: torch.Tensor) -> torch.Tensor:
    """Per frame: whether the expert plan brakes where mode k drives on, past what its refinement can follow: the
    expert's last waypoint under half of P_f[k]'s distance ahead (x) and more than GUIDANCE_REACH x delta_max (x)
    short of it.  A stop at a junction that the mode would drive through; a highway expert a little slower than
    the mode is not one."""
    ahead = dist.mode_plan(mode).detach()[..., -1, 0]
    expert_ahead = expert_plan[..., -1, 0]
    return (expert_ahead < 0.5 * ahead) & (ahead - expert_ahead > GUIDANCE_REACH * dist.delta_max[..., -1, 0])


def mode_targets(dist: AnchoredModeRefinement, expert_plan: torch.Tensor, nearest: torch.Tensor,
                 cfg: GuidanceConfig) -> torch.Tensor:
    """The mode the guidance's cross-entropy credits, per frame (guidance.mode_target): ``nearest`` (the mode nearest
    the expert plan), or (out_of_reach) that mode only where the argmax mode's P_f strays from the expert plan across
    (y) by more than GUIDANCE_REACH x delta_max at some waypoint, past what its refinement can bring back, and the
    argmax mode itself where it does not.  The cross-entropy toward the nearest mode everywhere taught the mode
    choice the expert's speed, and it then drove into the cars ahead on the highway (docs/experiments.md, "The mode
    choice reads the ego status"); this one changes the choice only where it goes the wrong way."""
    if cfg.mode_target == "nearest":
        return nearest
    driven = dist.mode_logits.detach().argmax(-1)
    plan = dist.mode_plan(driven).detach()
    astray = ((plan[..., 1] - expert_plan[..., 1]).abs() > GUIDANCE_REACH * dist.delta_max[..., 1]).any(-1)
    return torch.where(astray, nearest, driven)


def refined_modes(dist: AnchoredModeRefinement, nearest: torch.Tensor, cfg: GuidanceConfig) -> torch.Tensor:
    """The mode whose refined plan the guidance's L1 pulls, per frame (guidance.refined_mode): ``nearest`` (the
    mode nearest the expert plan, ``nearest_modes``) or the argmax mode the policy drives."""
    return nearest if cfg.refined_mode == "nearest" else dist.mode_logits.detach().argmax(-1)


def guidance_weight(cfg: GuidanceConfig, iteration: int, iterations: int) -> float:
    """guidance.coef at ``iteration`` of ``iterations``, decayed linearly to coef x guidance.final_fraction."""
    return cfg.coef * (1.0 - (1.0 - cfg.final_fraction) * iteration / max(iterations - 1, 1))


def perception_aux_losses(model, minibatch: TensorDictBase) -> dict[str, torch.Tensor]:
    """The imitation's perception losses (``rl_veteranad.model.losses.perception_losses``) of VeteranAD's
    perception on a minibatch's frames, against the labels the training envs gave with them, and ``total``,
    their sum weighted by the model config's loss weights."""
    _, output = model.perceive({k: minibatch[k] for k in observation_keys(model)})
    losses = perception_losses(output, {k: minibatch[k] for k in perception_label_keys(model.cfg)}, model.cfg)
    return losses | {"total": weighted_total(losses, model.cfg)}


def batch_statistics(batch: TensorDictBase) -> dict[str, float]:
    """Return, sub-score means, collision rate and explained variance of a collected batch (after GAE)."""
    nxt = batch["next"]
    done = nxt["done"].squeeze(-1)
    stats = {"reward_mean": nxt["reward"].float().mean().item(), "episodes_ended": int(done.sum())}
    if done.any():
        stats["episode_return"] = nxt["episode_reward"].squeeze(-1)[done].float().mean().item()
        stats["collision_rate"] = nxt["collision"][done].float().mean().item()  # per ended episode
        stats["at_fault_collision_rate"] = nxt["at_fault_collision"][done].float().mean().item()
    stats["collision_per_step"] = nxt["collision"].float().mean().item()
    for name in STEP_SCORES:
        stats[name] = nxt[name].float().mean().item()
    target, value = batch["value_target"].flatten(), batch["state_value"].flatten()
    variance = target.var()
    stats["explained_variance"] = (1 - (target - value).var() / variance).item() if variance > 0 else float("nan")
    return stats
