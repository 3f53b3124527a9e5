"""Construction helpers for python -m rl_veteranad.ppo (the loop and the update live in rl_veteranad/ppo.py).

Each ``make_*`` builds one part from the typed config (``rl_veteranad.run_configs.PPOConfig``): the training envs
and the collector, the policy (from an --init checkpoint, from scratch, or from last.pt), the frozen reference
policy, the optimizer and schedule (the loss and GAE: ``rl_veteranad.ppo_objective.make_loss``).  Beside them:
what a checkpoint holds, and the closed-loop evaluation of the deterministic actor.
"""

from __future__ import annotations

import contextlib
import copy
import functools
import os
import signal
import sys
from collections.abc import Iterator
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import RewardSum, SerialEnv, TransformedEnv
from torchrl.envs.utils import ExplorationType
from torchrl.weight_update import SharedMemWeightSyncScheme
from tqdm import tqdm

from envs.metrics import STEP_SCORES, aggregate, mean_step_score
from envs.rollout import EpisodeTask, run_episodes
from envs.scenarios import resolve_env_configs, scenario_seeds
from envs.torchrl_env import make_torchrl_env
from policies.checkpoint_policy import ActorPolicy
from policies.veteranad_actor import (
    PLAN_KEY,
    SCENE_KEY,
    actor_params,
    critic_reads_privileged_state,
    load_policy_state,
    make_actor_critic,
    policy_state,
    stored_input_actor,
    storing_actor,
)
from rl_veteranad.anchors import AnchorsError, read_anchors
from rl_veteranad.common.checkpoint import CheckpointError, load_checkpoint
from rl_veteranad.common.config import ConfigError, as_plain_data, merge
from rl_veteranad.common.pools import (
    adopt_environment,
    how_it_ended,
    process_state,
    single_threaded,
    use_the_forkserver,
)
from rl_veteranad.data import DatasetError
from rl_veteranad.model.losses import perception_label_keys
from rl_veteranad.model.planners import build_planner, check_planner_matches, planner_from_checkpoint
from rl_veteranad.open_loop_metrics import open_loop_test_set, perception_metrics
from rl_veteranad.run_configs import PERCEPTION_MODULES, PPOConfig

# per-step infos the training envs report (make_torchrl_env info_keys): the PDMS sub-scores and the infractions
INFO_KEYS = [*STEP_SCORES, "collision", "at_fault_collision", "off_road", "route_completed"]
EXPERT_PLAN_KEY = "expert_plan"  # the env's label (expert_plan_label): PDM-Closed's plan from the frame's state
PING_S = 30.0  # [s] a Ray remote collector that does not answer a ping within this is taken to be dead


# ------------------------------------------------------------------ envs and collector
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
    expert plan of each frame's state (EXPERT_PLAN_KEY)."""
    return [*INFO_KEYS, *(perception_label_keys(actor_params(actor).model.cfg) if cfg.aux.coef > 0 else ()),
            *((EXPERT_PLAN_KEY,) if cfg.guidance.coef > 0 else ())]


def check_aux(cfg: PPOConfig, model: nn.Module) -> None:
    if cfg.aux.coef > 0 and not hasattr(model, "perceive"):
        raise ConfigError(f"aux.coef={cfg.aux.coef} trains a perception on the rollouts' labels, but the "
                          f"{model.planner} planner perceives nothing: set aux.coef=0")


def eval_env_overrides(cfg: PPOConfig) -> dict:
    """The val episodes' env config: the training overrides with the evaluation-only ones over them (the actor
    reads no privileged state, so the val envs compute none)."""
    return merge(cfg.env, cfg.eval.env, strict=False)


def check_env_overrides(cfg: PPOConfig) -> None:
    """A bad env override fails here, with the scenario named, before any model is built."""
    resolve_env_configs(cfg.scenarios, training_env_overrides(cfg))
    resolve_env_configs(cfg.scenarios, eval_env_overrides(cfg))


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


