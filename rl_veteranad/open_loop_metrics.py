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

The open-loop benchmark (``python -m envs.evaluate --mode open-loop``, the navtest analogue) lives here too:
``open_loop_test_set`` makes (once) and reopens the stored expert drives of the test seeds, a
``rl_veteranad.data`` dataset like the demonstrations; ``frame_plans`` turns a policy into one plan per stored
frame; ``open_loop_benchmark`` scores them with ``envs.open_loop.score_dataset``.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from envs.labels import BEV_CLASSES
from envs.open_loop import L2_HORIZONS  # pose index at 0.5 s spacing
from envs.open_loop import OpenLoopReport, env_configs_of, score_dataset
from envs.scenarios import SCENARIOS, scenario_seeds
from rl_veteranad.data import DatasetError, collect, load_dataset
from rl_veteranad.model.config import LSSConfig
from rl_veteranad.model.losses import depth_targets, displacement, expected_depth, mode_ade

DETECTION_RADIUS = 2.0  # [m]
DETECTION_THRESHOLD = 0.5  # validity probability


def chosen_plan(trajectories: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
    """(B, T, 3): the best-scored mode of each sample."""
    return trajectories[torch.arange(len(scores)), scores.argmax(dim=1)]


def l2_at_horizons(plan: torch.Tensor, future: torch.Tensor) -> dict[str, torch.Tensor]:
    """Summed over the batch: displacement [m] between plan and future at each horizon.

    The benchmark's ``envs.open_loop.l2_errors`` is the same quantity in numpy float64 (torch's norm rounds
    differently from numpy's, so one cannot serve both with the same numbers); this one runs on the model's
    device during training.
    """
    error = displacement(plan, future)
    return {f"l2_{name}": error[:, k].sum() for name, k in L2_HORIZONS.items()}


def min_ade(trajectories: torch.Tensor, future: torch.Tensor) -> torch.Tensor:
    """Summed over the batch: mean displacement of the closest of the M modes."""
    return mode_ade(trajectories, future).min(dim=1).values.sum()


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
    """Sums the metrics over batches; ``result()`` gives the epoch's means.  With the model's ``lss`` config and
    depth labels in the batches, also the depth AbsRel of LSS's expected depth per feature cell (mean
    |d_pred - d| / d over the cells whose nearest surface lies within the depth bins)."""

    def __init__(self, lss: LSSConfig | None = None):
        self.lss = lss
        self.depth_error = self.depth_cells = 0.0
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
        if self.lss is not None and "depth" in batch.keys():
            nearest, valid = depth_targets(batch["depth"], output["depth_logits"].shape[-2:], self.lss)
            predicted_depth = expected_depth(output["depth_logits"], self.lss)
            self.depth_error += float(((predicted_depth - nearest).abs() / nearest)[valid].sum())
            self.depth_cells += int(valid.sum())
        self.frames += len(future)

    def result(self) -> dict[str, float]:
        out = {name: value / max(self.frames, 1) for name, value in self.sums.items()}
        out["l2_avg"] = float(np.mean([out[f"l2_{name}"] for name in L2_HORIZONS]))
        for k, name in enumerate(BEV_CLASSES):
            out[f"iou_{name}"] = float(self.intersection[k]) / max(int(self.union[k]), 1)
        out["detection_precision"] = self.tp / max(self.predicted, 1)
        out["detection_recall"] = self.tp / max(self.real, 1)
        if self.depth_cells:
            out["depth_abs_rel"] = self.depth_error / self.depth_cells
        return out


# ------------------------------------------------------------ open-loop benchmark
# built-in policies whose plan at a logged frame is stored in it: the expert's own plan (what it planned there)
LOGGED_PLAN_FIELDS = {"pdm-closed": "expert_plan"}
# built-in policies that read nothing but the observation, so they can act on a stored frame as they do live
OBSERVATION_POLICIES = ("constant-velocity",)
# what a frame holds of the observation the env gave at it (rl_veteranad.data: "observation")
OBSERVATION_FIELDS = ("images", "camera_intrinsics", "camera_to_ego", "ego_status", "agents")
TEST_SET_EXPERT = "pdm-closed"


def open_loop_test_set(data_dir: str | Path, env_overrides: dict, scenarios: Sequence[str], episodes: int,
                       split: str = "test", workers: int = 1, progress: bool = True):
    """The stored expert (PDM-Closed) drives of the first ``episodes`` seeds of ``split`` per scenario: frames
    (a TensorDict batch), their manifest's env configs (scenario -> overrides) and the dataset.

    Made with ``rl_veteranad.data.collect`` into ``data_dir`` only where seeds are missing (collection is
    deterministic, so a set extended to more episodes equals one made with that many at once); a ``data_dir``
    made with another env config or expert raises one DatasetError naming the differences and the fix.
    """
    data_dir = Path(data_dir)
    # the stored frames carry the labels (the demonstration format); no policy reads them
    overrides = {**env_overrides, "compute_labels": True}
    try:
        collect(data_dir, overrides, scenarios, episodes, split, workers, shard_size=1, expert=TEST_SET_EXPERT,
                progress=progress)
    except DatasetError as error:
        raise DatasetError(f"the stored open-loop set does not fit this run: {error}. For envs.evaluate that "
                           f"means: pass --open-loop-data NEW_DIR, or the env overrides and --scenarios it was "
                           f"made with, or delete {data_dir} to make it again") from error
    dataset = load_dataset(data_dir, split, scenarios)
    wanted = {(SCENARIOS.index(s), seed) for s in scenarios
              for seed in scenario_seeds(dataset.manifest["env_configs"][s], split, episodes)}
    keys = zip(dataset.column("scenario").tolist(), dataset.column("seed").tolist())
    index = [i for i, key in enumerate(keys) if key in wanted]
    return dataset.get_batch(index), env_configs_of(dataset.manifest), dataset


def check_open_loop_policy(spec: str) -> None:
    """Refuse (ValueError) a policy that cannot plan on a stored frame: one that needs the live simulator."""
    if spec in LOGGED_PLAN_FIELDS or spec in OBSERVATION_POLICIES or spec.startswith("checkpoint:"):
        return
    raise ValueError(f"policy '{spec}' needs the live simulator (it reads highway-env's road and vehicles), "
                     f"which a stored frame does not hold, so it cannot be scored open-loop; use "
                     f"{sorted(LOGGED_PLAN_FIELDS)} (its logged plan), {list(OBSERVATION_POLICIES)} or "
                     f"--checkpoint PATH, or --mode closed-loop")


def frame_plans(spec: str, policy, frames) -> np.ndarray:
    """(F, 8, 3) plans of one policy on stored frames.

    ``spec``: the policy's name (or ``checkpoint:<path>``); ``policy``: the built policy.  PDM-Closed gives its
    logged plan at the frame; constant velocity and checkpoints act on the frame's stored observation, as they
    do live.  A policy that needs the live simulator (IDM: highway-env's road and vehicles) raises ValueError.
    """
    check_open_loop_policy(spec)
    if spec in LOGGED_PLAN_FIELDS:
        return frames[LOGGED_PLAN_FIELDS[spec]].numpy().astype(np.float32)
    keys = [k for k in OBSERVATION_FIELDS if k in frames.keys()]
    columns = {k: frames[k].numpy() for k in keys}
    return np.stack([np.asarray(policy.act({k: columns[k][i] for k in keys}), dtype=np.float32)
                     for i in range(len(frames))])


# the open-loop report (rl_veteranad.common.tables.policy_scenario_table): header = key of open_loop_summary, format
OPEN_LOOP_COLUMNS = tuple((key, key, fmt) for key, fmt in (
    ("NC", "{:.3f}"), ("DAC", "{:.3f}"), ("TTC", "{:.3f}"), ("C", "{:.3f}"), ("EP", "{:.3f}"), ("PDMS", "{:.3f}"),
    ("L2_1s", "{:.2f}"), ("L2_2s", "{:.2f}"), ("L2_3s", "{:.2f}"), ("L2_4s", "{:.2f}"), ("L2_avg", "{:.2f}"),
    ("frames", "{}")))


def open_loop_summary(report: OpenLoopReport) -> dict[str, dict[str, float]]:
    """``{scenario: means, ..., "overall": means}``: Table 1's NC .. PDMS and Table 2's L2, frame means."""
    return {**report.by_scenario(), "overall": report.means()}


def open_loop_benchmark(plans: dict[str, np.ndarray], frames, env_configs: dict) -> dict[str, OpenLoopReport]:
    """Each policy's plans (F, 8, 3) scored non-reactively on the frames, EP against PDM-Closed's plan there."""
    return {label: score_dataset(frames, p, "expert_plan", env_configs) for label, p in plans.items()}


def open_loop_csv(reports: dict[str, OpenLoopReport], frames) -> str:
    """One row per (policy, frame): its identity (scenario, seed, step) and every score."""
    buffer = io.StringIO()
    l2_names = [f"l2_{h}" for h in L2_HORIZONS]
    fields = ["policy", "scenario", "seed", "step", "nc", "dac", "ttc", "comfort", "ep", "pdms", "progress", *l2_names]
    writer = csv.DictWriter(buffer, fieldnames=fields)
    writer.writeheader()
    seeds, steps = frames["seed"].tolist(), frames["step"].tolist()
    for policy, r in reports.items():
        for i in range(len(r.pdms)):
            row = {"policy": policy, "scenario": SCENARIOS[int(r.scenario[i])], "seed": seeds[i], "step": steps[i]}
            row.update({k: float(getattr(r, k)[i]) for k in ("nc", "dac", "ttc", "comfort", "ep", "pdms", "progress")})
            row.update({name: float(v) for name, v in zip(l2_names, r.l2[i])})
            writer.writerow(row)
    return buffer.getvalue()
