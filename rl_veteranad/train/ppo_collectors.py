"""The training envs and the torchrl collector over them, for python -m rl_veteranad.train.ppo (docs/design.md 7).

The env config of training and of the val episodes (the ``env`` overrides, with what the critic, the aux losses
and the expert guidance need the training envs to give), each worker's envs, the collector (in-process,
MultiSyncCollector over worker processes, or torchrl's RayCollector), and the run's seeding rule (``reseed``).
What happens when a worker dies or hangs is rl_veteranad/train/ppo_faults.py's.
"""

from __future__ import annotations

import functools
import os

import torch
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import RewardSum, SerialEnv, TransformedEnv
from torchrl.envs.utils import ExplorationType
from torchrl.weight_update import SharedMemWeightSyncScheme

from envs.metrics import STEP_SCORES
from envs.scenarios import resolve_env_configs
from envs.torchrl_env import make_torchrl_env
from policies.veteranad_actor.actor import actor_params
from policies.veteranad_actor.critic import critic_reads_privileged_state
from rl_veteranad.common.config import ConfigError, merge
from rl_veteranad.common.pools import adopt_environment, single_threaded, use_the_forkserver
from rl_veteranad.model.losses import perception_label_keys
from rl_veteranad.train.config import PPOConfig

# per-step infos the training envs report (make_torchrl_env info_keys): the PDMS sub-scores and the infractions
INFO_KEYS = [*STEP_SCORES, "collision", "at_fault_collision", "off_road", "route_completed"]
EXPERT_PLAN_KEY = "expert_plan"  # the env's label (expert_plan_label): PDM-Closed's plan from the frame's state
EXPERT_PLAN_VALID_KEY = "expert_plan_valid"  # the env's: whether it would take that plan (DrivingEnv.plan_problems)
ENV_SEED_STRIDE = 1000  # iteration i's envs start their episodes from seed + ENV_SEED_STRIDE * i (reseed)


# ------------------------------------------------------------------ seeding
def reseed(seed: int, iteration: int | None = None) -> int:
    """The run's one seeding rule.  At the start of a run (``iteration`` None): torch from ``seed`` (the initial
    weights of what the run builds).  At the start of ``iteration``'s collection, and again when a new collector
    collects it after a fault: torch from ``seed + iteration`` (what the actor samples), so that a resumed run, or
    a restarted collection, repeats an uninterrupted one.  Returns the seed the envs start that collection's
    episodes from (``collector.reset_every_iteration``): ``seed + ENV_SEED_STRIDE * iteration`` (``seed`` at the
    start)."""
    if iteration is None:
        torch.manual_seed(seed)
        return seed
    torch.manual_seed(seed + iteration)
    return seed + ENV_SEED_STRIDE * iteration


# ------------------------------------------------------------------ the envs' config
def training_env_overrides(cfg: PPOConfig) -> dict:
    """The training envs' config: the ``env`` overrides, with the privileged state a privileged critic reads and
    the labels the auxiliary perception losses read."""
    needed = {**({"privileged_state": True} if critic_reads_privileged_state(cfg.critic) else {}),
              **({"compute_labels": True} if cfg.aux.coef > 0 else {}),
              **({"expert_plan_label": True} if cfg.guidance.coef > 0 else {})}
    return merge(cfg.env, needed, strict=False)


def training_info_keys(cfg: PPOConfig, actor) -> list[str]:
    """What the training envs report beside the observation: INFO_KEYS, with aux.coef > 0 the labels of each
    frame the auxiliary losses of the actor's planner read (``perception_label_keys``; any policy collects
    without them, benchmarks/collection_fps.py's constant velocity among them), and with guidance.coef > 0 the
    expert plan of each frame's state and whether it is a plan at all (EXPERT_PLAN_KEY, EXPERT_PLAN_VALID_KEY)."""
    return [*INFO_KEYS, *(perception_label_keys(actor_params(actor).model.cfg) if cfg.aux.coef > 0 else ()),
            *((EXPERT_PLAN_KEY, EXPERT_PLAN_VALID_KEY) if cfg.guidance.coef > 0 else ())]


def eval_env_overrides(cfg: PPOConfig) -> dict:
    """The val episodes' env config: the training overrides with the evaluation-only ones over them (the actor
    reads no privileged state, so the val envs compute none)."""
    return merge(cfg.env, cfg.eval.env, strict=False)


def check_env_overrides(cfg: PPOConfig) -> None:
    """A bad env override fails here, with the scenario named, before any model is built."""
    resolve_env_configs(cfg.scenarios, training_env_overrides(cfg))
    resolve_env_configs(cfg.scenarios, eval_env_overrides(cfg))


def check_ray_installed(cfg: PPOConfig) -> None:
    if cfg.collector.backend == "ray":
        try:
            import ray  # noqa: F401  (an optional dependency: pip install .[ray])
        except ImportError:
            raise ConfigError("collector.backend=ray needs the ray package, which is not installed: "
                              "pip install ray / collector.backend=local") from None