def check_ray_installed(cfg: PPOConfig) -> None:
    if cfg.collector.backend == "ray":
        try:
            import ray  # noqa: F401  (an optional dependency: pip install .[ray])
        except ImportError:
            raise ConfigError("collector.backend=ray needs the ray package, which is not installed: "
                              "pip install ray / collector.backend=local") from None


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
        # dead remote collector is handled like a local worker, by a new collector (Collection.restart)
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


def dead_workers(collector) -> list[str]:
    """The collector's worker processes that ended, each as "worker i (pid p) ended by SIGKILL" or "... exited
    with code c"; empty for a collector without worker processes, when all live, or once torchrl has closed them
    (its faulty-process check does, after it raised)."""
    out = []
    for i, process in enumerate(getattr(collector, "procs", None) or []):
        try:
            code = process.exitcode
        except ValueError:  # "process object is closed"
            continue
        if code is not None:
            out.append(f"worker {i} (pid {process.pid}) {how_it_ended(code)}")
    return out


def collection_errors(cfg: PPOConfig) -> tuple[type[Exception], ...]:
    """What a collection raises when it lost a worker: torchrl's faulty-process check (a RuntimeError) and, on
    Ray, a remote collector that died (RayActorError)."""
    if cfg.collector.backend == "ray":
        from ray.exceptions import RayActorError  # an optional dependency, there with the ray backend

        return RuntimeError, RayActorError
    return (RuntimeError,)


def dead_remote_collectors(collector) -> list[str]:
    """The Ray remote collectors that no longer answer ("Ray remote collector 1"); empty for a local collector."""
    remote = getattr(collector, "remote_collectors", None)
    if not remote:
        return []
    import ray  # only a RayCollector has remote collectors
    from ray.exceptions import GetTimeoutError, RayActorError

    out = []
    for i, actor in enumerate(remote):
        try:
            ray.get(actor.__ray_call__.remote(lambda self: None), timeout=PING_S)
        except (RayActorError, GetTimeoutError):
            out.append(f"Ray remote collector {i}")
    return out


def lost_worker(error: Exception, collector) -> str | None:
    """The lost worker a collection_errors error stands for, or None for an error that is not about one: torchrl's
    faulty-process check names a local worker; on Ray, the error depends on where the dead collector was met (a
    RayActorError, or gloo's "Connection closed by peer" in the weight sync, both measured), so the remote
    collectors are asked."""
    if isinstance(error, RuntimeError) and "process failed" in str(error):
        return str(error).split(". ")[0]
    dead = dead_remote_collectors(collector)
    return f"{', '.join(dead)} ({str(error).splitlines()[0][:200]})" if dead else None


class CollectionTimeout(Exception):
    """The collector gathered no batch within ``collector.timeout_s``."""


@contextlib.contextmanager
def deadline(seconds: float) -> Iterator[None]:
    """CollectionTimeout in the block once ``seconds`` have passed (SIGALRM: the main thread only).  torchrl's
    gather loop polls its queue every second, so the block is left then; its own bound (MAX_IDLE_COUNT, read
    from the environment when torchrl is imported) is unlimited by default."""
    def expire(signum, frame):
        raise CollectionTimeout
    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def stop_hung_workers(collector) -> list[str]:
    """The collector's live worker processes with what they are doing ("worker 1 (pid p) stopped"), each then
    killed: one of them stopped answering, and torchrl's shutdown would wait for it."""
    out = []
    for i, process in enumerate(getattr(collector, "procs", None) or []):
        if process.is_alive():
            out.append(f"worker {i} (pid {process.pid}) {process_state(process.pid) or 'alive'}")
            process.kill()
            process.join(10)
    return out


# [s] more for a new collector's first batch with actor.compile: each worker compiles the planning there (measured
# 140 s cold on two cores, more while they are shared; seconds from inductor's disk cache when it holds the graph)
COMPILE_ALLOWANCE_S = 600.0


class WorkersLost(Exception):
    """A worker died or hung more often than ``collector.restarts`` allow; the message says which and how."""


