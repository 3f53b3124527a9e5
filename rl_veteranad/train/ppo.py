"""veteranad ppo: PPO fine-tuning of the pretrained VeteranAD planner in closed loop (docs/design.md 7).

    python -m rl_veteranad.train.ppo --init runs/pretrain/best.pt                 # configs/ppo.yaml, writes runs/ppo/
    python -m rl_veteranad.train.ppo --init runs/pretrain/best.pt iterations=3 collector.frames_per_batch=256
    python -m rl_veteranad.train.ppo --resume                                     # continue runs/ppo/last.pt
    python -m rl_veteranad.train.ppo --init scratch anchors=data/demos/anchors.pt regularization.kind=none \
        run_dir=runs/ppo_scratch                                            # no imitation: random VeteranAD
    python -m rl_veteranad.train.ppo --init scratch model=agents_mlp anchors=data/demos/anchors.pt \
        regularization.kind=none env.cameras=null run_dir=runs/ppo_mlp     # baseline: MLP on privileged agents

``model=agents_mlp`` (configs/model/agents_mlp.yaml) swaps the planner for AgentsMLP (rl_veteranad/model/agents_mlp.py)
under the same actor distribution, critic and loop; it reads ``agents`` and ``ego_status`` only, so
``env.cameras=null`` (the ``env`` section takes any env-config key, checked against the env's config at start-up)
skips rendering.  The checkpoints record the planner
(``planner``), and ``python -m rl_veteranad.eval.evaluate --checkpoint runs/ppo_mlp/best.pt`` drives it in any env.

``main`` reads as the loop: build (the policy in its roles, its frozen reference, the loss, the optimizer, the
collection), then each iteration validate (when due) and checkpoint, collect, add the advantages, update, log.
Its parts, each built from the typed config (rl_veteranad/train/config.py, checked whole before any work):
ppo_policy.py (the policy from --init, scratch or last.pt, and its roles: the trained actor, the learner's actor
on the stored inputs, the frozen reference, the collection actor), ppo_collectors.py (the training envs, the
collector, the seeding rule), ppo_faults.py (the collection with dead or hung workers handled), ppo_objective.py
(ClipPPOLoss, GAE, the regularization, the expert guidance, the aux losses), ppo_optimizer.py (the parameter
groups, Adam and its schedule), ppo_dagger.py (DAgger's aggregate of labelled states and the fit on it) and
ppo_val.py (the val and its ranking).

A torchrl collector over the scenario mix samples the packed-action actor; GAE (bootstrapping through
("next", "terminated") only, so a truncated episode keeps its V(next)) gives advantages and value targets;
ClipPPOLoss with normalized advantages runs minibatch epochs with gradient clipping and a linearly decaying
learning rate, plus a KL (or BC) term toward a frozen copy of the initial actor, plus (``aux.coef`` > 0) the
imitation's perception losses on the labels the training envs gave with each frame, plus (``guidance.coef`` > 0,
decaying) the imitation loss toward PDM-Closed's plan from each visited state (DAgger's labels in the PPO update;
``guidance.ppo=false`` leaves the clipped surrogate out, which makes the loop DAgger; ``guidance.aggregate_frames``
> 0 fits it after each update on every labelled state so far instead, ppo_dagger.py); the first iterations update
only the critic.  What the learner runs is ``optim.train``'s: the planning on the scenes the collectors stored
(``planning``), or the heads alone on the frozen planner's outputs they stored (``heads``: an update of small MLPs,
ppo_policy.stored_inputs).  Every ``eval.every`` iterations the deterministic actor drives the val seeds of each
scenario in ``eval.workers`` processes (envs.metrics: PDMS, at-fault rate, DS), and VeteranAD's perception is
measured on stored expert drives of val seeds (BEV IoU, detection, depth), also once before the first update;
``last.pt`` and ``best.pt`` (by ``eval.best_by``: the fewest at-fault collisions on val, then the highest PDMS; the
initial policy is the first candidate, so a run that never beats it on val keeps it) are written atomically.
Ctrl-C (or SIGTERM) finishes the current iteration's update, saves ``last.pt`` and exits with 130 (143); a
collector worker that dies or hangs gets a new collector, up to ``collector.restarts`` times, after which the run
ends with one message naming it, ``last.pt`` holding the last finished iteration (exit 75); too many non-finite
optimizer steps in a row end it with exit 65.  ``--resume`` continues from ``last.pt`` with the same optimizer
state, schedule and iteration.  Torch is seeded from ``seed`` at the start and every iteration's collection from
``seed + iteration`` (ppo_collectors.reseed), so a resumed run repeats an uninterrupted one.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import torch
from torch import nn
from torchrl.objectives.value import GAE
from tqdm import tqdm

from policies.veteranad_actor.actor import actor_params
from policies.veteranad_actor.critic import add_next_scene_features, critic_reads_scene_feature
from policies.veteranad_actor.keys import SCENE_KEY
from policies.veteranad_actor.stored_inputs import add_scenes
from rl_veteranad.common.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from rl_veteranad.common.cli import (
    NON_FINITE,
    NonFiniteSteps,
    RunDirectory,
    StopRequest,
    config_parser,
    exits_on_failed_write,
    parse_config,
    resolve_device,
)
from rl_veteranad.common.config import ConfigError
from rl_veteranad.common.files import replacing, write_atomic
from rl_veteranad.train.config import PPOConfig
from rl_veteranad.train.ppo_collectors import (
    EXPERT_PLAN_KEY,
    EXPERT_PLAN_VALID_KEY,
    check_env_overrides,
    check_ray_installed,
    reseed,
)
from rl_veteranad.train.ppo_dagger import AGGREGATE_DIR, LabelledStates, fit_heads
from rl_veteranad.train.ppo_faults import Collection, WorkersLost
from rl_veteranad.train.ppo_objective import (
    RegularizedClipPPOLoss,
    add_frozen_targets,
    batch_statistics,
    expert_guidance,
    guidance_weight,
    make_loss,
    perception_aux_losses,
    regularization,
)
from rl_veteranad.train.ppo_optimizer import epochs_at, make_optimizer, parameter_groups, warming_up_the_critic
from rl_veteranad.train.ppo_policy import (
    Actors,
    check_aux,
    check_stored_scenes,
    freeze,
    make_actors,
    make_policy_for_resume,
    make_policy_from_init,
    make_policy_from_scratch,
    ppo_checkpoint,
    reference_state,
)
from rl_veteranad.train.ppo_val import (
    best_scores,
    evaluate_closed_loop,
    evaluate_perception,
    val_perception_frames,
    val_rank,
)

WORKER_LOST = 75  # EX_TEMPFAIL: workers died or hung more often than collector.restarts; last.pt holds the last
#                   finished iteration
EVAL_KEYS = ("pdms", "at_fault_collision_rate", "ds", "rc", "nc", "dac", "ep", "ttc", "comfort")
UPDATE_KEYS = ("loss_objective", "loss_critic", "loss_entropy", "entropy", "kl_approx", "clip_fraction")
# what a --resume may set otherwise than the run started with: how long it runs and how the machine runs it, not the
# recipe (the rest of the config must equal the run's config.yaml)
RESUME_MAY_CHANGE = ("iterations", "threads", "device", "collector.timeout_s", "collector.restarts", "collector.ray",
                     "eval.workers")
HISTORY = "history.json"  # beside last.pt: every iteration's train statistics and every val


# ------------------------------------------------------------------ what the loop holds
@dataclasses.dataclass
class Learner:
    """What the update trains and with what, built once (``build_learner``): the planner and the critic, the policy
    in its roles (ppo_policy.Actors), the weights of the frozen reference (``reference_state``: every checkpoint
    keeps them), the loss and GAE, the optimizer over the parameter groups, and the count of non-finite steps."""

    model: nn.Module
    critic: nn.Module
    actors: Actors
    reference_weights: dict
    loss: RegularizedClipPPOLoss
    gae: GAE
    groups: dict[str, list[nn.Parameter]]
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    non_finite: NonFiniteSteps

    def checkpoint(self, cfg: PPOConfig, state: LoopState, val: dict | None) -> dict:
        return ppo_checkpoint(cfg, self.model, self.actors.trained, self.critic, self.optimizer, self.scheduler,
                              self.reference_weights, state.iteration, state.frames, state.best, val)


@dataclasses.dataclass
class LoopState:
    """Where the run stands: the iterations and frames done, what best.pt holds of its val (``best_scores``), the
    history (HISTORY), the latest val, and the iteration this process started at."""

    iteration: int = 0
    frames: int = 0
    best: dict | None = None
    history: dict = dataclasses.field(default_factory=lambda: {"train": [], "val": []})
    val: dict = dataclasses.field(default_factory=dict)
    start_iteration: int = 0

    @property
    def trained(self) -> bool:
        """Whether this process has run an iteration's update yet."""
        return self.iteration > self.start_iteration