# ------------------------------------------------------------------ the workers' envs and the collector
def make_worker_env(scenarios: list[str], overrides: dict, info_keys: list[str],
                    environment: dict[str, str] | None = None):
    """One worker's envs: its scenarios side by side (a SerialEnv for several), with the episode return; a local
    worker process takes ``environment``, its caller's variables (a custom scenario's VETERANAD_SCENARIOS among
    them; a Ray node keeps its own)."""
    if environment is not None:
        adopt_environment(environment)
    single_threaded()
    if len(scenarios) == 1:
        env = make_torchrl_env(scenarios[0], overrides, info_keys)
    else:
        env = SerialEnv(len(scenarios), [functools.partial(make_torchrl_env, s, overrides, info_keys)
                                         for s in scenarios])
    return TransformedEnv(env, RewardSum())


def worker_scenarios(scenarios: list[str], workers: int, envs_per_scenario: int = 1) -> list[list[str]]:
    """Round-robin scenarios over the workers, every worker at least one, each in ``envs_per_scenario`` envs side
    by side (their actor plans for all of a worker's envs in one batch)."""
    if workers < 1:
        raise ConfigError(f"collector.workers must be >= 1, got {workers}")
    if workers > len(scenarios):
        scenarios = [scenarios[i % len(scenarios)] for i in range(workers)]
    return [[s for s in scenarios[i::workers] for _ in range(envs_per_scenario)] for i in range(workers)]


def make_collector(cfg: PPOConfig, actor) -> Collector | MultiSyncCollector:
    """The collector over the scenario mix: in-process for one worker, MultiSyncCollector for several, or
    torchrl's RayCollector (one remote Collector per worker) for ``collector.backend=ray``."""
    ccfg = cfg.collector
    info_keys = training_info_keys(cfg, actor)
    environment = dict(os.environ) if ccfg.backend == "local" else None
    fns = [functools.partial(make_worker_env, group, training_env_overrides(cfg), info_keys, environment)
           for group in worker_scenarios(list(cfg.scenarios), ccfg.workers, ccfg.envs_per_scenario)]
    per_worker = {"exploration_type": ExplorationType.RANDOM, "auto_register_policy_transforms": False}
    if ccfg.backend == "ray":
        from torchrl.collectors.distributed import RayCollector  # imports ray, an optional dependency

        rcfg = ccfg.ray
        # the workers are CPU actors: torchrl's default remote config asks for a GPU share when CUDA is visible.
        # Ray's own actor restarts (max_restarts, max_task_retries) do not serve: the retried weight update of a
        # restarted actor reads an object torchrl 0.14.1 already released (ReferenceCountingAssertionError), so a
        # dead remote collector is handled like a local worker, by a new collector (ppo_faults.Collection)
        remote = {"num_cpus": rcfg.cpus_per_worker, "num_gpus": 0, "memory": int(rcfg.memory_gb * 2**30)}
        # torchrl 0.14.1's RayCollector yields nothing for total_frames=-1 (it loops while collected < total)
        total = ccfg.frames_per_batch * cfg.iterations
        return RayCollector(fns, actor, frames_per_batch=ccfg.frames_per_batch, total_frames=total, sync=True,
                            num_collectors=len(fns), collector_kwargs=per_worker, remote_configs=remote,
                            ray_init_config={"address": rcfg.address, "num_cpus": rcfg.num_cpus,
                                             "include_dashboard": False, "log_to_driver": False})
    common = {"frames_per_batch": ccfg.frames_per_batch, "total_frames": -1, **per_worker}
    if len(fns) == 1:
        return Collector(fns[0], actor, **common)
    use_the_forkserver()  # torchrl starts the workers by multiprocessing's default
    # num_threads: torchrl otherwise sets the learner's own torch threads to (threads - envs), 1 on two cores,
    # for the whole run; the workers wait while the learner updates, so it may take every thread it was given.
    # sync=False: torchrl 0.14.1's default scheme waits for every worker's acknowledgement of new weights with no
    # timeout and no liveness check, so one dead worker hung the run forever (issue 17; the workers' parameters
    # are the shared buffer the learner writes, so they sample with the new weights without it), and the next
    # collection's faulty-process check then names the dead worker
    return MultiSyncCollector(fns, actor, num_threads=cfg.threads,
                              weight_sync_schemes={"policy": SharedMemWeightSyncScheme(sync=False)}, **common)


def restart_episodes(collector, seed: int) -> None:
    """Every env of the collector starts a fresh episode, seeded from ``seed`` (RayCollector has no reset: its
    remote Collectors are reset one by one)."""
    collector.set_seed(seed)
    remote = getattr(collector, "remote_collectors", None)
    if remote is None:
        collector.reset()
    else:
        import ray  # only a RayCollector has remote collectors

        ray.get([worker.reset.remote() for worker in remote])
