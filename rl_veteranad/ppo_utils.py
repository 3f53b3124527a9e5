"""Construction helpers for python -m rl_veteranad.ppo (the loop itself lives in rl_veteranad/ppo.py).

Each helper builds one part from the config (configs/ppo.yaml): the training envs and the collector, the policy
from an --init checkpoint (refusing a mismatched one), the frozen reference policy, the loss / GAE / optimizer /
schedule, the regularization toward the frozen policy, the PPO update, the batch statistics and the closed-loop
evaluation of the deterministic actor.
"""

from __future__ import annotations

import copy
import functools
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import RewardSum, SerialEnv, TransformedEnv
from torchrl.envs.utils import ExplorationType
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from rl_veteranad.common.config import ConfigError, merge
from envs.rollout import EpisodeRunner, EpisodeTask
from envs.metrics import STEP_SCORES, aggregate, mean_step_score
from envs.scenarios import SCENARIOS, resolve_env_configs, scenario_seeds
from envs.torchrl_env import make_torchrl_env
from policies.checkpoint_policy import ActorPolicy
from rl_veteranad.model.planners import (
    build_planner,
    check_planner_matches,
    planner_from_checkpoint,
)
from policies.veteranad_actor import (
    PACKED_KEY,
    actor_params,
    load_heads_state,
    make_actor_critic,
    observation_keys,
)
from rl_veteranad.common.checkpoint import CheckpointError, load_checkpoint
from rl_veteranad.common.pools import single_threaded
from rl_veteranad.anchors import AnchorsError, read_anchors

# per-step infos the training envs report (make_torchrl_env info_keys): the PDMS sub-scores and the infractions
INFO_KEYS = [*STEP_SCORES, "collision", "at_fault_collision", "off_road", "route_completed"]


# ------------------------------------------------------------------ envs and collector
def env_overrides(cfg: dict) -> dict:
    """The training env config: ``env`` overrides with the reward form (and the labels only if needed)."""
    base = {"reward": {"form": cfg["reward_form"]}, "plan": {"invalid": cfg["plan_invalid"]}, "compute_labels": False}
    return merge(base, cfg["env"], strict=False)


def make_worker_env(scenarios: list[str], overrides: dict, info_keys: list[str]):
    """One worker's envs: its scenarios side by side (a SerialEnv for several), with the episode return."""
    single_threaded()
    if len(scenarios) == 1:
        env = make_torchrl_env(scenarios[0], overrides, info_keys)
    else:
        env = SerialEnv(len(scenarios), [functools.partial(make_torchrl_env, s, overrides, info_keys)
                                         for s in scenarios])
    return TransformedEnv(env, RewardSum())


def worker_scenarios(scenarios: list[str], workers: int) -> list[list[str]]:
    """Round-robin scenarios over the workers; every worker gets at least one."""
    if workers < 1:
        raise ConfigError(f"collector.workers must be >= 1, got {workers}")
    if workers > len(scenarios):
        scenarios = [scenarios[i % len(scenarios)] for i in range(workers)]
    return [scenarios[i::workers] for i in range(workers)]