class Collection:
    """The collector and its stream of batches, with the faults of its workers handled.

    A worker that died, or a batch not gathered within ``collector.timeout_s`` (a worker stopped answering), is
    said on stderr and answered by a new collector built with the collection actor's current weights, which
    collects the iteration again from its seeds: with ``collector.reset_every_iteration`` the batch, and so the
    run, is the one an uninterrupted run gets (the episodes in flight are dropped).  After ``collector.restarts``
    new collectors in a run, the next fault raises WorkersLost.
    """

    def __init__(self, cfg: PPOConfig, actor):
        self.cfg, self.actor, self.restarts = cfg, actor, 0
        self._start()

    def _start(self) -> None:
        self.first_batch = True
        self.collector = make_collector(self.cfg, self.actor)
        self.collector.update_policy_weights_()  # RayCollector sets up its weight sync on the first call
        self.stream = iter(self.collector)

    def next_batch(self, iteration: int):
        """The iteration's batch, its collection re-seeded from ``seed + iteration`` (a resumed run repeats)."""
        while True:
            torch.manual_seed(self.cfg.seed + iteration)
            batch, fault = self._collect(iteration)
            if fault is None:
                return batch
            self._restart(fault, iteration)

    def _collect(self, iteration: int) -> tuple[TensorDictBase | None, str | None]:
        """The batch, or what went wrong with the workers."""
        lost = dead_workers(self.collector)  # one that died since the last batch, e.g. during the update
        if lost:
            return None, f"the collector lost {', '.join(lost)}"
        compiling = self.first_batch and self.cfg.actor.compile
        timeout_s = self.cfg.collector.timeout_s + (COMPILE_ALLOWANCE_S if compiling else 0.0)
        try:
            with deadline(timeout_s):
                if self.cfg.collector.reset_every_iteration:
                    restart_episodes(self.collector, self.cfg.seed + 1000 * iteration)
                batch = next(self.stream)
                self.first_batch = False
                return batch, None
        except collection_errors(self.cfg) as error:
            lost = lost_worker(error, self.collector)
            if lost is None:
                raise
            return None, f"the collector lost {lost}"
        except CollectionTimeout:
            states = ", ".join(stop_hung_workers(self.collector)) or "no worker process"
            limit = f"collector.timeout_s={self.cfg.collector.timeout_s:g} s" + (
                f" + COMPILE_ALLOWANCE_S={COMPILE_ALLOWANCE_S:g} s (a new collector's first batch with actor.compile)"
                if compiling else "")
            return None, (f"the collector gathered no batch within {limit}, so a worker stopped answering ({states}; "
                          f"all killed)")

    def sync(self, trained, iteration: int) -> None:
        """After an update: the weights of ``trained`` (the learner's actor) into the collection actor and on to
        the workers; a worker lost on the way gets a new collector, which starts with those weights."""
        try:
            sync_collection_actor(self.actor, trained, self.collector)
        except collection_errors(self.cfg) as error:
            lost = lost_worker(error, self.collector)
            if lost is None:
                raise
            self._restart(f"the collector lost {lost}", iteration,
                          then="a new collector with the updated weights collects the next one")

    def _restart(self, fault: str, iteration: int, then: str = "a new collector collects it again from its seeds"
                 ) -> None:
        if self.restarts == self.cfg.collector.restarts:
            raise WorkersLost(f"{fault} in iteration {iteration + 1}, after {self.restarts} new collectors "
                              f"(collector.restarts={self.cfg.collector.restarts})")
        self.restarts += 1
        tqdm.write(f"{fault} in iteration {iteration + 1}; {then} (restart {self.restarts} of "
                   f"{self.cfg.collector.restarts})", file=sys.stderr)
        stop_hung_workers(self.collector)
        with contextlib.suppress(Exception):  # a broken collector may fail its own shutdown; its workers are gone
            self.collector.shutdown()
        self._start()

    def shutdown(self) -> None:
        self.collector.shutdown()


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


