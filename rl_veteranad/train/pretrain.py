"""python -m rl_veteranad.train.pretrain: expert demonstrations -> K-means anchors -> VeteranAD by imitation.

    python -m rl_veteranad.train.pretrain                          # tiny defaults, writes runs/pretrain/
    python -m rl_veteranad.train.pretrain training.epochs=2 data.train_seeds=8
    python -m rl_veteranad.train.pretrain --resume                 # continue runs/pretrain/last.pt

Three stages, each reusing what exists: collection (resumable shards,
``rl_veteranad.data``), anchors (``rl_veteranad.data.anchors``, refitted only when the
data changed), training: AdamW on the four losses of the paper's "End-to-end
learning" (BEV cross-entropy, class-weighted, agent L1 + BCE with Hungarian
matching, planning L1 on the closest mode, the mode classification) plus LSS's
depth against the rendered depth and the agent-centre heatmap's focal loss, a linear warmup then a cosine learning-rate schedule, validation with the
open-loop metrics every epoch (perception also per distance band), ``last.pt`` and ``best.pt``
(lowest val average L2) written atomically.  Ctrl-C (or SIGTERM) saves ``last.pt`` at
the current batch and exits with 130 (143); ``--resume`` continues the same schedule from there
(each epoch's shuffle is seeded by the epoch, so a resumed epoch sees the same
batches).  A step whose loss or gradient norm is NaN or infinite is skipped (the
schedule goes on), and ``training.max_non_finite_steps`` of them in a row stop the
run (exit 65); a write the disk refuses stops it with one message naming the file
(exit 74), the previous checkpoint intact.  The imitation target is the future the
expert actually drove (``future_plan``), or with ``training.imitation_target: planned``
what it planned (``expert_plan``): the target of demonstrations whose executed plans
were perturbed (``data.train_plan_noise``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time

import torch
from tqdm import tqdm

from envs.open_loop import score_dataset
from policies import make_policy
from rl_veteranad.common.checkpoint import load_checkpoint, save_checkpoint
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
from rl_veteranad.common.config import as_plain_data
from rl_veteranad.common.files import write_atomic
from rl_veteranad.data.anchors import build_anchors
from rl_veteranad.data.collection import collect_from_config
from rl_veteranad.data.dataset import DemonstrationDataset, load_dataset
from rl_veteranad.eval.open_loop_metrics import OpenLoopAccumulator, chosen_plan, frame_plans
from rl_veteranad.model import VeteranAD
from rl_veteranad.model.config import load_model_config
from rl_veteranad.model.losses import veteranad_loss
from rl_veteranad.model.planners import check_planner_matches
from rl_veteranad.train.config import IMITATION_TARGETS, PretrainConfig

# what a --resume may set otherwise than the run started with (the rest must equal the run's config.yaml)
RESUME_MAY_CHANGE = ("training.epochs", "training.threads", "training.device", "training.log_every", "data.workers",
                     "data.worker_timeout_s")


def model_inputs(model: VeteranAD, batch) -> dict[str, torch.Tensor]:
    return {k: batch[k] for k in model.observation_shapes}


def targets(batch, imitation_target: str) -> dict[str, torch.Tensor]:
    """The loss targets of a batch; the plan is the frame's ``IMITATION_TARGETS[imitation_target]``."""
    return {"bev_semantics": batch["bev_semantics"], "agent_boxes": batch["agent_boxes"],
            "expert_plan": batch[IMITATION_TARGETS[imitation_target]],
            **({"depth": batch["depth"]} if "depth" in batch.keys() else {})}


def warmup_cosine(warmup_steps: int, total_steps: int):
    """The learning-rate factor after optimizer step s: linear from 1 / warmup_steps to 1 over the warmup (a
    high learning rate from random weights diverges), then a cosine from 1 to 0 at total_steps."""
    def factor(step: int) -> float:
        if step < warmup_steps:
            return (step + 1) / warmup_steps
        progress = min((step - warmup_steps) / max(total_steps - warmup_steps, 1), 1.0)
        return 0.5 * (1.0 + math.cos(math.pi * progress))
    return factor