def make_collector(cfg: dict, actor) -> Collector | MultiSyncCollector:
    """The collector over the scenario mix: in-process for one worker, MultiSyncCollector for several, or
    torchrl's RayCollector (one remote Collector per worker) for ``collector.backend=ray``."""
    ccfg = cfg["collector"]
    unknown = sorted(set(cfg["scenarios"]) - set(SCENARIOS))
    if unknown or not cfg["scenarios"]:
        raise ConfigError(f"scenarios must be a non-empty list from {list(SCENARIOS)}, got {cfg['scenarios']}")
    if ccfg["backend"] == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise ConfigError("collector.backend=ray needs the ray package, which is not installed: "
                              "pip install ray / collector.backend=local") from None
    elif ccfg["backend"] != "local":
        raise ConfigError(f"collector.backend must be local or ray, got {ccfg['backend']!r}")
    overrides = env_overrides(cfg)
    resolve_env_configs(cfg["scenarios"], overrides)  # a bad env override fails here, with the scenario named
    fns = [functools.partial(make_worker_env, group, overrides, INFO_KEYS)
           for group in worker_scenarios(list(cfg["scenarios"]), ccfg["workers"])]
    per_worker = {"exploration_type": ExplorationType.RANDOM, "auto_register_policy_transforms": False}
    if ccfg["backend"] == "ray":
        from torchrl.collectors.distributed import RayCollector

        rcfg = ccfg["ray"]
        # the workers are CPU actors: torchrl's default remote config asks for a GPU share when CUDA is visible
        remote = {"num_cpus": rcfg["cpus_per_worker"], "num_gpus": 0, "memory": int(rcfg["memory_gb"] * 2**30)}
        # torchrl 0.14.1's RayCollector yields nothing for total_frames=-1 (it loops while collected < total)
        total = ccfg["frames_per_batch"] * cfg["iterations"]
        return RayCollector(fns, actor, frames_per_batch=ccfg["frames_per_batch"], total_frames=total, sync=True,
                            num_collectors=len(fns), collector_kwargs=per_worker, remote_configs=remote,
                            ray_init_config={"address": rcfg["address"], "num_cpus": rcfg["num_cpus"],
                                             "include_dashboard": False, "log_to_driver": False})
    common = {"frames_per_batch": ccfg["frames_per_batch"], "total_frames": -1, **per_worker}
    if len(fns) == 1:
        return Collector(fns[0], actor, **common)
    return MultiSyncCollector(fns, actor, **common)


def restart_episodes(collector, seed: int) -> None:
    """Every env of the collector starts a fresh episode, seeded from ``seed`` (RayCollector has no reset: its
    remote Collectors are reset one by one)."""
    collector.set_seed(seed)
    remote = getattr(collector, "remote_collectors", None)
    if remote is None:
        collector.reset()
    else:
        import ray

        ray.get([worker.reset.remote() for worker in remote])


# ------------------------------------------------------------------ policy
def load_anchors_file(path: str | Path) -> torch.Tensor:
    """The run's ``anchors`` file (``rl_veteranad.anchors.read_anchors``: an anchors record, a checkpoint or a
    bare tensor); one it cannot use is a CheckpointError, which the PPO command reports like a bad --init."""
    try:
        return read_anchors(path)
    except AnchorsError as error:
        raise CheckpointError(f"{error} (anchors=null takes the --init checkpoint's)") from error


def build_policy_from_init(cfg: dict, init: str | Path):
    """The planner from the --init checkpoint (kind "pretrain" or "ppo"), refused if its planner, model config or
    anchors differ from the run's (``model``, ``anchors``); returns (model, actor, critic, init checkpoint)."""
    checkpoint = load_checkpoint(init)
    if checkpoint["kind"] not in ("pretrain", "ppo"):
        raise CheckpointError(f"--init {init} is a '{checkpoint['kind']}' checkpoint; expected a pretrain or ppo one")
    anchors = checkpoint["anchors"] if cfg["anchors"] is None else load_anchors_file(cfg["anchors"])
    model = build_planner(cfg["model"], anchors)
    check_planner_matches(checkpoint, model, f"--init {init}")
    model.load_state_dict(checkpoint["model_state"])
    actor, critic = make_actor_critic(model, cfg)
    if checkpoint["kind"] == "ppo":  # a fine-tuned policy: its refinement head, log_std and value head too
        load_policy_state(actor, critic, checkpoint, f"--init {init}")
    return model, actor, critic, checkpoint


def build_policy_from_scratch(cfg: dict):
    """A randomly initialized planner of the ``model`` config (VeteranAD, or AgentsMLP for model=agents_mlp; no
    imitation) on the ``anchors`` file: PPO from scratch; returns (model, actor, critic).  The anchors are the only
    thing it takes from the demonstrations."""
    if cfg["anchors"] is None:
        raise CheckpointError("--init scratch needs the anchors to plan around: pass anchors=data/demos/anchors.pt "
                              "(K-means over the demonstrations, written by rl_veteranad.pretrain)")
    model = build_planner(cfg["model"], load_anchors_file(cfg["anchors"]))
    actor, critic = make_actor_critic(model, cfg)
    return model, actor, critic