@dataclasses.dataclass
class Stopwatch:
    """An iteration's marks (time.perf_counter): its start, its batch collected, its update started."""

    started: float = dataclasses.field(default_factory=time.perf_counter)
    collected: float = 0.0
    updating: float = 0.0

    def mark(self, name: str) -> None:
        setattr(self, name, time.perf_counter())

    def rates(self, frames: int) -> dict[str, float]:
        now = time.perf_counter()
        collect_s = self.collected - self.started
        return {"collect_fps": frames / collect_s, "fps": frames / (now - self.started),
                "update_s": now - self.updating, "prepare_s": self.updating - self.started - collect_s}


class NonFiniteStop(Exception):
    """``optim.max_non_finite_steps`` optimizer steps in a row had a non-finite loss term or gradient norm."""

    def __init__(self, in_row: int, names: list[str]):
        super().__init__(in_row, names)
        self.in_row, self.names = in_row, names


# ------------------------------------------------------------------ the command
def build_parser() -> argparse.ArgumentParser:
    parser = config_parser("veteranad ppo", __doc__.split("\n")[0], "ppo.yaml", PPOConfig,
                           "iterations=3 collector.workers=2 regularization.kind=bc loss.clip_epsilon=0.1")
    parser.add_argument("--init", help="the checkpoint to fine-tune (kind pretrain or ppo), e.g. runs/pretrain/best.pt; "
                        "or 'scratch' for a randomly initialized planner (model=...) on the anchors=... file")
    return parser