@torch.no_grad()
def validate(model: VeteranAD, dataset, batch_size: int, device: torch.device, imitation_target: str
             ) -> dict[str, float]:
    """Val losses, the open-loop metrics, and the open-loop PDMS of the best-scored mode (NAVSIM's way: simulated
    non-reactively against the logged futures, EP normalized by the frame's PDM-Closed plan)."""
    model.eval()
    metrics = OpenLoopAccumulator(model.cfg)
    loss_sums: dict[str, float] = {}
    chosen = []
    for start in range(0, len(dataset), batch_size):
        batch = dataset.get_batch(torch.arange(start, min(start + batch_size, len(dataset)))).to(device)
        output = model(model_inputs(model, batch))
        for name, value in veteranad_loss(output, targets(batch, imitation_target), model.cfg).items():
            loss_sums[name] = loss_sums.get(name, 0.0) + float(value) * len(batch)
        metrics.add(output, batch)
        chosen.append(chosen_plan(output["trajectories"], output["scores"]).cpu())
    model.train()
    pdms = score_dataset(dataset, torch.cat(chosen).numpy()).means()
    return {**{f"loss_{k}": v / len(dataset) for k, v in loss_sums.items()}, **metrics.result(),
            **{f"open_loop_{k.lower()}": v for k, v in pdms.items() if k in ("NC", "DAC", "TTC", "C", "EP", "PDMS")}}


def baseline_scores(dataset) -> dict[str, dict[str, float]]:
    """Open-loop scores of the expert's own plans and of constant velocity on the same val frames, for scale."""
    frames = dataset.get_batch(torch.arange(len(dataset)))
    plans = {name: frame_plans(name, make_policy(name), frames) for name in ("pdm-closed", "constant-velocity")}
    return {name: score_dataset(dataset, p).means() for name, p in plans.items()}


def epoch_order(dataset: DemonstrationDataset, sampling: str, generator: torch.Generator) -> torch.Tensor:
    """The frame indices of one epoch, len(dataset) of them: a permutation (``shuffle``), or drawn with
    replacement so that every scenario is equally likely (``balanced``: the short intersection and roundabout
    episodes would otherwise be a third of the frames, and they are where the closed loop fails)."""
    if sampling == "shuffle":
        return torch.randperm(len(dataset), generator=generator)
    scenario = dataset.column("scenario")
    weights = 1.0 / torch.bincount(scenario)[scenario].double()
    return torch.multinomial(weights, len(dataset), replacement=True, generator=generator)