def build_policy_for_resume(cfg: dict, checkpoint: dict):
    model = planner_from_checkpoint(checkpoint)
    actor, critic = make_actor_critic(model, cfg)
    load_policy_state(actor, critic, checkpoint)
    return model, actor, critic


def heads_state(module: nn.Module) -> dict:
    """A state dict without the shared planner (``model.*``): refinement head + log_std, or the value head."""
    return {k: v.detach().cpu().clone() for k, v in module.state_dict().items() if not k.startswith("model.")}


def policy_state(actor, critic) -> dict:
    return {"actor_state": heads_state(actor_params(actor)), "critic_state": heads_state(critic.module)}


def load_policy_state(actor, critic, checkpoint: dict, where: str = "the checkpoint") -> None:
    load_heads_state(actor_params(actor), checkpoint, "actor_state", where)
    load_heads_state(critic.module, checkpoint, "critic_state", where)


def frozen_copy(actor):
    """The frozen reference policy: a deep copy of the initial actor (its own planner), no gradients."""
    frozen = copy.deepcopy(actor)
    for p in frozen.parameters():
        p.requires_grad_(False)
    return frozen.eval()


def freeze_encoder(model: nn.Module) -> None:
    """No gradients for the image encoder and the lift-splat image-to-BEV (VeteranAD's; a planner without images,
    AgentsMLP, has nothing to freeze and trains whole)."""
    if not hasattr(model, "image_encoder"):
        return
    for module in (model.image_encoder, model.image_to_bev):
        for p in module.parameters():
            p.requires_grad_(False)


def unique_trainable(*modules: nn.Module) -> list[nn.Parameter]:
    seen, out = set(), []
    for module in modules:
        for p in module.parameters():
            if p.requires_grad and id(p) not in seen:
                seen.add(id(p))
                out.append(p)
    return out


# ------------------------------------------------------------------ loss, advantage, optimizer
def make_loss(cfg: dict, actor, critic) -> tuple[RegularizedClipPPOLoss, GAE]:
    lcfg = cfg["loss"]
    loss = RegularizedClipPPOLoss(actor, critic, clip_epsilon=lcfg["clip_epsilon"], entropy_coeff=lcfg["entropy_coef"],
                       critic_coeff=lcfg["critic_coef"], normalize_advantage=True, functional=False)
    # torchrl's GAE bootstraps through ("next", "terminated") only: a truncated step keeps V(next)
    gae = GAE(gamma=lcfg["gamma"], lmbda=lcfg["lmbda"], value_network=critic, average_gae=False,
              deactivate_vmap=True)
    return loss, gae