@exits_on_failed_write
def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, cfg = parse_config(parser, argv, PPOConfig)
    check_arguments(parser, args, cfg)
    run = RunDirectory(cfg.run_dir, args.resume, parser, cfg, RESUME_MAY_CHANGE)
    device = resolve_device(cfg.device, "device", parser)
    torch.set_num_threads(cfg.threads)
    reseed(cfg.seed)

    # build: the policy, its frozen reference, the loss and the optimizer; then the collection
    try:
        model, actor, critic, reference_weights, resumed = build_policy(cfg, args, run)
    except (CheckpointError, ConfigError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    learner = build_learner(cfg, model, actor, critic, reference_weights, device)
    if resumed is not None:
        resume_optimizer(learner, resumed, run)
    collection = Collection(cfg, learner.actors.collector_policy)
    run.start(cfg, "rl_veteranad.train.ppo", argv, init=reference_weights["init"])
    state = loop_state(run, resumed)
    try:
        aggregate = (LabelledStates.open(run.path / AGGREGATE_DIR, cfg.guidance.aggregate_frames, state.iteration)
                     if cfg.guidance.aggregate_frames > 0 else None)
        perception_frames = val_perception_frames(cfg, run.path, model)
    except (CheckpointError, ConfigError) as error:
        collection.shutdown()
        print(f"error: {error}", file=sys.stderr)
        return 2

    # the loop
    bar = tqdm(total=cfg.iterations, initial=state.iteration, desc="ppo", unit="it")
    try:
        with StopRequest() as stop:
            while True:
                if validation_due(cfg, state):
                    validate(cfg, run, learner, state, perception_frames)
                if state.trained:
                    save_last(cfg, run, learner, state)
                    if stop.requested and state.iteration < cfg.iterations:
                        print(f"saved {run.last} at iteration {state.iteration}; continue with --resume")
                        return stop.exit_code
                if state.iteration == cfg.iterations:
                    break
                watch = Stopwatch()
                batch = collection.next_batch(state.iteration).to(device)  # seeded by ppo_collectors.reseed
                watch.mark("collected")
                critic_only = warming_up_the_critic(cfg, state.iteration)
                add_advantages(cfg, learner, batch, critic_only)
                stats = batch_statistics(batch)
                watch.mark("updating")
                stats |= update(cfg, learner, batch, state.iteration, critic_only)
                if aggregate is not None:  # DAgger: the heads fitted toward the expert on every state so far
                    aggregate.add(state.iteration, batch)
                    stats |= fit_heads(cfg, learner.actors.learner, learner.groups["actor"], aggregate,
                                       state.iteration, device)
                publish_weights(learner.actors, collection, state.iteration)
                log_iteration(cfg, run, state, bar, batch.numel(), stats | {"collector_restarts": collection.restarts},
                              watch)
    except WorkersLost as lost:  # more faults than collector.restarts
        return report_lost_workers(lost, run, state, args.overrides)
    except NonFiniteStop as stopped:
        return report_non_finite_steps(stopped, run, state)
    finally:
        bar.close()
        collection.shutdown()
    finish(run, state)
    return 0


# ------------------------------------------------------------------ build
def check_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace, cfg: PPOConfig) -> None:
    """What is refused before any work (``parser.error``: exit 2): neither --init nor --resume, --init scratch
    with a regularization toward a pretrained policy it does not have, a bad env override, the ray backend
    without ray."""
    if not args.resume and not args.init:
        parser.error("pass --init <checkpoint> (e.g. runs/pretrain/best.pt), or --resume")
    if args.init == "scratch" and not args.resume and cfg.regularization.kind != "none":
        parser.error("--init scratch has no pretrained policy to regularize toward: pass regularization.kind=none")
    try:
        check_env_overrides(cfg)
        check_ray_installed(cfg)
    except ConfigError as error:
        parser.error(str(error))


