"""Open-loop metrics of a planner's outputs on logged frames (validation during imitation).

One named function per metric, each over a batch and summed so that an epoch
can be accumulated batch by batch (``OpenLoopAccumulator``):

- L2 [m] of the best-scored mode against the logged future at 1, 2, 3, 4 s
  (the paper's Table 2), and their average;
- minADE [m] over the M modes;
- BEV segmentation IoU per class;
- agent detection precision / recall: a predicted box (validity > 0.5) is a
  true positive when Hungarian matching pairs it with a real agent within
  ``DETECTION_RADIUS``; the true positives' position and heading errors;
- LSS depth AbsRel per feature cell against the rendered depth;
- the perception metrics also per distance band from the ego (``DISTANCE_BANDS``), the BEV cells and boxes
  counting only where a camera sees them: their ground point projects into one of the images (what lies behind
  the ego or beside the rig's field of view cannot be asked of a camera-only model; the whole-grid figures count
  it); depth cells, which a camera sees by definition, by their true depth.

The open-loop benchmark (``veteranad evaluate --mode open-loop``, the navtest analogue) lives here too:
``open_loop_test_set`` makes (once) and reopens the stored expert drives of the test seeds, a
``rl_veteranad.data`` dataset like the demonstrations; ``frame_plans`` turns a policy into one plan per stored
frame; ``open_loop_benchmark`` scores them with ``envs.open_loop.score_dataset``.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from envs.labels import BEV_CLASSES
from envs.open_loop import (
    L2_HORIZONS,  # pose index at 0.5 s spacing
    OpenLoopReport,
    env_configs_of,
    score_dataset,
)
from envs.scenarios import SCENARIOS, scenario_seeds
from rl_veteranad.common.pools import TIMEOUT_S
from rl_veteranad.data import DatasetError, collect, load_dataset
from rl_veteranad.model.config import VeteranADConfig
from rl_veteranad.model.geometry import camera_projection, cell_centres, project_to_cameras
from rl_veteranad.model.heads import DETECTION_THRESHOLD
from rl_veteranad.model.losses import depth_targets, displacement, expected_depth, mode_ade
from rl_veteranad.model.veteranad import VeteranAD

DETECTION_RADIUS = 2.0  # [m]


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


# distance bands [m) from the ego for the perception metrics: near, mid, far, and "within 40 m" as one
DISTANCE_BANDS = {"0-20m": (0.0, 20.0), "20-40m": (20.0, 40.0), "40-80m": (40.0, 80.0), "0-40m": (0.0, 40.0)}


def band_masks(distance: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per band, which entries of ``distance`` [m] lie in it."""
    return {band: (distance >= lo) & (distance < hi) for band, (lo, hi) in DISTANCE_BANDS.items()}


def bev_confusion(logits: torch.Tensor, labels: torch.Tensor, where: torch.Tensor | None = None
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-class intersection and union cell counts (over the cells ``where`` is true, (X, Y) or (B, X, Y), if
    given)."""
    predicted = logits.argmax(dim=1)
    classes = torch.arange(len(BEV_CLASSES), device=logits.device)[:, None, None, None]
    pred, true = predicted[None] == classes, labels.long()[None] == classes
    if where is not None:
        pred, true = pred & where, true & where
    return (pred & true).flatten(1).sum(1).cpu(), (pred | true).flatten(1).sum(1).cpu()


def bev_cell_centres(bev) -> torch.Tensor:
    """(X_label, Y_label, 2) ego x, y [m] of each BEV label cell's centre (the model's ``bev`` config)."""
    return cell_centres(bev, bev.label_resolution)


def seen_by_cameras(xy: torch.Tensor, batch, image_hw: tuple[int, int]) -> torch.Tensor:
    """(B, S) whether the ground point (x, y, 0) of each of the ego-frame positions xy (B, S, 2) projects into
    one of the sample's camera images (its camera_intrinsics and camera_to_ego)."""
    ego_to_pixel = camera_projection(batch["camera_intrinsics"].float(), batch["camera_to_ego"].float())
    points = torch.cat([xy.float(), torch.zeros_like(xy[..., :1], dtype=torch.float32)], dim=-1)
    return project_to_cameras(points, ego_to_pixel.to(points.device), image_hw)[1].any(dim=1)