def updates_per_iteration(cfg: dict) -> int:
    frames, minibatch = cfg["collector"]["frames_per_batch"], cfg["optim"]["minibatch_size"]
    return cfg["optim"]["epochs"] * max(frames // minibatch, 1)


def make_optimizer(cfg: dict, params: list[nn.Parameter]):
    ocfg = cfg["optim"]
    optimizer = torch.optim.Adam(params, lr=ocfg["lr"], eps=1e-5)
    total = max(cfg["iterations"] * updates_per_iteration(cfg), 1)
    floor = ocfg["lr_final_fraction"]
    schedule = (lambda step: max(1.0 - step / total, floor)) if ocfg["lr_schedule"] == "linear" else (lambda step: 1.0)
    if ocfg["lr_schedule"] not in ("linear", "constant"):
        raise ConfigError(f"optim.lr_schedule must be linear or constant, got {ocfg['lr_schedule']!r}")
    return optimizer, torch.optim.lr_scheduler.LambdaLR(optimizer, schedule)


class RegularizedClipPPOLoss(ClipPPOLoss):
    """ClipPPOLoss that keeps the current distribution and log-prob of the stored packed actions it computed,
    so the regularization toward the frozen policy needs no second forward of the actor."""

    def _get_cur_log_prob(self, tensordict):
        log_prob, dist, is_composite = super()._get_cur_log_prob(tensordict)
        self.last_log_prob, self.last_dist = log_prob, dist
        return log_prob, dist, is_composite


@torch.no_grad()
def add_frozen_targets(kind: str, frozen, batch: TensorDictBase, chunk: int = 64) -> None:
    """Once per batch: the frozen policy's log-prob of each stored packed action (kl) or its deterministic plan
    (bc), written to ``frozen_log_prob`` / ``frozen_plan``."""
    if kind not in ("kl", "bc", "none"):
        raise ConfigError(f"regularization.kind must be kl, bc or none, got {kind!r}")
    if kind == "none":
        return
    flat = batch.reshape(-1)
    keys = observation_keys(actor_params(frozen).model)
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
    dist = loss.last_dist
    mode = dist.mode_logits.argmax(-1)
    plan = dist._gather(dist.mode_plans + dist.delta_max * torch.tanh(dist.delta_loc), mode)
    return (plan - minibatch["frozen_plan"]).abs().mean()


def ppo_update(cfg: dict, batch: TensorDictBase, loss: RegularizedClipPPOLoss, optimizer, scheduler,
               params: list[nn.Parameter], critic_only: bool) -> dict[str, float]:
    """Minibatch epochs over the flattened batch (it already holds the GAE advantage and value target, and the
    frozen policy's targets of ``add_frozen_targets``)."""
    ocfg, rcfg = cfg["optim"], cfg["regularization"]
    flat = batch.reshape(-1)
    n, size = flat.numel(), min(cfg["optim"]["minibatch_size"], flat.numel())
    sums: dict[str, float] = {}
    count = 0
    for _ in range(ocfg["epochs"]):
        order = torch.randperm(n)
        for start in range(0, n - size + 1, size):
            minibatch = flat[order[start:start + size]].clone()
            reg = torch.zeros(())
            if critic_only:  # critic warm-up: the value loss alone, without running the actor
                total = loss.loss_critic(minibatch)[0].mean()
                out = {"loss_critic": total.detach(), "kl_approx": 0.0, "clip_fraction": 0.0}
            else:
                out = loss(minibatch)
                total = out["loss_objective"] + out["loss_entropy"] + out["loss_critic"]
                if rcfg["kind"] != "none" and rcfg["coef"] > 0:
                    reg = regularization(rcfg["kind"], loss, minibatch)
                    total = total + rcfg["coef"] * reg
            optimizer.zero_grad(set_to_none=True)
            total.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(params, ocfg["max_grad_norm"])
            optimizer.step()
            scheduler.step()
            keys = ("loss_objective", "loss_critic", "loss_entropy", "entropy", "kl_approx", "clip_fraction")
            values = {k: out[k] for k in keys if k in out} | {f"reg_{rcfg['kind']}": reg.detach(),
                                                               "grad_norm": grad_norm}
            for k, v in values.items():
                sums[k] = sums.get(k, 0.0) + float(torch.as_tensor(v).detach())
            count += 1
    return {k: v / max(count, 1) for k, v in sums.items()} | {"lr": scheduler.get_last_lr()[0]}


# ------------------------------------------------------------------ statistics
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


# ------------------------------------------------------------------ closed-loop evaluation
def evaluate_closed_loop(cfg: dict, actor) -> dict:
    """Per-scenario and overall closed-loop metrics (envs.metrics) of the deterministic actor on val seeds."""
    ecfg = cfg["eval"]
    overrides = merge(env_overrides(cfg), ecfg["env"], strict=False)
    policy = ActorPolicy(actor)
    runner = EpisodeRunner(overrides, lambda spec: policy)
    configs = resolve_env_configs(cfg["scenarios"], overrides)
    records = [runner.run(EpisodeTask("ppo", scenario, seed))
               for scenario, config in configs.items()
               for seed in scenario_seeds(config, "val", ecfg["episodes"])]
    runner.close()
    out = {scenario: aggregate([r for r in records if r.scenario == scenario]) for scenario in configs}
    out["overall"] = aggregate(records)
    out["overall"]["pdms"] = mean_step_score(records, "pdms")
    return out