def build_policy(cfg: PPOConfig, args: argparse.Namespace, run: RunDirectory):
    """The planner, the actor and the critic (from last.pt with --resume, else from scratch or from --init), what
    the frozen reference is made of (``reference_state``: the initial policy's weights), and the checkpoint
    resumed (None for a new run)."""
    resumed = None
    if args.resume:
        resumed = load_checkpoint(run.last, kind="ppo")
        model, actor, critic = make_policy_for_resume(cfg, resumed, str(run.last))
        reference_weights = resumed["reference"]
    else:
        if args.init == "scratch":
            model, actor, critic = make_policy_from_scratch(cfg)
        else:
            model, actor, critic = make_policy_from_init(cfg, args.init)
        reference_weights = reference_state(args.init, model, actor, critic)
    check_aux(cfg, model)
    check_stored_scenes(cfg, model)
    return model, actor, critic, reference_weights, resumed


def build_learner(cfg: PPOConfig, model: nn.Module, actor, critic, reference_weights: dict,
                  device: torch.device) -> Learner:
    """The policy on ``device`` in its roles with its frozen reference (``make_actors``), the parts the RL
    gradient does not reach frozen (``freeze``), the loss and GAE over the learner's actor, and the optimizer
    over the parameter groups."""
    actor, critic = actor.to(device), critic.to(device)
    freeze(cfg, model)
    actors = make_actors(cfg, actor, reference_weights, device)
    groups = parameter_groups(actors.learner, critic)
    optimizer, scheduler = make_optimizer(cfg, groups)
    loss, gae = make_loss(cfg, actors.learner, critic)
    return Learner(model=model, critic=critic, actors=actors, reference_weights=reference_weights,
                   loss=loss.to(device), gae=gae.to(device), groups=groups, optimizer=optimizer, scheduler=scheduler,
                   non_finite=NonFiniteSteps(cfg.optim.max_non_finite_steps))


def resume_optimizer(learner: Learner, resumed: dict, run: RunDirectory) -> None:
    learner.optimizer.load_state_dict(resumed["optimizer_state"])
    learner.scheduler.load_state_dict(resumed["scheduler_state"])
    print(f"resuming {run.last}: iteration {resumed['iteration']}, {resumed['frames']} frames")


def loop_state(run: RunDirectory, resumed: dict | None) -> LoopState:
    """Where the loop starts: at iteration 0, or where last.pt left it (with --resume), with its history."""
    if resumed is None:
        return LoopState()
    history_path = run.path / HISTORY
    history = json.loads(history_path.read_text()) if history_path.exists() else {"train": [], "val": []}
    return LoopState(iteration=resumed["iteration"], frames=resumed["frames"], best=resumed["best_val"],
                     history=history, start_iteration=resumed["iteration"])