def detections(boxes: torch.Tensor, agent_boxes: torch.Tensor) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per sample: the predicted boxes (P, 8) above the validity threshold, the real ones (G, 8), and the true
    positives as (pred index, real index) pairs (K, 2): Hungarian matching on centre distance, kept within
    DETECTION_RADIUS."""
    out = []
    for pred, target in zip(boxes.detach().cpu().numpy(), agent_boxes.cpu().numpy()):
        pred, target = pred[pred[:, 7] > DETECTION_THRESHOLD], target[target[:, 7] > 0]
        pairs = np.zeros((0, 2), dtype=np.int64)
        if len(pred) and len(target):
            distance = np.linalg.norm(pred[:, None, :2] - target[None, :, :2], axis=-1)
            rows, cols = linear_sum_assignment(distance)
            hit = distance[rows, cols] <= DETECTION_RADIUS
            pairs = np.stack([rows[hit], cols[hit]], axis=1)
        out.append((pred, target, pairs))
    return out


class OpenLoopAccumulator:
    """Sums the metrics over batches; ``result()`` gives the epoch's means.

    Planning: L2 of the best-scored mode at 1-4 s, minADE.  Perception, over the whole grid and per distance band
    (``DISTANCE_BANDS``, suffix ``_0-20m`` etc.; a box by its centre's distance from the ego, a BEV cell by its
    centre's, a depth cell by its true depth; boxes and cells only where a camera sees their ground point, so the
    batches need the rig's camera_intrinsics and camera_to_ego): BEV IoU per class, detection precision and recall at
    DETECTION_RADIUS, the matched boxes' position and heading errors, and, with the model's config and depth labels
    in the batches, the depth AbsRel of LSS's expected depth per feature cell (mean |d_pred - d| / d over the cells
    whose nearest surface lies within the depth bins).  Without the model's config: the whole-grid BEV and
    detection metrics only.
    """

    def __init__(self, config: VeteranADConfig | None = None):
        self.config = config
        self.cell_centres = bev_cell_centres(config.bev) if config is not None else None  # (X, Y, 2)
        self.cell_masks = band_masks(self.cell_centres.norm(dim=-1)) if config is not None else {}
        self.image_hw = (config.cameras.height, config.cameras.width) if config is not None else None
        self.frames = 0
        self.sums: dict[str, float] = {}
        self.counts: dict[str, float] = {}  # numerators and denominators of the ratio metrics, by name
        self.intersection = {band: torch.zeros(len(BEV_CLASSES), dtype=torch.long) for band in ["", *self.cell_masks]}
        self.union = {band: torch.zeros(len(BEV_CLASSES), dtype=torch.long) for band in ["", *self.cell_masks]}

    def count(self, name: str, value: float) -> None:
        self.counts[name] = self.counts.get(name, 0.0) + float(value)

    def add(self, output: dict, batch) -> None:
        future = batch["future_plan"].float()
        plan = chosen_plan(output["trajectories"], output["scores"])
        for name, value in {**l2_at_horizons(plan, future), "min_ade": min_ade(output["trajectories"], future)}.items():
            self.sums[name] = self.sums.get(name, 0.0) + float(value)
        if self.config is not None:
            centres = self.cell_centres
            seen = seen_by_cameras(centres.flatten(0, 1).expand(len(future), -1, -1), batch,
                                   self.image_hw).view(len(future), *centres.shape[:2])
        for band, where in {"": None, **self.cell_masks}.items():
            inter, union = bev_confusion(output["bev_logits"], batch["bev_semantics"],
                                         None if where is None else (where & seen).to(output["bev_logits"].device))
            self.intersection[band] += inter
            self.union[band] += union
        self.add_detections(output, batch)
        if self.config is not None and "depth" in batch.keys():
            nearest, valid = depth_targets(batch["depth"], output["depth_logits"].shape[-2:], self.config.lss)
            error = (expected_depth(output["depth_logits"], self.config.lss) - nearest).abs() / nearest
            for suffix, where in {"": valid, **{f"_{b}": valid & m for b, m in band_masks(nearest).items()}}.items():
                self.count(f"depth_error{suffix}", error[where].sum())
                self.count(f"depth_cells{suffix}", where.sum())
        self.frames += len(future)

    def add_detections(self, output: dict, batch) -> None:
        bands = {"": (-np.inf, np.inf), **(DISTANCE_BANDS if self.config is not None else {})}
        for b, (pred, target, pairs) in enumerate(detections(output["agent_boxes"], batch["agent_boxes"])):
            pred_distance = np.linalg.norm(pred[:, :2], axis=1)
            real_distance = np.linalg.norm(target[:, :2], axis=1)
            if self.config is not None:  # the bands count the boxes a camera sees: an unseen one is in none of them
                sample = {k: batch[k][b:b + 1] for k in ("camera_intrinsics", "camera_to_ego")}
                for box_set, distance in ((pred, pred_distance), (target, real_distance)):
                    seen = seen_by_cameras(torch.as_tensor(box_set[None, :, :2]), sample, self.image_hw)[0]
                    distance[~seen.numpy()] = -1.0
            matched_pred, matched_real = pred[pairs[:, 0]], target[pairs[:, 1]]
            position_error = np.linalg.norm(matched_pred[:, :2] - matched_real[:, :2], axis=1)
            heading_error = np.abs(np.remainder(matched_pred[:, 2] - matched_real[:, 2] + np.pi, 2 * np.pi) - np.pi)
            for band, (lo, hi) in bands.items():
                suffix = f"_{band}" if band else ""
                in_pred = (pred_distance >= lo) & (pred_distance < hi)
                in_real = (real_distance >= lo) & (real_distance < hi)
                tp_real = in_real[pairs[:, 1]]
                self.count(f"predicted{suffix}", in_pred.sum())
                self.count(f"real{suffix}", in_real.sum())
                self.count(f"tp_predicted{suffix}", in_pred[pairs[:, 0]].sum())
                self.count(f"tp_real{suffix}", tp_real.sum())
                self.count(f"position_error{suffix}", position_error[tp_real].sum())
                self.count(f"heading_error{suffix}", heading_error[tp_real].sum())

    def result(self) -> dict[str, float]:
        out = {name: value / max(self.frames, 1) for name, value in self.sums.items()}
        out["l2_avg"] = float(np.mean([out[f"l2_{name}"] for name in L2_HORIZONS]))
        ratio = lambda num, den: self.counts.get(num, 0.0) / max(self.counts.get(den, 0.0), 1.0)  # noqa: E731
        for band in self.intersection:
            suffix = f"_{band}" if band else ""
            for k, name in enumerate(BEV_CLASSES):
                out[f"iou_{name}{suffix}"] = float(self.intersection[band][k]) / max(int(self.union[band][k]), 1)
        for suffix in [""] + ([f"_{b}" for b in DISTANCE_BANDS] if self.config is not None else []):
            out[f"detection_precision{suffix}"] = ratio(f"tp_predicted{suffix}", f"predicted{suffix}")
            out[f"detection_recall{suffix}"] = ratio(f"tp_real{suffix}", f"real{suffix}")
            matched = self.counts.get(f"tp_real{suffix}", 0.0) > 0  # the box errors of no match are undefined
            out[f"box_position_error{suffix}"] = ratio(f"position_error{suffix}", f"tp_real{suffix}") if matched \
                else math.nan
            out[f"box_heading_error{suffix}"] = ratio(f"heading_error{suffix}", f"tp_real{suffix}") if matched \
                else math.nan
            if self.counts.get(f"depth_cells{suffix}"):
                out[f"depth_abs_rel{suffix}"] = ratio(f"depth_error{suffix}", f"depth_cells{suffix}")
        return out


PERCEPTION_PREFIXES = ("iou_", "detection_", "box_", "depth_")


@torch.no_grad()
def perception_metrics(model: VeteranAD, frames, batch_size: int = 32) -> dict[str, dict[str, float]]:
    """A VeteranAD's perception on stored frames with labels, per distance band and over the whole grid
    (``"all"``): ``{band: {metric: value}}`` with the OpenLoopAccumulator's perception metrics."""
    was_training = model.training
    model.eval()
    metrics = OpenLoopAccumulator(model.cfg)
    for start in range(0, len(frames), batch_size):
        batch = frames[start:start + batch_size]
        metrics.add(model({k: batch[k] for k in model.observation_shapes}), batch)
    model.train(was_training)
    result = {k: v for k, v in metrics.result().items() if k.startswith(PERCEPTION_PREFIXES)}
    out: dict[str, dict[str, float]] = {"all": {}}
    for key, value in result.items():
        band = next((b for b in DISTANCE_BANDS if key.endswith(f"_{b}")), None)
        out.setdefault(band or "all", {})[key.removesuffix(f"_{band}") if band else key] = value
    return out


