"""How fast VeteranAD's perception learns, alone: a few minutes per model-config variant on the demonstrations.

    .venv/bin/python benchmarks/perception_ablation.py                               # tiny as it is
    .venv/bin/python benchmarks/perception_ablation.py lss.pooling=splat lss.depth_bins=16
    .venv/bin/python benchmarks/perception_ablation.py --steps 2000 --detection --out runs/perception.json

Trains only the image encoding (ResNet, lift, BEV head, and with --detection the agent decoder) on the
perception losses of ``rl_veteranad.model.losses.perception_losses`` (weighted as in the model config), AdamW
with a short warmup and a cosine decay, then validates with ``open_loop_metrics.perception_metrics``:
BEV IoU per class, detection precision / recall, depth AbsRel, per distance band (the cells and boxes a
camera sees) and over the whole grid.  The planner is left out, so a variant is measured in a fraction of a
pretraining run and without the planning losses' pull on the features.  Arguments ``key=value`` override the
model config (``configs/model/<--model>.yaml``).  The data are a ``rl_veteranad.data`` dataset with labels
(``python -m rl_veteranad.train.pretrain`` collects one into data/demos).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rl_veteranad.common.config import load_config
from rl_veteranad.data.dataset import load_dataset
from rl_veteranad.eval.open_loop_metrics import perception_metrics
from rl_veteranad.model import VeteranAD, VeteranADConfig
from rl_veteranad.model.losses import perception_losses, weighted_total
from rl_veteranad.train.pretrain import warmup_cosine

WARMUP_STEPS = 50


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("overrides", nargs="*", help="model config overrides, key=value (e.g. lss.depth_bins=48)")
    parser.add_argument("--model", default="tiny", help="configs/model/<name>.yaml")
    parser.add_argument("--data", default="data/demos")
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--lr", type=float, default=2e-3)
    parser.add_argument("--detection", action="store_true", help="train the agent decoder too (slower)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, help="write the result as JSON here")
    args = parser.parse_args(argv)
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)

    config = load_config(VeteranADConfig, args.model, "model", args.overrides)
    train, val = load_dataset(args.data, "train"), load_dataset(args.data, "val")
    anchors = torch.load(Path(args.data) / "anchors.pt", weights_only=True)["anchors"]
    model = VeteranAD(config, anchors)
    modules = [model.image_encoder, model.image_to_bev, model.bev_head] + ([model.agent_decoder] if args.detection
                                                                          else [])
    parameters = [p for m in modules for p in m.parameters()]
    optimizer = torch.optim.AdamW(parameters, lr=args.lr, weight_decay=1e-4)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, warmup_cosine(WARMUP_STEPS, args.steps))
    generator = torch.Generator().manual_seed(args.seed)
    epochs = args.steps * args.batch_size // len(train) + 1
    order = torch.cat([torch.randperm(len(train), generator=generator) for _ in range(epochs)])
    inputs = tuple(model.observation_shapes)

    start = time.perf_counter()
    for step in (bar := tqdm(range(args.steps), desc="perception")):
        batch = train.get_batch(order[step * args.batch_size:(step + 1) * args.batch_size])
        _, output = model.perceive({k: batch[k] for k in inputs})
        targets = {k: batch[k] for k in ("bev_semantics", "agent_boxes", "depth")}
        losses = perception_losses(output, targets, config)
        if not args.detection:  # the agent decoder is not trained: its losses would only add noise to the total
            losses = {k: v for k, v in losses.items() if k not in ("agent", "heatmap")}
        optimizer.zero_grad(set_to_none=True)
        weighted_total(losses, config).backward()
        torch.nn.utils.clip_grad_norm_(parameters, 1.0)
        optimizer.step()
        scheduler.step()
        bar.set_postfix({k: f"{v.item():.3f}" for k, v in losses.items()})
    train_s = time.perf_counter() - start

    metrics = perception_metrics(model, val.get_batch(torch.arange(len(val))))
    result = {"overrides": args.overrides, "model": args.model, "steps": args.steps, "batch_size": args.batch_size,
              "lr": args.lr, "detection": args.detection, "train_s": train_s, "metrics": metrics}
    for band in ("all", "0-20m", "20-40m", "40-80m", "0-40m"):
        m = metrics.get(band, {})
        detection = (f"  det. P/R {m.get('detection_precision', float('nan')):.3f}/"
                     f"{m.get('detection_recall', float('nan')):.3f}" if args.detection else "")
        print(f"{band:>7}: IoU vehicle {m.get('iou_vehicle', float('nan')):.3f} drivable "
              f"{m.get('iou_drivable', float('nan')):.3f} marking {m.get('iou_lane_marking', float('nan')):.3f}"
              f"{detection}  depth AbsRel {m.get('depth_abs_rel', float('nan')):.3f}")
    print(f"training {train_s:.0f} s for {args.steps} steps")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
