"""Validation metrics of rl_veteranad.eval.open_loop_metrics on constructed cases: detections per distance band (a miss,
a false positive, a far car), BEV IoU per band and the depth AbsRel."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from rl_veteranad.model.config import load_model_config
from rl_veteranad.eval.open_loop_metrics import OpenLoopAccumulator, bev_cell_centres, seen_by_cameras
from helpers import RIG

CFG = load_model_config("tiny")
CALIBRATION = {"camera_intrinsics": torch.as_tensor(RIG.intrinsics(), dtype=torch.float32)[None],
               "camera_to_ego": torch.as_tensor(RIG.camera_to_ego(), dtype=torch.float32)[None]}


def box(x, y, heading=0.0, valid=1.0):
    return [x, y, heading, 4.5, 1.9, 0.0, 0.0, valid]


def case(predicted, real, bev_logits=None, bev_labels=None, depth_logits=None, depth=None):
    """One frame: the model's outputs and the labels, everything not under test a constant."""
    pred, target = torch.zeros(1, 16, 8), torch.zeros(1, 16, 8)
    pred[0, : len(predicted)] = torch.tensor(predicted).reshape(-1, 8)
    target[0, : len(real)] = torch.tensor(real).reshape(-1, 8)
    output = {"trajectories": torch.zeros(1, 20, 8, 3), "scores": torch.zeros(1, 20), "agent_boxes": pred,
              "bev_logits": torch.zeros(1, 4, 128, 64) if bev_logits is None else bev_logits,
              "depth_logits": torch.zeros(1, 3, 16, 9, 16) if depth_logits is None else depth_logits}
    batch = {"future_plan": torch.zeros(1, 8, 3), "agent_boxes": target,
             "bev_semantics": torch.zeros(1, 128, 64, dtype=torch.uint8) if bev_labels is None else bev_labels,
             **CALIBRATION}
    if depth is not None:
        batch["depth"] = depth
    return output, batch


def test_detections_per_band_a_hit_near_a_miss_in_the_middle_a_false_positive_and_a_far_car():
    metrics = OpenLoopAccumulator(CFG)
    # hits: a car 10 m ahead found 0.5 m off with a 0.1 rad heading error, a car 60 m ahead found 1.5 m off;
    # a miss: the car 30 m ahead; a false positive 15 m to the left (in the front-left camera's view)
    metrics.add(*case(predicted=[box(10.5, 0.0, 0.1), box(61.5, 0.0), box(5.0, 15.0)],
                      real=[box(10.0, 0.0), box(30.0, 0.0), box(60.0, 0.0)]))
    result = metrics.result()
    assert (result["detection_precision"], result["detection_recall"]) == (pytest.approx(2 / 3), pytest.approx(2 / 3))
    assert (result["detection_precision_0-20m"], result["detection_recall_0-20m"]) == (0.5, 1.0)
    assert result["detection_recall_20-40m"] == 0.0 and result["detection_precision_20-40m"] == 0.0  # none shown
    assert (result["detection_precision_40-80m"], result["detection_recall_40-80m"]) == (1.0, 1.0)
    assert result["detection_recall_0-40m"] == 0.5 and result["detection_precision_0-40m"] == 0.5
    assert result["box_position_error_0-20m"] == pytest.approx(0.5)
    assert result["box_position_error_40-80m"] == pytest.approx(1.5)
    assert result["box_position_error"] == pytest.approx(1.0)
    assert result["box_heading_error_0-20m"] == pytest.approx(0.1) and result["box_heading_error_40-80m"] == 0.0


def test_a_box_beyond_the_match_radius_or_below_the_validity_threshold_is_not_a_detection():
    metrics = OpenLoopAccumulator(CFG)
    metrics.add(*case(predicted=[box(12.5, 0.0), box(20.0, 3.0, valid=0.4)], real=[box(10.0, 0.0)]))
    result = metrics.result()
    assert result["detection_recall"] == 0.0 and result["detection_precision"] == 0.0
    assert metrics.counts["predicted"] == 1  # the 0.4-valid box is no prediction at all
    assert math.isnan(result["box_position_error"]) and math.isnan(result["box_heading_error"])  # no match


