"""python -m rl_veteranad.ppo: PPO fine-tuning of the pretrained VeteranAD planner in closed loop (docs/design.md 7).

    python -m rl_veteranad.ppo --init runs/pretrain/best.pt                 # configs/ppo.yaml, writes runs/ppo/
    python -m rl_veteranad.ppo --init runs/pretrain/best.pt iterations=3 collector.frames_per_batch=256
    python -m rl_veteranad.ppo --resume                                     # continue runs/ppo/last.pt
    python -m rl_veteranad.ppo --init scratch anchors=data/demos/anchors.pt regularization.kind=none \
        run_dir=runs/ppo_scratch                                            # no imitation: random VeteranAD
    python -m rl_veteranad.ppo --init scratch model=agents_mlp anchors=data/demos/anchors.pt \
        regularization.kind=none env.cameras=null run_dir=runs/ppo_mlp     # baseline: MLP on privileged agents

``model=agents_mlp`` (configs/model/agents_mlp.yaml) swaps the planner for AgentsMLP (rl_veteranad/model/agents_mlp.py)
under the same actor distribution, critic and loop; it reads ``agents`` and ``ego_status`` only, so
``env.cameras=null`` (the ``env`` section takes any env-config key, checked against the env's config at start-up)
skips rendering.  The checkpoints record the planner
(``planner``), and ``python -m envs.evaluate --checkpoint runs/ppo_mlp/best.pt`` drives it in any env.

The loop and the update read top to bottom below, over parts that the ``make_*`` of rl_veteranad/ppo_utils.py and ppo_objective.py build
from the typed config (rl_veteranad/run_configs.py, checked whole before any work): a torchrl collector over the
scenario mix samples the packed-action actor; GAE (bootstrapping through ("next", "terminated") only, so a
truncated episode keeps its V(next)) gives advantages and value targets; ClipPPOLoss with normalized advantages
runs minibatch epochs with gradient clipping and a linearly decaying learning rate, plus a KL (or BC) term
toward a frozen copy of the initial actor, plus (``aux.coef`` > 0) the imitation's perception losses on the
labels the training envs gave with each frame, plus (``guidance.coef`` > 0, decaying) the imitation loss toward
PDM-Closed's plan from each visited state (DAgger's labels in the PPO update; ``guidance.ppo=false`` leaves the
clipped surrogate out, which makes the loop DAgger); the first iterations update only the critic.  What the learner
runs is ``optim.train``'s: the planning on the scenes the collectors stored (``planning``), or the heads alone on
the frozen planner's outputs they stored (``heads``: an update of small MLPs, ppo_utils.stored_inputs).  Every
``eval.every`` iterations the deterministic actor drives the val seeds of each scenario in ``eval.workers`` processes
(envs.metrics: PDMS, at-fault rate, DS), and VeteranAD's perception is measured on stored expert drives of val
seeds (BEV IoU, detection, depth), also once before the first update; ``last.pt`` and ``best.pt`` (by
``eval.best_by``: the fewest at-fault collisions on val, then the highest PDMS; the initial policy is the first
candidate, so a run that never beats it on val keeps it) are written atomically.  Ctrl-C (or
SIGTERM) finishes the current iteration's update, saves ``last.pt`` and exits with 130 (143); a collector worker
that dies ends the run at the next collection with one message naming it, ``last.pt`` holding the last finished
iteration (exit 75).  ``--resume`` continues from ``last.pt`` with the same optimizer state, schedule and
iteration.  Every iteration re-seeds torch and the envs from
``seed + iteration``, so a resumed run repeats an uninterrupted one.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch
from tqdm import tqdm

from policies.veteranad_actor import (
    SCENE_KEY,
    actor_params,
    add_next_scene_features,
    add_scenes,
    critic_reads_scene_feature,
)
from rl_veteranad.cli import (
    NON_FINITE,
    NonFiniteSteps,
    RunDirectory,
    StopRequest,
    config_parser,
    exits_on_failed_write,
    parse_config,
    resolve_device,
)
from rl_veteranad.common.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from rl_veteranad.common.config import ConfigError
from rl_veteranad.common.files import replacing, write_atomic
from rl_veteranad.ppo_objective import (
    add_frozen_targets,
    batch_statistics,
    expert_guidance,
    guidance_weight,
    make_loss,
    perception_aux_losses,
    regularization,
)
from rl_veteranad.ppo_utils import (
    EXPERT_PLAN_KEY,
    Collection,
    WorkersLost,
    best_scores,
    check_aux,
    check_env_overrides,
    check_ray_installed,
    collected_inputs,
    collector_policy,
    collection_actor,
    epochs_at,
    evaluate_closed_loop,
    evaluate_perception,
    freeze,
    learner_actor,
    make_frozen_policy,
    make_optimizer,
    make_policy_for_resume,
    make_policy_from_init,
    make_policy_from_scratch,
    parameter_groups,
    ppo_checkpoint,
    reference_state,
    val_perception_frames,
    val_rank,
)
from rl_veteranad.run_configs import PPOConfig

WORKER_LOST = 75  # EX_TEMPFAIL: workers died or hung more often than collector.restarts; last.pt holds the last
#                   finished iteration
EVAL_KEYS = ("pdms", "at_fault_collision_rate", "ds", "rc", "nc", "dac", "ep", "ttc", "comfort")
UPDATE_KEYS = ("loss_objective", "loss_critic", "loss_entropy", "entropy", "kl_approx", "clip_fraction")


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


def build_parser() -> argparse.ArgumentParser:
    parser = config_parser("python -m rl_veteranad.ppo", __doc__.split("\n")[0], "ppo.yaml", PPOConfig,
                           "iterations=3 collector.workers=2 regularization.kind=bc loss.clip_epsilon=0.1")
    parser.add_argument("--init", help="the checkpoint to fine-tune (kind pretrain or ppo), e.g. runs/pretrain/best.pt; "
                        "or 'scratch' for a randomly initialized planner (model=...) on the anchors=... file")
    return parser


@exits_on_failed_write
def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, cfg = parse_config(parser, argv, PPOConfig)
    if not args.resume and not args.init:
        parser.error("pass --init <checkpoint> (e.g. runs/pretrain/best.pt), or --resume")
    if args.init == "scratch" and not args.resume and cfg.regularization.kind != "none":
        parser.error("--init scratch has no pretrained policy to regularize toward: pass regularization.kind=none")
    try:
        check_env_overrides(cfg)
        check_ray_installed(cfg)
    except ConfigError as error:
        parser.error(str(error))
    run = RunDirectory(cfg.run_dir, args.resume, parser)
    device = resolve_device(cfg.device, "device", parser)
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)

    # ---------------------------------------------------------------- policy, frozen reference, loss, optimizer
    iteration, frames, best, resumed = 0, 0, None, None
    try:
        if args.resume:
            resumed = load_checkpoint(run.last, kind="ppo")
            model, actor, critic = make_policy_for_resume(cfg, resumed, str(run.last))
            reference = resumed["reference"]
        else:
            if args.init == "scratch":
                model, actor, critic = make_policy_from_scratch(cfg)
            else:
                model, actor, critic = make_policy_from_init(cfg, args.init)
            reference = reference_state(args.init, model, actor, critic)
        check_aux(cfg, model)
    except (CheckpointError, ConfigError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    actor, critic = actor.to(device), critic.to(device)
    # the initial policy, which the regularization pulls toward; both read the stored inputs (stored_inputs)
    frozen = learner_actor(cfg, make_frozen_policy(actor, reference))
    freeze(cfg, model)
    learner = learner_actor(cfg, actor)
    groups = parameter_groups(learner, critic)
    optimizer, scheduler = make_optimizer(cfg, groups)
    loss_module, gae = make_loss(cfg, learner, critic)
    loss_module, gae = loss_module.to(device), gae.to(device)
    if resumed is not None:
        optimizer.load_state_dict(resumed["optimizer_state"])
        scheduler.load_state_dict(resumed["scheduler_state"])
        iteration, frames, best = resumed["iteration"], resumed["frames"], resumed["best_val"]
        print(f"resuming {run.last}: iteration {iteration}, {frames} frames")
    collecting = collection_actor(actor, device)
    # what the learner reads, from the collectors' own forward of each frame (collected_inputs) or computed here
    inputs_collected = collected_inputs(cfg, model) is not None
    collection = Collection(cfg, collector_policy(cfg, collecting))

    run.start(cfg, "rl_veteranad.ppo", argv, init=reference["init"])
    history_path = run.path / "history.json"
    history = json.loads(history_path.read_text()) if resumed is not None and history_path.exists() else {
        "train": [], "val": []}
    try:
        perception_frames = val_perception_frames(cfg, run.path, model)
    except ConfigError as error:
        collection.shutdown()
        print(f"error: {error}", file=sys.stderr)
        return 2

    # ---------------------------------------------------------------- the loop
    non_finite = NonFiniteSteps(cfg.optim.max_non_finite_steps)
    val: dict = {}
    start_iteration = iteration
    bar = tqdm(total=cfg.iterations, initial=iteration, desc="ppo", unit="it")
    try:
        with StopRequest() as stop:
            while True:
                # validation: the initial policy (the first candidate, so best.pt is never worse on val than it),
                # then every eval.every iterations and the last; best.pt when a val ranks above every earlier one
                # (eval.best_by)
                trained = iteration > start_iteration
                if iteration == 0 or trained and (iteration % cfg.eval.every == 0 or iteration == cfg.iterations):
                    val = evaluate_closed_loop(cfg, collecting)
                    overall = val["overall"]
                    perception = {} if perception_frames is None else evaluate_perception(
                        actor_params(collecting).model, perception_frames)
                    run.log({f"val/{s}/{k}": m[k] for s, m in val.items() for k in EVAL_KEYS if m[k] is not None}
                            | {f"val/perception/{k}": v for k, v in perception.items()}, frames)
                    history["val"].append({"iteration": iteration, "frames": frames,
                                           **{k: overall[k] for k in EVAL_KEYS},
                                           **({"perception": perception} if perception else {})})
                    improved = val_rank(overall, cfg.eval.best_by) > val_rank(best, cfg.eval.best_by)
                    if improved:
                        best = best_scores(overall)
                        save_checkpoint(run.best, ppo_checkpoint(cfg, model, actor, critic, optimizer, scheduler,
                                                                 reference, iteration, frames, best, val))
                    seen = "" if not perception else (f", vehicle IoU {perception['iou_vehicle']:.2f}, detection "
                                                      f"recall {perception['detection_recall']:.2f} (0-40 m)")
                    tqdm.write(f"iteration {iteration}: val closed-loop PDMS {overall['pdms']:.3f}, DS "
                               f"{overall['ds']:.3f}, at-fault {overall['at_fault_collision_rate']:.0%}{seen}"
                               f"{' (best)' if improved else ''}")
                if trained:
                    save_checkpoint(run.last, ppo_checkpoint(cfg, model, actor, critic, optimizer, scheduler,
                                                             reference, iteration, frames, best, val or None))
                    write_atomic(history_path, json.dumps(history, indent=1))
                    if stop.requested and iteration < cfg.iterations:
                        print(f"saved {run.last} at iteration {iteration}; continue with --resume")
                        return stop.exit_code
                if iteration == cfg.iterations:
                    break

                # collection, every iteration re-seeded from seed + iteration (a resumed run repeats)
                t0 = time.perf_counter()
                batch = collection.next_batch(iteration).to(device)
                collect_s = time.perf_counter() - t0

                # advantages, value targets and the frozen policy's targets, once per batch
                critic_only = iteration < cfg.optim.critic_warmup_iterations
                with torch.no_grad():
                    if critic_reads_scene_feature(critic):
                        add_next_scene_features(batch, actor)
                    gae(batch)
                    if not critic_only:
                        if learner is not actor and not inputs_collected:
                            add_scenes(batch, actor)  # the frozen perception, once per frame
                        add_frozen_targets(cfg.regularization.kind, frozen, batch)
                stats = batch_statistics(batch)

                # the update: epochs x minibatches of the clipped objective + value loss + entropy + regularization
                t1 = time.perf_counter()
                # the critic warm-up reads no scene: its minibatches leave the collected ones out (640 KB a frame)
                flat = batch.reshape(-1).exclude(SCENE_KEY) if critic_only else batch.reshape(-1)
                size = min(cfg.optim.minibatch_size, flat.numel())
                regularize = cfg.regularization.kind != "none" and cfg.regularization.coef > 0
                guide = guidance_weight(cfg.guidance, iteration, cfg.iterations)
                sums: dict[str, float] = {}
                count = skipped = 0
                for _ in range(epochs_at(cfg, iteration)):
                    order = torch.randperm(flat.numel())
                    for start in range(0, flat.numel() - size + 1, size):
                        minibatch = flat[order[start:start + size]]  # indexing by a tensor copies
                        reg, aux_values, guidance_values = torch.zeros(()), {}, {}
                        if critic_only:  # critic warm-up: the value loss alone, without running the actor
                            total = loss_module.loss_critic(minibatch)[0].mean()
                            out = {"loss_critic": total.detach(), "kl_approx": 0.0, "clip_fraction": 0.0}
                        else:
                            out = loss_module(minibatch)
                            total = out["loss_critic"] + (out["loss_objective"] + out["loss_entropy"]
                                                          if cfg.guidance.ppo else 0.0)
                            if guide > 0:  # toward the expert's plans from the batch's own states
                                guidance = expert_guidance(loss_module.last_dist, minibatch[EXPERT_PLAN_KEY],
                                                           cfg.guidance)
                                total = total + guide * guidance["total"]
                                guidance_values = {f"guidance_{k}": v.detach() for k, v in guidance.items()}
                            if regularize:
                                reg = regularization(cfg.regularization.kind, loss_module, minibatch)
                                total = total + cfg.regularization.coef * reg
                            if cfg.aux.coef > 0:  # the perception learns from the labels of the same frames
                                aux = perception_aux_losses(model, minibatch[:cfg.aux.frames])
                                total = total + cfg.aux.coef * aux["total"]
                                aux_values = {f"aux_{k}": v.detach() for k, v in aux.items()}
                        optimizer.zero_grad(set_to_none=True)
                        total.backward()
                        norms = {f"{name}_grad_norm": torch.nn.utils.clip_grad_norm_(params, cfg.optim.max_grad_norm)
                                 for name, params in groups.items()}
                        values = {k: out[k] for k in UPDATE_KEYS if k in out} | aux_values | guidance_values | {
                            f"reg_{cfg.regularization.kind}": reg.detach(), **norms}
                        bad = non_finite.check(values)
                        if bad:  # the step would write NaN / inf into the weights: skip it, the schedule goes on
                            optimizer.zero_grad(set_to_none=True)
                            scheduler.step()
                            skipped += 1
                            if non_finite.exhausted:
                                kept = (f"{run.last} keeps the last good state (iteration {iteration})"
                                        if run.last.exists() else "no iteration had finished, so nothing was saved")
                                print(f"error: {non_finite.in_row} optimizer steps in a row had non-finite "
                                      f"{', '.join(bad)} (iteration {iteration + 1}); the run stops, {kept}",
                                      file=sys.stderr)
                                return NON_FINITE
                            continue
                        optimizer.step()
                        scheduler.step()
                        for k, v in values.items():
                            sums[k] = sums.get(k, 0.0) + float(torch.as_tensor(v).detach())
                        count += 1
                collection.sync(actor, iteration)

                iteration, frames = iteration + 1, frames + batch.numel()
                stats |= {k: v / max(count, 1) for k, v in sums.items()} | {"lr": scheduler.get_last_lr()[0],
                                                                               "skipped_steps": skipped,
                                                                               "collector_restarts": collection.restarts}
                stats |= {"frames": frames, "critic_only": float(critic_only), "guidance_weight": guide,
                          "collect_fps": batch.numel() / collect_s,
                          "fps": batch.numel() / (time.perf_counter() - t0), "update_s": time.perf_counter() - t1,
                          "prepare_s": t1 - t0 - collect_s}
                run.log({f"train/{k}": v for k, v in stats.items()}, frames)
                history["train"].append({"iteration": iteration, **stats})
                bar.update()
                bar.set_postfix(pdms=f"{stats['pdms']:.3f}", kl=f"{stats['kl_approx']:.2g}", fps=f"{stats['fps']:.1f}")
    except WorkersLost as lost:  # more faults than collector.restarts
        saved = (f"{run.last} holds iteration {iteration}; continue with: python -m rl_veteranad.ppo --resume "
                 f"{' '.join(args.overrides)}".rstrip() if run.last.exists()
                 else "no iteration had finished, so nothing was saved: start the run again")
        print(f"error: {lost}; {saved}", file=sys.stderr)
        return WORKER_LOST
    finally:
        bar.close()
        collection.shutdown()
    plot_learning_curve(history["train"], history["val"], run.path / "learning_curve.png")
    summary = {"iterations": iteration, "frames": frames, "best_val": best, "final_val": val,
               "train_fps": history["train"][-1]["fps"] if history["train"] else None}
    write_atomic(run.path / "metrics.json", json.dumps(summary, indent=2, default=str))
    print(json.dumps({k: summary[k] for k in ("iterations", "frames", "best_val", "train_fps")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