# ------------------------------------------------------------------ policy
def load_anchors_file(path: str | Path) -> torch.Tensor:
    """The run's ``anchors`` file (``rl_veteranad.anchors.read_anchors``: an anchors record, a checkpoint or a
    bare tensor); one it cannot use is a CheckpointError, which the PPO command reports like a bad --init."""
    try:
        return read_anchors(path)
    except AnchorsError as error:
        raise CheckpointError(f"{error} (anchors=null takes the --init checkpoint's)") from error


def make_policy_from_init(cfg: PPOConfig, init: str | Path):
    """The planner from the --init checkpoint (kind "pretrain" or "ppo"), refused if its planner, model config or
    anchors differ from the run's (``model``, ``anchors``); returns (model, actor, critic)."""
    checkpoint = load_checkpoint(init)
    if checkpoint["kind"] not in ("pretrain", "ppo"):
        raise CheckpointError(f"--init {init} is a '{checkpoint['kind']}' checkpoint; expected a pretrain or ppo one")
    anchors = checkpoint["anchors"] if cfg.anchors is None else load_anchors_file(cfg.anchors)
    model = build_planner(cfg.model, anchors)
    check_planner_matches(checkpoint, model, f"--init {init}")
    model.load_state_dict(checkpoint["model_state"])
    actor, critic = make_actor_critic(model, cfg)
    if checkpoint["kind"] == "ppo":  # a fine-tuned policy: its refinement head, log_std and value head too
        load_policy_state(actor, critic, checkpoint, f"--init {init}")
    return model, actor, critic


def make_policy_from_scratch(cfg: PPOConfig):
    """A randomly initialized planner of the ``model`` config (VeteranAD, or AgentsMLP for model=agents_mlp; no
    imitation) on the ``anchors`` file: PPO from scratch; returns (model, actor, critic).  The anchors are the only
    thing it takes from the demonstrations."""
    if cfg.anchors is None:
        raise CheckpointError("--init scratch needs the anchors to plan around: pass anchors=data/demos/anchors.pt "
                              "(K-means over the demonstrations, written by rl_veteranad.pretrain)")
    model = build_planner(cfg.model, load_anchors_file(cfg.anchors))
    actor, critic = make_actor_critic(model, cfg)
    return model, actor, critic


def make_policy_for_resume(cfg: PPOConfig, checkpoint: dict, where: str):
    """The planner, actor and critic of a ppo checkpoint (last.pt), refused if the run's model or anchors differ."""
    if "best_val" not in checkpoint:
        raise CheckpointError(f"{where} predates eval.best_by (it keeps only the best val PDMS, not its at-fault "
                              "rate), so --resume cannot go on ranking best.pt; start the run again from its --init")
    model = planner_from_checkpoint(checkpoint)
    actor, critic = make_actor_critic(model, cfg)
    load_policy_state(actor, critic, checkpoint)
    anchors = checkpoint["anchors"] if cfg.anchors is None else load_anchors_file(cfg.anchors)
    check_planner_matches(checkpoint, build_planner(cfg.model, anchors), where)
    return model, actor, critic


def reference_state(init: str, model: nn.Module, actor, critic) -> dict:
    """What the frozen reference policy is made of, kept in every checkpoint so a resumed run has it too.
    The weights are copies: ``state_dict()`` shares storage with the parameters the updates move in place."""
    return {"init": str(init), "model_state": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
            **policy_state(actor, critic)}


def make_frozen_policy(actor, reference: dict):
    """The frozen reference policy: a deep copy of the actor (its own planner) holding ``reference``'s weights,
    no gradients."""
    frozen = copy.deepcopy(actor)
    for p in frozen.parameters():
        p.requires_grad_(False)
    params = actor_params(frozen)
    params.model.load_state_dict(reference["model_state"])
    params.load_state_dict(reference["actor_state"], strict=False)
    return frozen.eval()