# ------------------------------------------------------------------ validate, checkpoint
def validation_due(cfg: PPOConfig, state: LoopState) -> bool:
    """The initial policy (the first candidate, so best.pt is never worse on val than it), then every eval.every
    iterations and the last."""
    return state.iteration == 0 or state.trained and (state.iteration % cfg.eval.every == 0
                                                      or state.iteration == cfg.iterations)


def validate(cfg: PPOConfig, run: RunDirectory, learner: Learner, state: LoopState, perception_frames) -> None:
    """The deterministic collection actor on the val seeds (and its perception on the val frames), logged and
    kept in the history; best.pt when this val ranks above every earlier one (``eval.best_by``)."""
    collection = learner.actors.collection
    state.val = evaluate_closed_loop(cfg, collection)
    overall = state.val["overall"]
    perception = {} if perception_frames is None else evaluate_perception(actor_params(collection).model,
                                                                           perception_frames)
    run.log({f"val/{s}/{k}": m[k] for s, m in state.val.items() for k in EVAL_KEYS if m[k] is not None}
            | {f"val/perception/{k}": v for k, v in perception.items()}, state.frames)
    state.history["val"].append({"iteration": state.iteration, "frames": state.frames,
                                 **{k: overall[k] for k in EVAL_KEYS},
                                 **({"perception": perception} if perception else {})})
    improved = val_rank(overall, cfg.eval.best_by) > val_rank(state.best, cfg.eval.best_by)
    if improved:
        state.best = best_scores(overall)
        save_checkpoint(run.best, learner.checkpoint(cfg, state, state.val))
    seen = "" if not perception else (f", vehicle IoU {perception['iou_vehicle']:.2f}, detection "
                                      f"recall {perception['detection_recall']:.2f} (0-40 m)")
    tqdm.write(f"iteration {state.iteration}: val closed-loop PDMS {overall['pdms']:.3f}, DS {overall['ds']:.3f}, "
               f"at-fault {overall['at_fault_collision_rate']:.0%}{seen}{' (best)' if improved else ''}")


def save_last(cfg: PPOConfig, run: RunDirectory, learner: Learner, state: LoopState) -> None:
    """last.pt, with the latest val (None before this run's first one), and the history beside it."""
    save_checkpoint(run.last, learner.checkpoint(cfg, state, state.val or None))
    write_atomic(run.path / HISTORY, json.dumps(state.history, indent=1))


# ------------------------------------------------------------------ advantages
@torch.no_grad()
def add_advantages(cfg: PPOConfig, learner: Learner, batch, critic_only: bool) -> None:
    """Once per batch: the advantages and value targets (GAE, after the next states' scene features where the
    critic reads them), and, for an update of the actor, what the learner reads that the collectors did not send
    (the scenes, perceived once per frame) and the frozen reference's targets (kl: its log-probs of the stored
    actions; bc: its plans)."""
    actors = learner.actors
    if critic_reads_scene_feature(learner.critic):
        add_next_scene_features(batch, actors.trained)
    learner.gae(batch)
    if not critic_only:
        if actors.learner_perceives:
            add_scenes(batch, actors.trained)  # the frozen perception, once per frame
        add_frozen_targets(cfg.regularization.kind, actors.reference, batch)


# ------------------------------------------------------------------ update
def update(cfg: PPOConfig, learner: Learner, batch, iteration: int, critic_only: bool) -> dict[str, float]:
    """Epochs x minibatches of the objective (the critic warm-up's: the value loss alone), an optimizer step each;
    returns the mean of every logged term over the steps that landed, the learning rate, and the steps skipped
    as non-finite."""
    # the critic warm-up reads no scene: its minibatches leave the collected ones out (640 KB a frame)
    flat = batch.reshape(-1).exclude(SCENE_KEY) if critic_only else batch.reshape(-1)
    size = min(cfg.optim.minibatch_size, flat.numel())
    guide = guidance_weight(cfg.guidance, iteration, cfg.iterations)
    sums: dict[str, float] = {}
    landed = skipped = 0
    for _ in range(epochs_at(cfg, iteration)):
        order = torch.randperm(flat.numel())
        for start in range(0, flat.numel() - size + 1, size):
            minibatch = flat[order[start:start + size]]  # indexing by a tensor copies
            total, terms = critic_objective(cfg, learner, minibatch) if critic_only else objective(
                cfg, learner, minibatch, guide)
            if not optimizer_step(cfg, learner, total, terms):
                skipped += 1
                continue
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + float(torch.as_tensor(v).detach())
            landed += 1
    return {k: v / max(landed, 1) for k, v in sums.items()} | {"lr": learner.scheduler.get_last_lr()[0],
                                                                "skipped_steps": skipped}


