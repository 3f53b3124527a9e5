"""python -m rl_veteranad.ppo: PPO fine-tuning of the pretrained VeteranAD planner in closed loop (DESIGN.md 7).

    python -m rl_veteranad.ppo --init runs/pretrain/best.pt                 # configs/ppo.yaml, writes runs/ppo/
    python -m rl_veteranad.ppo --init runs/pretrain/best.pt iterations=3 collector.frames_per_batch=256
    python -m rl_veteranad.ppo --resume                                     # continue runs/ppo/last.pt
    python -m rl_veteranad.ppo --init scratch anchors=data/demos/anchors.pt regularization.kind=none \
        run_dir=runs/ppo_scratch                                            # no imitation: random VeteranAD
    python -m rl_veteranad.ppo --init scratch model=agents_mlp anchors=data/demos/anchors.pt \
        regularization.kind=none env.cameras=null run_dir=runs/ppo_mlp     # baseline: MLP on privileged agents

``model=agents_mlp`` (configs/model/agents_mlp.yaml) swaps the planner for AgentsMLP (rl_veteranad/model/agents_mlp.py) under
the same actor distribution, critic and loop; it reads ``agents`` and ``ego_status`` only, so ``env.cameras=null``
(any key under the free-form ``env`` section is accepted) skips rendering.  The checkpoints record the planner
(``planner``), and ``python -m envs.evaluate --checkpoint runs/ppo_mlp/best.pt`` drives it in any env.

A thin loop over library parts (construction in rl_veteranad/ppo_utils.py): a torchrl collector over the
scenario mix samples the packed-action actor; GAE (bootstrapping through ("next", "terminated") only, so a
truncated episode keeps its V(next)) gives advantages and value targets; ClipPPOLoss with normalized advantages
runs minibatch epochs with gradient clipping and a linearly decaying learning rate, plus a KL (or BC) term
toward a frozen copy of the initial actor; the first iterations update only the critic.  Every ``eval.every``
iterations the deterministic actor drives the val seeds of each scenario (envs.metrics: PDMS, at-fault rate,
DS), and once before the first update; ``last.pt`` and ``best.pt`` (by val closed-loop PDMS; the initial policy
is the first candidate, so a run that never beats it on val keeps it) are written atomically.  Ctrl-C finishes the
current iteration's update, saves ``last.pt`` and exits with 130; ``--resume`` continues from it with the
same optimizer state, schedule and iteration.  Every iteration re-seeds torch and the envs from
``seed + iteration``, so a resumed run repeats an uninterrupted one.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import torch
import yaml
from torchrl.record.loggers import CSVLogger, TensorboardLogger
from tqdm import tqdm

from rl_veteranad.common.config import ConfigError
from rl_veteranad.model.planners import build_planner, check_planner_matches
from policies.veteranad_actor import add_next_scene_features
from rl_veteranad.common.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from rl_veteranad.cli import StopRequest, config_parser, parse_config
from rl_veteranad.common.files import git_revision
from rl_veteranad.ppo_utils import (
    add_frozen_targets,
    batch_statistics,
    build_policy_for_resume,
    build_policy_from_init,
    build_policy_from_scratch,
    evaluate_closed_loop,
    freeze_encoder,
    frozen_copy,
    load_anchors_file,
    make_collector,
    make_loss,
    make_optimizer,
    policy_state,
    ppo_update,
    restart_episodes,
    unique_trainable,
)

EVAL_KEYS = ("pdms", "at_fault_collision_rate", "ds", "rc", "nc", "dac", "ep", "ttc", "comfort")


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
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = config_parser("python -m rl_veteranad.ppo", __doc__.split("\n")[0], "ppo.yaml",
                           "iterations=3 collector.workers=2 regularization.kind=bc loss.clip_epsilon=0.1")
    parser.add_argument("--init", help="the checkpoint to fine-tune (kind pretrain or ppo), e.g. runs/pretrain/best.pt; "
                        "or 'scratch' for a randomly initialized planner (model=...) on the anchors=... file")
    args, cfg = parse_config(parser, argv)
    if not args.resume and not args.init:
        parser.error("pass --init <checkpoint> (e.g. runs/pretrain/best.pt), or --resume")
    run_dir = Path(cfg["run_dir"])
    last_path, best_path = run_dir / "last.pt", run_dir / "best.pt"
    torch.set_num_threads(cfg["threads"])
    torch.manual_seed(cfg["seed"])

    # ---------------------------------------------------------------- policy, reference, optimizer
    iteration, frames, best, resumed = 0, 0, float("-inf"), None
    try:
        if args.resume:
            resumed = load_checkpoint(last_path, kind="ppo")
            model, actor, critic = build_policy_for_resume(cfg, resumed)
            anchors = resumed["anchors"] if cfg["anchors"] is None else load_anchors_file(cfg["anchors"])
            check_planner_matches(resumed, build_planner(cfg["model"], anchors), str(last_path))
            reference = resumed["reference"]
        else:
            if last_path.exists():
                parser.error(f"{run_dir} already holds a run (last.pt); pass --resume to continue it, or "
                             "run_dir=... for a new one")
            if args.init == "scratch":
                if cfg["regularization"]["kind"] != "none":
                    parser.error("--init scratch has no pretrained policy to regularize toward: pass "
                                 "regularization.kind=none")
                model, actor, critic = build_policy_from_scratch(cfg)
            else:
                model, actor, critic, _ = build_policy_from_init(cfg, args.init)
            # a copy: state_dict() shares storage with the parameters the updates move in place
            reference = {"init": str(args.init), "model_state": {k: v.detach().cpu().clone()
                                                                 for k, v in model.state_dict().items()},
                         **policy_state(actor, critic)}
    except (CheckpointError, ConfigError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    # the frozen pretrained policy: the initial actor (kept in the checkpoints, so a resumed run has it too)
    frozen = frozen_copy(actor)
    frozen_params = frozen.module[0].module
    frozen_params.model.load_state_dict(reference["model_state"])
    frozen_params.load_state_dict(reference["actor_state"], strict=False)
    if cfg["optim"]["freeze_encoder"]:
        freeze_encoder(model)
    params = unique_trainable(actor, critic)
    optimizer, scheduler = make_optimizer(cfg, params)
    loss, gae = make_loss(cfg, actor, critic)
    if resumed is not None:
        optimizer.load_state_dict(resumed["optimizer_state"])
        scheduler.load_state_dict(resumed["scheduler_state"])
        iteration, frames, best = resumed["iteration"], resumed["frames"], resumed["best_val_pdms"]
        print(f"resuming {last_path}: iteration {iteration}, {frames} frames")
    try:
        collector = make_collector(cfg, actor)
    except ConfigError as error:
        parser.error(str(error))
    collector.update_policy_weights_()  # RayCollector sets up its weight sync on the first call

    run_dir.mkdir(parents=True, exist_ok=True)
    with open(run_dir / "config.yaml", "w") as f:
        yaml.safe_dump(cfg, f, sort_keys=False)
    with open(run_dir / "run.json", "w") as f:
        json.dump({"command": ["python", "-m", "rl_veteranad.ppo", *(sys.argv[1:] if argv is None else argv)],
                   "git_revision": git_revision(), "init": reference["init"]}, f, indent=2)
    loggers = [CSVLogger("logs", log_dir=str(run_dir)), TensorboardLogger("tensorboard", log_dir=str(run_dir))]
    history_path = run_dir / "history.json"
    history = json.loads(history_path.read_text()) if resumed is not None and history_path.exists() else {
        "train": [], "val": []}

    def log(values: dict, step: int) -> None:
        for logger in loggers:
            for name, value in values.items():
                if isinstance(value, (int, float)) and not math.isnan(value):
                    logger.log_scalar(name, float(value), step=step)

    def checkpoint_now(val=None) -> dict:
        return {"kind": "ppo", "planner": model.planner, "model_config": model.config,
                "model_state": {k: v.cpu() for k, v in model.state_dict().items()},
                "anchors": model.anchors.cpu().clone(), **policy_state(actor, critic),
                "optimizer_state": optimizer.state_dict(), "scheduler_state": scheduler.state_dict(),
                "iteration": iteration, "frames": frames, "best_val_pdms": best, "reference": reference,
                "config": cfg, **({"val_metrics": val} if val is not None else {})}

    # ---------------------------------------------------------------- the loop
    def validate() -> dict:
        """Val closed-loop metrics of the deterministic actor now; best.pt when its PDMS beats every earlier one."""
        nonlocal best
        val = evaluate_closed_loop(cfg, actor)
        log({f"val/{s}/{k}": m[k] for s, m in val.items() for k in EVAL_KEYS if m[k] is not None}, frames)
        overall = val["overall"]
        history["val"].append({"iteration": iteration, "frames": frames, **{k: overall[k] for k in EVAL_KEYS}})
        improved = overall["pdms"] is not None and overall["pdms"] > best
        if improved:
            best = overall["pdms"]
            save_checkpoint(best_path, checkpoint_now(val))
        tqdm.write(f"iteration {iteration}: val closed-loop PDMS {overall['pdms']:.3f}, DS {overall['ds']:.3f}, "
                   f"at-fault {overall['at_fault_collision_rate']:.0%}{' (best)' if improved else ''}")
        return val

    val: dict = {}
    bar = tqdm(total=cfg["iterations"], initial=iteration, desc="ppo", unit="it")
    try:
        with StopRequest() as stop:
            if iteration == 0:  # the initial policy is the first candidate: best.pt is never worse on val than it
                val = validate()
            stream = iter(collector)
            while iteration < cfg["iterations"]:
                seed = cfg["seed"] + iteration
                torch.manual_seed(seed)
                if cfg["collector"]["reset_every_iteration"]:
                    restart_episodes(collector, cfg["seed"] + 1000 * iteration)
                t0 = time.perf_counter()
                batch = next(stream)
                collect_s = time.perf_counter() - t0
                critic_only = iteration < cfg["optim"]["critic_warmup_iterations"]
                with torch.no_grad():
                    add_next_scene_features(batch, actor)
                    gae(batch)
                    if not critic_only:
                        add_frozen_targets(cfg["regularization"]["kind"], frozen, batch)
                stats = batch_statistics(batch)
                t1 = time.perf_counter()
                stats |= ppo_update(cfg, batch, loss, optimizer, scheduler, params, critic_only)
                collector.update_policy_weights_()
                iteration, frames = iteration + 1, frames + batch.numel()
                stats |= {"frames": frames, "critic_only": float(critic_only),
                          "collect_fps": batch.numel() / collect_s,
                          "fps": batch.numel() / (time.perf_counter() - t0), "update_s": time.perf_counter() - t1}
                log({f"train/{k}": v for k, v in stats.items()}, frames)
                history["train"].append({"iteration": iteration, **stats})
                bar.update()
                bar.set_postfix(pdms=f"{stats['pdms']:.3f}", kl=f"{stats['kl_approx']:.2g}",
                                fps=f"{stats['fps']:.1f}")
                if iteration % cfg["eval"]["every"] == 0 or iteration == cfg["iterations"]:
                    val = validate()
                save_checkpoint(last_path, checkpoint_now(val or None))
                history_path.write_text(json.dumps(history, indent=1))
                if stop.requested and iteration < cfg["iterations"]:
                    print(f"saved {last_path} at iteration {iteration}; continue with --resume")
                    return 130
    finally:
        bar.close()
        collector.shutdown()
    plot_learning_curve(history["train"], history["val"], run_dir / "learning_curve.png")
    summary = {"iterations": iteration, "frames": frames, "best_val_pdms": best, "final_val": val,
               "train_fps": history["train"][-1]["fps"] if history["train"] else None}
    with open(run_dir / "metrics.json", "w") as f:
        json.dump(summary, f, indent=2, default=str)
    print(json.dumps({k: summary[k] for k in ("iterations", "frames", "best_val_pdms", "train_fps")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