@exits_on_failed_write
def main(argv: list[str] | None = None) -> int:
    parser = config_parser("veteranad pretrain", __doc__.split("\n")[0], "pretrain.yaml", PretrainConfig,
                           "training.epochs=2 data.train_seeds=8 model=paper")
    args, cfg = parse_config(parser, argv, PretrainConfig)
    train_cfg = cfg.training
    run = RunDirectory(cfg.run_dir, args.resume, parser, cfg, RESUME_MAY_CHANGE)
    device = resolve_device(train_cfg.device, "training.device", parser)
    torch.manual_seed(train_cfg.seed)
    torch.set_num_threads(train_cfg.threads)

    # ---------------------------------------------------------------- stage 1: demonstrations
    t0 = time.perf_counter()
    with StopRequest(saving="the finished shards") as stop:
        collection = collect_from_config(cfg.data, stopped=lambda: stop.requested)
    if stop.requested:
        print(f"stopped during the collection; the finished shards in {cfg.data.root} are kept: run the command "
              "again to go on", file=sys.stderr)
        return stop.exit_code
    timings = {"collection_s": time.perf_counter() - t0}
    train_set = load_dataset(cfg.data.root, "train")
    val_set = load_dataset(cfg.data.root, "val")

    # ---------------------------------------------------------------- stage 2: anchors
    t0 = time.perf_counter()
    run.claim()
    anchors = build_anchors(cfg.data.root, as_plain_data(cfg.anchors), run.path)["anchors"]
    timings["anchors_s"] = time.perf_counter() - t0

    # ---------------------------------------------------------------- stage 3: imitation
    model_cfg = load_model_config(cfg.model)
    model = VeteranAD(model_cfg, anchors).to(device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=train_cfg.lr, weight_decay=train_cfg.weight_decay)
    steps_per_epoch = max(len(train_set) // train_cfg.batch_size, 1)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, warmup_cosine(train_cfg.warmup_steps, train_cfg.epochs * steps_per_epoch))
    epoch, batch_in_epoch, global_step, best = 0, 0, 0, float("inf")
    if args.resume:
        checkpoint = load_checkpoint(run.last, kind="pretrain")
        check_planner_matches(checkpoint, model, str(run.last))
        model.load_state_dict(checkpoint["model_state"])
        optimizer.load_state_dict(checkpoint["optimizer_state"])  # onto the parameters' device
        scheduler.load_state_dict(checkpoint["scheduler_state"])
        epoch, batch_in_epoch = checkpoint["epoch"], checkpoint["batch_in_epoch"]
        global_step, best = checkpoint["global_step"], checkpoint["best_val_l2"]
        print(f"resuming {run.last}: epoch {epoch}, batch {batch_in_epoch}, step {global_step}")
    run.start(cfg, "rl_veteranad.train.pretrain", argv, train_frames=len(train_set), val_frames=len(val_set),
              collection={split: dataclasses.asdict(s) for split, s in collection.items()})

    def checkpoint_now() -> dict:
        return {"kind": "pretrain", "model_config": model.config,
                "model_state": {k: v.cpu() for k, v in model.state_dict().items()},
                "anchors": model.anchors.cpu().clone(), "optimizer_state": optimizer.state_dict(),
                "scheduler_state": scheduler.state_dict(), "epoch": epoch, "batch_in_epoch": batch_in_epoch,
                "global_step": global_step, "best_val_l2": best, "config": as_plain_data(cfg)}

    val: dict[str, float] = {}
    non_finite, skipped = NonFiniteSteps(train_cfg.max_non_finite_steps), 0
    t0 = time.perf_counter()
    model.train()
    with StopRequest() as stop:
        while epoch < train_cfg.epochs:
            order = epoch_order(train_set, train_cfg.sampling, torch.Generator().manual_seed(train_cfg.seed + epoch))
            bar = tqdm(range(batch_in_epoch, steps_per_epoch), desc=f"epoch {epoch + 1}/{train_cfg.epochs}",
                       initial=batch_in_epoch, total=steps_per_epoch)
            for batch_in_epoch in bar:
                if stop.requested:
                    save_checkpoint(run.last, checkpoint_now())
                    print(f"saved {run.last} at epoch {epoch}, batch {batch_in_epoch}; continue with --resume")
                    return stop.exit_code
                size = train_cfg.batch_size
                batch = train_set.get_batch(order[batch_in_epoch * size:(batch_in_epoch + 1) * size]).to(device)
                losses = veteranad_loss(model(model_inputs(model, batch)), targets(batch, train_cfg.imitation_target),
                                        model_cfg)
                optimizer.zero_grad(set_to_none=True)
                losses["total"].backward()
                grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), train_cfg.grad_clip)
                bad = non_finite.check({**{f"loss_{k}": v.detach() for k, v in losses.items()},
                                        "grad_norm": grad_norm})
                if bad:  # the step would write NaN / inf into the weights: skip it, the schedule goes on
                    optimizer.zero_grad(set_to_none=True)
                    skipped += 1
                    if non_finite.exhausted:
                        print(f"error: {non_finite.in_row} optimizer steps in a row had non-finite {', '.join(bad)} "
                              f"(epoch {epoch + 1}, step {global_step + 1}); the run stops, {run.last} keeps the "
                              f"last good state{'' if run.last.exists() else ' (none yet: no epoch had finished)'}"
                              ". Lower training.lr or raise training.warmup_steps, then start again or --resume",
                              file=sys.stderr)
                        return NON_FINITE
                else:
                    optimizer.step()
                scheduler.step()
                global_step += 1
                bar.set_postfix(loss=f"{losses['total'].item():.3f}")
                if global_step % train_cfg.log_every == 0:
                    run.log({f"train/{k}": v.item() for k, v in losses.items()}
                            | {"train/lr": scheduler.get_last_lr()[0], "train/skipped_steps": skipped}, global_step)
            epoch, batch_in_epoch = epoch + 1, 0
            val = validate(model, val_set, train_cfg.batch_size, device, train_cfg.imitation_target)
            run.log({f"val/{k}": v for k, v in val.items()}, global_step)
            improved = val["l2_avg"] < best
            best = min(best, val["l2_avg"])
            save_checkpoint(run.last, checkpoint_now())
            if improved:
                save_checkpoint(run.best, checkpoint_now() | {"val_metrics": val})
            depth = f", depth AbsRel {val['depth_abs_rel_0-40m']:.2f}" if "depth_abs_rel_0-40m" in val else ""
            tqdm.write(f"epoch {epoch}: val L2 1/2/3/4 s {val['l2_1s']:.2f}/{val['l2_2s']:.2f}/"
                       f"{val['l2_3s']:.2f}/{val['l2_4s']:.2f} m, minADE {val['min_ade']:.2f} m; within 40 m: "
                       f"BEV IoU vehicle {val['iou_vehicle_0-40m']:.2f}, drivable {val['iou_drivable_0-40m']:.2f}, "
                       f"detection P/R {val['detection_precision_0-40m']:.2f}/{val['detection_recall_0-40m']:.2f}"
                       f"{depth}; open-loop PDMS {val['open_loop_pdms']:.3f}{' (best)' if improved else ''}")
    timings["training_s"] = time.perf_counter() - t0
    summary = {"timings": timings, "train_frames": len(train_set), "val_frames": len(val_set), "skipped_steps": skipped,
               "best_val_l2_avg": best, "final_val": val, "val_baselines": baseline_scores(val_set)}
    write_atomic(run.path / "metrics.json", json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