def test_bev_iou_per_band_counts_only_the_band_cells():
    distance = bev_cell_centres(CFG.bev).norm(dim=-1)
    assert distance.shape == (128, 64)
    assert distance[32, 32] == pytest.approx(math.hypot(0.5, 0.5))  # the cell at the ego (x_min = y_min = -32)
    labels = torch.ones(1, 128, 64, dtype=torch.uint8)  # drivable everywhere
    logits = torch.zeros(1, 4, 128, 64)
    logits[0, 1] = 1.0  # predicted drivable everywhere ...
    far = (distance >= 40) & (distance < 80)
    logits[0, 0][far] = 2.0  # ... but background in the far band
    metrics = OpenLoopAccumulator(CFG)
    metrics.add(*case([], [], bev_logits=logits, bev_labels=labels))
    result = metrics.result()
    assert result["iou_drivable_0-20m"] == 1.0 and result["iou_drivable_0-40m"] == 1.0
    assert result["iou_drivable_40-80m"] == 0.0
    assert result["iou_drivable"] == pytest.approx(1 - float(far.sum()) / far.numel())


def test_the_bands_count_only_the_boxes_and_cells_a_camera_sees():
    seen = seen_by_cameras(torch.tensor([[[10.0, 0.0], [-10.0, 0.0], [2.0, 0.0], [5.0, 15.0], [0.0, 30.0]]]),
                           CALIBRATION, (CFG.cameras.height, CFG.cameras.width))
    # ahead; behind; ahead but below the front camera's view (its lowest ray meets the ground 4.1 m out); in the
    # front-left camera; abeam, beside the front-left camera's 90 deg edge
    assert seen.tolist() == [[True, False, False, True, False]]
    # a car 10 m behind the ego, found; a car 25 m ahead, missed
    labels = torch.zeros(1, 128, 64, dtype=torch.uint8)
    centres = bev_cell_centres(CFG.bev)
    behind = (centres[..., 0] - -10.0).abs().lt(2) & centres[..., 1].abs().lt(1)
    labels[0][behind] = 3
    logits = torch.zeros(1, 4, 128, 64)
    logits[0, 3][behind] = 1.0
    metrics = OpenLoopAccumulator(CFG)
    metrics.add(*case(predicted=[box(-10.3, 0.0)], real=[box(-10.0, 0.0), box(25.0, 0.0)], bev_logits=logits,
                      bev_labels=labels))
    result = metrics.result()
    assert (result["detection_precision"], result["detection_recall"]) == (1.0, 0.5)
    assert metrics.counts["real_0-20m"] == 0 and metrics.counts["predicted_0-20m"] == 0
    assert metrics.counts["real_0-40m"] == 1 and metrics.counts["tp_real_0-40m"] == 0
    assert result["iou_vehicle"] == 1.0
    assert int(metrics.union["0-20m"][3]) == 0 and int(metrics.union[""][3]) == int(behind.sum())


def test_depth_abs_rel_per_band_of_the_true_depth():
    depth = torch.full((1, 3, 72, 128), torch.inf)
    depth[:, :, 36:] = 14.0  # ground 14 m away in the lower half of every camera
    depth[:, :, :36, :64] = 50.0  # something 50 m away in the upper left quarter
    logits = torch.full((1, 3, 16, 9, 16), -50.0)
    logits[:, :, 2] = 50.0  # every cell predicts 14 m (bin centres 2, 8, 14, ...)
    linear = dataclasses.replace(CFG.lss, depth_min=2.0, depth_max=92.0, depth_bins=16, depth_spacing="linear")
    metrics = OpenLoopAccumulator(dataclasses.replace(CFG, lss=linear))
    metrics.add(*case([], [], depth_logits=logits, depth=depth))
    result = metrics.result()
    assert result["depth_abs_rel_0-20m"] == pytest.approx(0.0, abs=1e-6)
    assert result["depth_abs_rel_40-80m"] == pytest.approx(36 / 50)
    near_cells, far_cells = 3 * 5 * 16, 3 * 4 * 8  # rows 36.. are feature rows 4.5..: the half row at 4 sees 14 m
    assert result["depth_abs_rel"] == pytest.approx(far_cells * 36 / 50 / (near_cells + far_cells))
    assert "depth_abs_rel_20-40m" not in result  # no cell's surface lies there
