"""Open-loop metrics of a planner's outputs on logged frames (validation during imitation).

One named function per metric, each over a batch and summed so that an epoch
can be accumulated batch by batch (``OpenLoopAccumulator``):

- L2 [m] of the best-scored mode against the logged future at 1, 2, 3, 4 s
  (the paper's Table 2), and their average;
- minADE [m] over the M modes;
- BEV segmentation IoU per class;
- agent detection precision / recall: a predicted box (validity > 0.5) is a
  true positive when Hungarian matching pairs it with a real agent within
  ``DETECTION_RADIUS``.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from envs.driving_env import BEV_CLASSES

L2_HORIZONS = {"1s": 1, "2s": 3, "3s": 5, "4s": 7}  # pose index at 0.5 s spacing
DETECTION_RADIUS = 2.0  # [m]
DETECTION_THRESHOLD = 0.5  # validity probability


def chosen_plan(trajectories: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
    """(B, T, 3): the best-scored mode of each sample."""
    return trajectories[torch.arange(len(scores)), scores.argmax(dim=1)]


def l2_at_horizons(plan: torch.Tensor, future: torch.Tensor) -> dict[str, torch.Tensor]:
    """Summed over the batch: displacement [m] between plan and future at each horizon."""
    error = (plan[..., :2] - future[..., :2]).norm(dim=-1)
    return {f"l2_{name}": error[:, k].sum() for name, k in L2_HORIZONS.items()}


def min_ade(trajectories: torch.Tensor, future: torch.Tensor) -> torch.Tensor:
    """Summed over the batch: mean displacement of the closest of the M modes."""
    ade = (trajectories[..., :2] - future[:, None, :, :2]).norm(dim=-1).mean(dim=-1)
    return ade.min(dim=1).values.sum()


def bev_confusion(logits: torch.Tensor, labels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-class intersection and union cell counts."""
    predicted = logits.argmax(dim=1)
    classes = torch.arange(len(BEV_CLASSES))[:, None, None, None]
    pred, true = predicted[None] == classes, labels.long()[None] == classes
    return (pred & true).flatten(1).sum(1), (pred | true).flatten(1).sum(1)


def detection_counts(boxes: torch.Tensor, agent_boxes: torch.Tensor) -> tuple[int, int, int]:
    """(true positives, predicted, real) over the batch."""
    tp = predicted = real = 0
    for pred, target in zip(boxes.detach().cpu().numpy(), agent_boxes.cpu().numpy()):
        pred = pred[pred[:, 7] > DETECTION_THRESHOLD, :2]
        target = target[target[:, 7] > 0, :2]
        predicted, real = predicted + len(pred), real + len(target)
        if len(pred) and len(target):
            distance = np.linalg.norm(pred[:, None] - target[None], axis=-1)
            rows, cols = linear_sum_assignment(distance)
            tp += int((distance[rows, cols] <= DETECTION_RADIUS).sum())
    return tp, predicted, real


class OpenLoopAccumulator:
    """Sums the metrics over batches; ``result()`` gives the epoch's means."""

    def __init__(self):
        self.frames = 0
        self.sums: dict[str, float] = {}
        self.intersection = torch.zeros(len(BEV_CLASSES), dtype=torch.long)
        self.union = torch.zeros(len(BEV_CLASSES), dtype=torch.long)
        self.tp = self.predicted = self.real = 0

    def add(self, output: dict, batch) -> None:
        future = batch["future_plan"].float()
        plan = chosen_plan(output["trajectories"], output["scores"])
        for name, value in {**l2_at_horizons(plan, future), "min_ade": min_ade(output["trajectories"], future)}.items():
            self.sums[name] = self.sums.get(name, 0.0) + float(value)
        inter, union = bev_confusion(output["bev_logits"], batch["bev_semantics"])
        self.intersection += inter
        self.union += union
        tp, predicted, real = detection_counts(output["agent_boxes"], batch["agent_boxes"])
        self.tp, self.predicted, self.real = self.tp + tp, self.predicted + predicted, self.real + real
        self.frames += len(future)

    def result(self) -> dict[str, float]:
        out = {name: value / max(self.frames, 1) for name, value in self.sums.items()}
        out["l2_avg"] = float(np.mean([out[f"l2_{name}"] for name in L2_HORIZONS]))
        for k, name in enumerate(BEV_CLASSES):
            out[f"iou_{name}"] = float(self.intersection[k]) / max(int(self.union[k]), 1)
        out["detection_precision"] = self.tp / max(self.predicted, 1)
        out["detection_recall"] = self.tp / max(self.real, 1)
        return out