def collection_actor(actor, device: torch.device):
    """The actor the collectors and the val episodes run, on CPU as their envs: the learner's own when it learns on
    CPU (the worker processes share its parameters), else a CPU copy that ``sync_collection_actor`` refreshes."""
    return actor if device.type == "cpu" else copy.deepcopy(actor).cpu()


def sync_collection_actor(collection, actor, collector) -> None:
    """After an update: the learner's weights into the collection actor (when it is a copy), then the collector's
    own sync to its workers."""
    # the params, since a storing_actor wraps those of the actor it was made of
    collecting, trained = actor_params(collection), actor_params(actor)
    if collecting is not trained:
        collecting.load_state_dict(trained.state_dict())
    collector.update_policy_weights_()


def stored_inputs(cfg: PPOConfig, model: nn.Module) -> str | None:
    """What the learner reads in place of the observations: the frozen planner's outputs (PLAN_KEY) with
    ``optim.train: heads``; with ``optim.cache_perception`` and a planner that perceives (VeteranAD), the scenes
    its frozen perception saw (SCENE_KEY), so that it perceives once per frame and batch instead of once per pass;
    else None (the observations themselves)."""
    if cfg.optim.train == "heads":
        return PLAN_KEY
    return SCENE_KEY if cfg.optim.cache_perception and hasattr(model, "perceive") else None


def learner_actor(cfg: PPOConfig, actor):
    """The actor the loss and the frozen policy's targets run: the same policy on the ``stored_inputs``."""
    key = stored_inputs(cfg, actor_params(actor).model)
    return actor if key is None else stored_input_actor(actor, key)


def collected_inputs(cfg: PPOConfig, model: nn.Module) -> str | None:
    """The ``stored_inputs`` the collectors send with each frame: the planner's outputs always (7 KB a frame),
    the scenes with ``collector.scenes`` (640 KB); None: the learner computes what it reads (``add_scenes``)."""
    key = stored_inputs(cfg, model)
    return key if key == PLAN_KEY or key == SCENE_KEY and cfg.collector.scenes else None


def collector_policy(cfg: PPOConfig, actor):
    """The actor the collectors run: the collection actor, writing the ``collected_inputs`` beside its action."""
    key = collected_inputs(cfg, actor_params(actor).model)
    return actor if key is None else storing_actor(actor, key)


def freeze(cfg: PPOConfig, model: nn.Module) -> None:
    """No gradients for the whole planner with ``optim.train: heads``, else for the named parts of VeteranAD
    (``optim.frozen``); a planner without them (AgentsMLP, which has no image encoder) trains whole."""
    parts = [model] if cfg.optim.train == "heads" else [getattr(model, name, None) for name in cfg.optim.frozen]
    for part in parts:
        if isinstance(part, nn.Module):
            for p in part.parameters():
                p.requires_grad_(False)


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


# ------------------------------------------------------------------ optimizer
def epochs_at(cfg: PPOConfig, iteration: int) -> int:
    """Passes over the batch at ``iteration``: the critic warm-up's (value loss alone, cheap) or PPO's."""
    ocfg = cfg.optim
    return ocfg.critic_warmup_epochs if iteration < ocfg.critic_warmup_iterations else ocfg.epochs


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


# ------------------------------------------------------------------ checkpoints
BEST_KEYS = ("pdms", "at_fault_collision_rate")  # of the overall val scores, what ranks a val (val_rank)


def best_scores(scores: dict | None) -> dict | None:
    """What a checkpoint keeps of the val best.pt holds."""
    return None if scores is None else {k: scores[k] for k in BEST_KEYS}


def val_rank(scores: dict | None, best_by: str) -> tuple[float, ...]:
    """Where a val evaluation's overall ``scores`` stand in the order ``eval.best_by`` (larger is better; None,
    nothing validated yet, stands below all): ``pdms`` by val PDMS; ``at_fault_then_pdms`` by fewer at-fault
    collisions first, then PDMS, because per-step PDMS barely charges a collision: the episode ends there."""
    length = 1 if best_by == "pdms" else 2
    if scores is None or scores["pdms"] is None:
        return (float("-inf"),) * length
    return (scores["pdms"],) if best_by == "pdms" else (-scores["at_fault_collision_rate"], scores["pdms"])