# the perception report (rows policy x distance band): header, metric, format
PERCEPTION_COLUMNS = (("IoU vehicle", "iou_vehicle", "{:.2f}"), ("IoU drivable", "iou_drivable", "{:.2f}"),
                      ("IoU marking", "iou_lane_marking", "{:.2f}"), ("det. P", "detection_precision", "{:.2f}"),
                      ("det. R", "detection_recall", "{:.2f}"), ("box pos. m", "box_position_error", "{:.2f}"),
                      ("box heading rad", "box_heading_error", "{:.2f}"), ("depth AbsRel", "depth_abs_rel", "{:.3f}"))


# ------------------------------------------------------------ open-loop benchmark
# built-in policies whose plan at a logged frame is stored in it: the expert's own plan (what it planned there)
LOGGED_PLAN_FIELDS = {"pdm-closed": "expert_plan"}
# built-in policies that read nothing but the observation, so they can act on a stored frame as they do live
OBSERVATION_POLICIES = ("constant-velocity",)
# what a frame holds of the observation the env gave at it (rl_veteranad.data: "observation")
OBSERVATION_FIELDS = ("images", "camera_intrinsics", "camera_to_ego", "ego_status", "agents")
TEST_SET_EXPERT = "pdm-closed"


def open_loop_test_set(data_dir: str | Path, env_overrides: dict, scenarios: Sequence[str], episodes: int,
                       split: str = "test", workers: int = 1, progress: bool = True,
                       worker_timeout_s: float = TIMEOUT_S):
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
                progress=progress, worker_timeout_s=worker_timeout_s)
    except DatasetError as error:
        raise DatasetError(f"the stored open-loop set does not fit this run: {error}. For veteranad evaluate that "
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