def objective(cfg: PPOConfig, learner: Learner, minibatch, guide: float) -> tuple[torch.Tensor, dict]:
    """The minibatch's loss, term by term, and what the log keeps of each term:

        loss_critic + loss_objective (the clipped surrogate) + loss_entropy     ClipPPOLoss; guidance.ppo=false
                                                                                 keeps the critic's alone
        + guide x expert guidance                      guidance.coef > 0, decaying (guidance_weight), unless
                                                       DAgger's aggregate fits it apart (ppo_dagger)
        + regularization.coef x regularization         toward the frozen reference: kl or bc
        + aux.coef x perception aux losses             aux.coef > 0, on the first aux.frames of the minibatch
    """
    ppo = learner.loss(minibatch)  # keeps the distribution and log-probs that the terms after it read
    total = ppo["loss_critic"] + (ppo["loss_objective"] + ppo["loss_entropy"] if cfg.guidance.ppo else 0.0)
    guidance, reg, aux = {}, torch.zeros(()), {}
    if guide > 0 and cfg.guidance.aggregate_frames == 0:  # toward the expert's plans from the batch's own states
        guidance = expert_guidance(learner.loss.last_dist, minibatch[EXPERT_PLAN_KEY],
                                   minibatch[EXPERT_PLAN_VALID_KEY], cfg.guidance)
        total = total + guide * guidance["total"]
    if cfg.regularization.kind != "none" and cfg.regularization.coef > 0:
        reg = regularization(cfg.regularization.kind, learner.loss, minibatch)
        total = total + cfg.regularization.coef * reg
    if cfg.aux.coef > 0:  # the perception learns from the labels of the same frames
        aux = perception_aux_losses(learner.model, minibatch[:cfg.aux.frames])
        total = total + cfg.aux.coef * aux["total"]
    return total, ({k: ppo[k] for k in UPDATE_KEYS if k in ppo} | {f"aux_{k}": v.detach() for k, v in aux.items()}
                   | {f"guidance_{k}": v.detach() for k, v in guidance.items()}
                   | {f"reg_{cfg.regularization.kind}": reg.detach()})


def critic_objective(cfg: PPOConfig, learner: Learner, minibatch) -> tuple[torch.Tensor, dict]:
    """The critic warm-up's loss: the value loss alone, without running the actor."""
    total = learner.loss.loss_critic(minibatch)[0].mean()
    return total, {"loss_critic": total.detach(), "kl_approx": 0.0, "clip_fraction": 0.0,
                   f"reg_{cfg.regularization.kind}": torch.zeros(())}


def optimizer_step(cfg: PPOConfig, learner: Learner, total: torch.Tensor, terms: dict) -> bool:
    """One optimizer step on ``total``, the gradient of each parameter group clipped apart (``optim.max_grad_norm``;
    the norms join ``terms``).  A step with a non-finite term or norm would write NaN / inf into the weights: it
    is skipped, the schedule goes on, and after ``optim.max_non_finite_steps`` in a row the run stops
    (NonFiniteStop).  Returns whether the step landed."""
    learner.optimizer.zero_grad(set_to_none=True)
    total.backward()
    terms |= {f"{name}_grad_norm": torch.nn.utils.clip_grad_norm_(params, cfg.optim.max_grad_norm)
              for name, params in learner.groups.items()}
    bad = learner.non_finite.check(terms)
    if bad:
        learner.optimizer.zero_grad(set_to_none=True)
        learner.scheduler.step()
        if learner.non_finite.exhausted:
            raise NonFiniteStop(learner.non_finite.in_row, bad)
        return False
    learner.optimizer.step()
    learner.scheduler.step()
    return True