def ppo_checkpoint(cfg: PPOConfig, model, actor, critic, optimizer, scheduler, reference: dict, iteration: int,
                   frames: int, best: dict | None, val: dict | None = None) -> dict:
    """Everything ``--resume`` needs, and the policy for ``envs.evaluate --checkpoint``; ``best``: what best.pt
    holds of its val (``best_scores``; None before the first val)."""
    return {"kind": "ppo", "planner": model.planner, "model_config": model.config,
            "model_state": {k: v.cpu() for k, v in model.state_dict().items()},
            "anchors": model.anchors.cpu().clone(), **policy_state(actor, critic),
            "optimizer_state": optimizer.state_dict(), "scheduler_state": scheduler.state_dict(),
            "iteration": iteration, "frames": frames, "best_val": best, "reference": reference,
            "config": as_plain_data(cfg), **({"val_metrics": val} if val is not None else {})}


# ------------------------------------------------------------------ evaluation
def val_perception_frames(cfg: PPOConfig, run_path: Path, model: nn.Module):
    """The stored expert drives of the first ``eval.perception_episodes`` val seeds per scenario, with their
    labels, made once into ``<run_path>/val_frames``; None when off or for a planner that perceives nothing."""
    if cfg.eval.perception_episodes == 0 or not hasattr(model, "perceive"):
        return None
    try:
        frames, _, _ = open_loop_test_set(run_path / "val_frames", eval_env_overrides(cfg), cfg.scenarios,
                                          cfg.eval.perception_episodes, split="val")
    except DatasetError as error:  # e.g. episodes too short to hold a frame with its logged 4 s future
        raise ConfigError(f"the val frames the perception is measured on: {error}; lengthen the episodes "
                          f"(eval.env.duration) or set eval.perception_episodes=0") from error
    return frames


VAL_PERCEPTION_BAND = "0-40m"  # the band docs/experiments.md reports the perception in
VAL_PERCEPTION_KEYS = ("iou_vehicle", "iou_drivable", "iou_lane_marking", "detection_precision",
                       "detection_recall", "box_position_error", "depth_abs_rel")


def evaluate_perception(model: nn.Module, frames) -> dict[str, float]:
    """VeteranAD's perception metrics (rl_veteranad.open_loop_metrics) on the val frames, within 40 m of the ego
    and where a camera sees."""
    band = perception_metrics(model, frames)[VAL_PERCEPTION_BAND]
    return {k: band[k] for k in VAL_PERCEPTION_KEYS if k in band}


def _val_policy(actor, spec: str) -> ActorPolicy:
    """The val episodes plan eagerly (a copy of the actor, so the collection's stays as it is): their worker
    processes are new at every val, and each would compile the planning again (actor.compile: minutes cold) for a
    dozen episodes, inside the pool's worker timeout."""
    eager = copy.deepcopy(actor)
    actor_params(eager).compiled = False
    return ActorPolicy(eager)


def evaluate_closed_loop(cfg: PPOConfig, actor) -> dict:
    """Per-scenario and overall closed-loop metrics (envs.metrics) of the deterministic actor on val seeds, the
    episodes in ``eval.workers`` processes (each is sent the actor: its weights as they are now)."""
    overrides = eval_env_overrides(cfg)
    configs = resolve_env_configs(cfg.scenarios, overrides)  # the seed splits
    tasks = [EpisodeTask("ppo", scenario, seed) for scenario, config in configs.items()
             for seed in scenario_seeds(config, "val", cfg.eval.episodes)]
    records = run_episodes(tasks, overrides, functools.partial(_val_policy, actor), cfg.eval.workers)
    out = {scenario: aggregate([r for r in records if r.scenario == scenario]) for scenario in configs}
    out["overall"] = aggregate(records)
    out["overall"]["pdms"] = mean_step_score(records, "pdms")
    return out