def publish_weights(actors: Actors, collection: Collection, iteration: int) -> None:
    """After the update: the trained weights to what collects the next batch, into the collection actor where it
    is a copy (``Actors.sync_collection``), then by the collector to its workers (``Collection.sync``)."""
    actors.sync_collection()
    collection.sync(iteration)


# ------------------------------------------------------------------ log, stop, finish
def log_iteration(cfg: PPOConfig, run: RunDirectory, state: LoopState, bar: tqdm, frames: int, stats: dict,
                  watch: Stopwatch) -> None:
    """The iteration done (its ``frames`` counted), its statistics into the logs and the history."""
    guide = guidance_weight(cfg.guidance, state.iteration, cfg.iterations)
    critic_only = warming_up_the_critic(cfg, state.iteration)
    state.iteration, state.frames = state.iteration + 1, state.frames + frames
    stats = stats | {"frames": state.frames, "critic_only": float(critic_only), "guidance_weight": guide,
                     **watch.rates(frames)}
    run.log({f"train/{k}": v for k, v in stats.items()}, state.frames)
    state.history["train"].append({"iteration": state.iteration, **stats})
    bar.update()
    bar.set_postfix(pdms=f"{stats['pdms']:.3f}", kl=f"{stats['kl_approx']:.2g}", fps=f"{stats['fps']:.1f}")


def report_lost_workers(lost: WorkersLost, run: RunDirectory, state: LoopState, overrides: list[str]) -> int:
    saved = (f"{run.last} holds iteration {state.iteration}; continue with: python -m rl_veteranad.train.ppo --resume "
             f"{' '.join(overrides)}".rstrip() if run.last.exists()
             else "no iteration had finished, so nothing was saved: start the run again")
    print(f"error: {lost}; {saved}", file=sys.stderr)
    return WORKER_LOST


def report_non_finite_steps(stopped: NonFiniteStop, run: RunDirectory, state: LoopState) -> int:
    kept = (f"{run.last} keeps the last good state (iteration {state.iteration})" if run.last.exists()
            else "no iteration had finished, so nothing was saved")
    print(f"error: {stopped.in_row} optimizer steps in a row had non-finite {', '.join(stopped.names)} "
          f"(iteration {state.iteration + 1}); the run stops, {kept}", file=sys.stderr)
    return NON_FINITE


def finish(run: RunDirectory, state: LoopState) -> None:
    """The learning curve, and metrics.json with the summary that is also printed."""
    plot_learning_curve(state.history["train"], state.history["val"], run.path / "learning_curve.png")
    summary = {"iterations": state.iteration, "frames": state.frames, "best_val": state.best,
               "final_val": state.val,
               "train_fps": state.history["train"][-1]["fps"] if state.history["train"] else None}
    write_atomic(run.path / "metrics.json", json.dumps(summary, indent=2, default=str))
    print(json.dumps({k: summary[k] for k in ("iterations", "frames", "best_val", "train_fps")}))


def plot_learning_curve(history: list[dict], evals: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(17, 3.5))
    frames = [h["frames"] for h in history]
    axes[0].plot(frames, [h.get("episode_return", float("nan")) for h in history], label="train episode return")
    axes[1].plot(frames, [h["pdms"] for h in history], label="train PDMS / step")
    axes[1].plot(frames, [h["dac"] for h in history], label="train DAC / step")
    axes[2].plot(frames, [h["kl_approx"] for h in history], label="KL (approx, old || new)")
    axes[2].plot(frames, [h["clip_fraction"] for h in history], label="clip fraction")
    axes[2].plot(frames, [h["explained_variance"] for h in history], label="explained variance")
    axes[3].plot([e["frames"] for e in evals], [e["pdms"] for e in evals], "o-", label="val closed-loop PDMS")
    axes[3].plot([e["frames"] for e in evals], [e["ds"] for e in evals], "s-", label="val DS")
    for ax in axes:
        ax.set_xlabel("env steps")
        ax.legend(fontsize=8)
    fig.tight_layout()
    with replacing(path) as temporary:
        fig.savefig(temporary, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
