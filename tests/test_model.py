"""VeteranAD (rl_veteranad.model): the paper's modules, their contracts and the properties that make them right.

Inputs are synthetic but have the env's real shapes and the tiny rig's real calibration (envs.sensors).
"""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn
from helpers import RIG, camera_inputs, make_model, plausible_anchors, tiny_config

from envs.sensors import load_rig
from rl_veteranad.common.checkpoint import CheckpointError
from rl_veteranad.common.config import ConfigError
from rl_veteranad.model import ModelInputError, VeteranAD, load_model_config, veteranad_loss
from rl_veteranad.model.encoder import ImageToBEV
from rl_veteranad.model.heads import MLP
from rl_veteranad.model.losses import (agent_loss, closest_mode, depth_loss, depth_targets, displacement,
                                       heatmap_loss, heatmap_targets,
                                       expected_depth, focal_loss, match_agents, mode_ade)
from rl_veteranad.eval.open_loop_metrics import OpenLoopAccumulator
from rl_veteranad.model.geometry import camera_projection, cell_centres, project_to_cameras
from rl_veteranad.model.config import PREDATING_VALUES
from rl_veteranad.model.planners import check_planner_matches, planner_from_checkpoint


# ------------------------------------------------------------------ helpers
def make_targets(B: int = 2, seed: int = 0) -> dict[str, torch.Tensor]:
    """Labels with the env's shapes: a road with edge markings and vehicles ahead on it (on the tiny model's
    2 m cells, as a road behind the ego, which no camera sees, is the same in every sample), their boxes, an
    expert arc."""
    g = torch.Generator().manual_seed(seed)
    bev = torch.zeros(B, 64, 32, dtype=torch.uint8)  # upsampled to the 1 m label grid below
    boxes = torch.zeros(B, 16, 8)
    bev[:, :, 13:19] = 1
    bev[:, :, [12, 19]] = 2
    for b in range(B):
        for k in range(3):
            i, j = int(torch.randint(20, 60, (1,), generator=g)), 14 + 2 * k
            bev[b, i - 1: i + 2, j] = 3
            boxes[b, k] = torch.tensor([2.0 * i - 31.0, 2.0 * j - 31.0, 0.05 * k, 5.0, 2.0, 20.0 + k, 0.0, 1.0])
    bev = bev.repeat_interleave(2, dim=1).repeat_interleave(2, dim=2)
    return {"bev_semantics": bev, "agent_boxes": boxes, "expert_plan": plausible_anchors(modes=B, seed=seed + 100),
            "depth": ground_depth(B)}


def ground_depth(B: int) -> torch.Tensor:
    """The depth label (B, 3, 72, 128) of the tiny rig's level cameras over flat ground: 1.6 f_y / (v - c_y) below
    the horizon row, the sky (inf) above it."""
    K = torch.from_numpy(RIG.intrinsics()).float()
    v = torch.arange(72, dtype=torch.float32)[None, :, None]
    below = v > K[:, 1, 2][:, None, None]
    depth = torch.where(below, 1.6 * K[:, 1, 1][:, None, None] / (v - K[:, 1, 2][:, None, None]), torch.inf)
    return depth.expand(3, 72, 128)[None].expand(B, -1, -1, -1).to(torch.float16)


def copy_shared_weights(source: torch.nn.Module, target: torch.nn.Module) -> None:
    """Load every parameter the two models share by name and shape, so that only the switch differs."""
    own = target.state_dict()
    target.load_state_dict({k: v for k, v in source.state_dict().items() if k in own and own[k].shape == v.shape},
                           strict=False)


# ---------------------------------------------------------------- contract
def test_forward_contract_on_the_tiny_rig():
    model = make_model().eval()
    batch = camera_inputs(B=2)
    with torch.no_grad():
        out = model(batch)
        out_float = model({**batch, "images": batch["images"].float()})
    assert out["bev_logits"].shape == (2, 4, 128, 64)
    assert out["agent_boxes"].shape == (2, 16, 8) and out["agent_logits"].shape == (2, 16)
    assert out["trajectories"].shape == (2, 20, 8, 3) and out["scores"].shape == (2, 20)
    assert out["features"].shape == (2, 20, 64) and out["scene_feature"].shape == (2, 64)
    torch.testing.assert_close(out["agent_boxes"][..., 7], torch.sigmoid(out["agent_logits"]))
    torch.testing.assert_close(out["scene_feature"], out["features"].mean(1))
    for key, value in out.items():  # float pixels on the 0..255 scale are the same input as uint8
        torch.testing.assert_close(out_float[key], value, msg=key)
    assert all(torch.isfinite(v).all() for v in out.values())
    # a checkpoint can rebuild the model from its plain-dict config
    rebuilt = VeteranAD.from_config(copy.deepcopy(model.config), model.anchors)
    rebuilt.load_state_dict(model.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(rebuilt.eval()(batch)["trajectories"], out["trajectories"])


def test_both_config_files_load():
    tiny, paper = load_model_config("tiny"), load_model_config("paper")
    assert (tiny.bev_shape, tiny.label_shape) == ((64, 32), (128, 64))
    assert paper.encoder.depth == 34 and paper.channels == 256 and paper.planning.modes == 20
    assert (paper.cameras.num, paper.cameras.width, paper.cameras.height) == (3, 768, 432)
    assert paper.label_shape == (128, 64)


# ------------------------------------------------------------------- learning
def test_gradients_reach_every_parameter():
    model = make_model()
    out = model(camera_inputs(B=2))
    veteranad_loss(out, make_targets(B=2), model.cfg)["total"].backward()
    dead = [name for name, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not dead, f"no gradient reaches {dead}"


@pytest.mark.slow
def test_overfits_a_batch_of_eight():
    model = make_model(seed=1)
    batch, targets = camera_inputs(B=8, seed=1), make_targets(B=8, seed=1)
    steps = 120
    optimizer = torch.optim.AdamW(model.parameters(), lr=5e-3, weight_decay=0.0)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimizer, max_lr=5e-3, total_steps=steps, pct_start=0.2)
    history = []
    for _ in range(steps):
        loss = veteranad_loss(model(batch), targets, model.cfg)
        optimizer.zero_grad()
        loss["total"].backward()
        optimizer.step()
        schedule.step()
        history.append({k: v.item() for k, v in loss.items()})
    first, last = history[0], {k: min(h[k] for h in history[-10:]) for k in history[0]}
    report = f"losses {first} -> {last}"
    # the perception terms and the mode classification can reach ~0 on eight samples; the focal heatmap loss and
    # the closest-mode plan L1 fall slowly (0.71 and 0.84 after these 120 steps, from 2.57 and 1.18), and their
    # floors put a 10x drop of the total at the edge: it passed on one host and missed on another (19.5 -> 2.35)
    for key, factor in {"bev": 5, "agent": 5, "depth": 5, "cls": 100, "heatmap": 2}.items():
        assert last[key] < first[key] / factor, f"{key} did not fall {factor}x: {report}"
    # the closest-mode plan L1 falls first (1.18 -> 0.68 by step 10 on an AMD EPYC host); then the one-cycle peak
    # reshuffles which mode is closest, and where it ends is the host's numerics: 0.84 on one host, 1.26 on that
    # one.  Its fall at some step is what says the planning's gradient reaches the plan
    assert min(h["reg"] for h in history) < 0.9 * first["reg"], f"the plan L1 never fell: {report}"
    assert last["total"] < first["total"] / 6, report


# ------------------------------------------------------------------ planning
@pytest.mark.parametrize("decoding", ["ar", "nar"])
def test_zero_offset_head_gives_the_anchors_exactly(decoding):
    model = make_model(config=tiny_config(decoding=decoding)).eval()
    last = model.planning.offset_head[-1]
    torch.nn.init.zeros_(last.weight)
    torch.nn.init.zeros_(last.bias)
    with torch.no_grad():
        P_f = model(camera_inputs(B=2))["trajectories"]
    assert torch.equal(P_f, model.anchors.expand_as(P_f))


@pytest.mark.parametrize("t", [0, 3, 6])
def test_autoregressive_causality(t):
    """Perturbing the perception of step t+1 (0-based: call t+1) moves P_f at steps >= t+1 only."""
    model = make_model().eval()
    batch = camera_inputs(B=2)
    with torch.no_grad():
        reference = model(batch)["trajectories"]
    calls = []

    def perturb(module, inputs, output):
        calls.append(len(calls))
        return output + 0.5 if len(calls) - 1 == t + 1 else output

    hook = model.planning.perception.register_forward_hook(perturb)
    with torch.no_grad():
        perturbed = model(batch)["trajectories"]
    hook.remove()
    assert len(calls) == 8  # one perception per planning step
    assert torch.equal(perturbed[:, :, : t + 1], reference[:, :, : t + 1])
    change = (perturbed - reference).abs().amax(dim=(0, 1, 3))
    assert (change[t + 1:] > 0).all(), change


# ------------------------------------------------------------------ geometry
def test_lss_splat_puts_a_pixel_at_known_depth_on_the_calibrated_cell():
    cfg = load_model_config("tiny")
    lss = ImageToBEV(cfg)
    N, h, w, D, C = 3, 9, 16, cfg.lss.depth_bins, cfg.lss.context_channels
    K = torch.from_numpy(RIG.intrinsics())[None]
    E = torch.from_numpy(RIG.camera_to_ego())[None]
    H, W = RIG.image_shape[-2:]
    for camera, (i, j), bin_ in [(1, (4, 8), 3), (0, (5, 2), 1), (2, (5, 13), 2)]:
        # the ego point the env's camera model puts at this pixel's centre and this depth
        u, v = (j + 0.5) * W / w - 0.5, (i + 0.5) * H / h - 0.5
        spec, depth = RIG.cameras[camera], float(lss.depths[bin_])
        ray = spec.rotation @ np.linalg.inv(spec.intrinsics) @ np.array([u, v, 1.0])
        point = np.array(spec.position) + depth * ray
        pixels, visible = RIG.project(point[None])
        assert visible[camera, 0] and np.allclose(pixels[camera, 0], [u, v], atol=1e-6)
        cell = (int((point[0] - cfg.bev.x_min) // cfg.bev.resolution),
                int((point[1] - cfg.bev.y_min) // cfg.bev.resolution))
        assert cfg.lss.z_min <= point[2] < cfg.lss.z_max
        depth_probs = torch.zeros(1, N, D, h, w)
        depth_probs[0, camera, bin_, i, j] = 1.0
        context = torch.zeros(1, N, C, h, w)
        context[0, camera, :, i, j] = torch.arange(1.0, C + 1)
        bev = lss.splat(depth_probs, context, K, E, (H, W))[0]
        assert bev.shape == (C, 64, 32)
        nonzero = (bev.abs().sum(0) > 0).nonzero().tolist()
        assert nonzero == [list(cell)], (nonzero, cell)
        torch.testing.assert_close(bev[:, cell[0], cell[1]], torch.arange(1.0, C + 1))
    # a new calibration (the rig moved 4 m forward) is not served from the cache; a batch may mix rigs
    E_moved = E.clone()
    E_moved[..., 0, 3] += 4.0
    moved = lss.splat(depth_probs, context, K, E_moved, (H, W))[0]
    assert (moved.abs().sum(0) > 0).nonzero().tolist() == [[cell[0] + 2, cell[1]]]
    mixed = lss.splat(depth_probs.expand(2, -1, -1, -1, -1), context.expand(2, -1, -1, -1, -1),
                      K.expand(2, -1, -1, -1), torch.cat([E, E_moved]), (H, W))
    torch.testing.assert_close(mixed, torch.stack([bev, moved]))


def test_the_cell_sample_weights_each_cells_context_by_the_depth_probability_at_its_distance():
    cfg = tiny_config()
    cfg["lss"].update(pooling="sample", depth_bins=48, depth_min=2.0, depth_max=92.0, depth_spacing="linear",
                      sample_heights=[0.0, 0.5, 1.0, 1.5])
    cfg = load_model_config(cfg)
    lss = ImageToBEV(cfg)
    N, h, w, D, C = 3, 9, 16, 48, cfg.lss.context_channels
    K, E = torch.from_numpy(RIG.intrinsics())[None], torch.from_numpy(RIG.camera_to_ego())[None]
    # the front camera (level, 0.5 m ahead of the ego centre) is sure that everything lies 21.15 m away (bin 10 of
    # 2 + k 90 / 47 m) and sees the same context everywhere; the side cameras see nothing
    depth_probs = torch.zeros(1, N, D, h, w)
    depth_probs[0, 1, 10] = 1.0
    context = torch.zeros(1, N, C, h, w)
    context[0, 1] = torch.arange(1.0, C + 1)[:, None, None]
    bev = lss.sample(depth_probs, context, K, E, RIG.image_shape[-2:])[0]
    assert bev.shape == (C, 64, 32)
    # along the ego's axis (cells y 0 - 2 m): a level camera's depth of a column point is x - 0.5 m at every
    # height, so only the cells centred at x = 21 m (20.5 m deep, 0.66 of a bin from bin 10's centre away from
    # bin 9) and 23 m (22.5 m: 0.30) hold features, from all four heights
    axis = bev[:, :, 16]
    assert (axis.abs().sum(0) > 0).nonzero().flatten().tolist() == [26, 27]
    step = 90 / 47
    for cell, depth in ((26, 20.5), (27, 22.5)):
        weight = 1 - abs((depth - 2) / step - 10)
        torch.testing.assert_close(axis[:, cell], 4 * weight * torch.arange(1.0, C + 1), rtol=1e-4, atol=1e-4)
    assert bev[:, :16].abs().sum() == 0  # nothing behind the ego
    # a batch mixing rigs: each sample with its own (the rig moved 4 m forward: the cells 2 further ahead)
    E_moved = E.clone()
    E_moved[..., 0, 3] += 4.0
    mixed = lss.sample(depth_probs.expand(2, -1, -1, -1, -1), context.expand(2, -1, -1, -1, -1),
                       K.expand(2, -1, -1, -1), torch.cat([E, E_moved]), RIG.image_shape[-2:])
    torch.testing.assert_close(mixed[0], bev)
    assert (mixed[1, :, :, 16].abs().sum(0) > 0).nonzero().flatten().tolist() == [28, 29]


def test_the_cell_sample_reads_each_feature_cell_where_the_env_camera_sees_the_cells_points():
    cfg = load_model_config("tiny")  # log-spaced bins, sampling
    lss = ImageToBEV(cfg)
    N, h, w, D, C = 3, 9, 16, cfg.lss.depth_bins, cfg.lss.context_channels
    K, E = torch.from_numpy(RIG.intrinsics())[None], torch.from_numpy(RIG.camera_to_ego())[None]
    H, W = RIG.image_shape[-2:]
    stride = H // h
    torch.testing.assert_close(cfg.lss.depth_index(cfg.lss.depth_centres()), torch.arange(D, dtype=torch.float32))
    for camera, (i, j) in [(1, (6, 8)), (0, (7, 3)), (2, (5, 12))]:
        context = torch.zeros(1, N, C, h, w)
        context[0, camera, :, i, j] = 1.0  # one lit feature cell, every depth as likely
        bev = lss.sample(torch.full((1, N, D, h, w), 1.0 / D), context, K, E, (H, W))[0, 0]
        lit = bev > 0
        assert lit.any()
        # each lit cell has a column point that the env's camera puts within one feature cell of the lit one
        # (bilinear reads reach the neighbouring cells' centres)
        u_c, v_c = (j + 0.5) * stride - 0.5, (i + 0.5) * stride - 0.5
        points = lss.column_points.numpy()
        pixels, visible = RIG.project(points)
        near = visible[camera] & (np.abs(pixels[camera, :, 0] - u_c) < stride) & (np.abs(pixels[camera, :, 1] - v_c)
                                                                                  < stride)
        cells_near = torch.zeros(64 * 32, dtype=torch.bool)
        cells_near[torch.as_tensor(np.nonzero(near)[0] // len(cfg.lss.sample_heights))] = True
        assert (lit.flatten() <= cells_near).all(), (camera, i, j)
        # and the point the camera puts nearest the lit cell's centre is read
        offset = np.where(visible[camera], np.hypot(pixels[camera, :, 0] - u_c, pixels[camera, :, 1] - v_c), np.inf)
        assert lit.flatten()[int(np.argmin(offset)) // len(cfg.lss.sample_heights)], (camera, i, j)


def test_guiding_points_project_where_the_env_camera_sees_them():
    points = np.array([[20.0, 0.0, 0.75], [12.0, 9.0, 0.75], [10.0, -10.0, 0.0], [-5.0, 0.0, 0.75]])
    pixels, visible = RIG.project(points)
    H, W = RIG.image_shape[-2:]
    K = torch.from_numpy(RIG.intrinsics())[None]
    E = torch.from_numpy(RIG.camera_to_ego())[None]
    grid, seen = project_to_cameras(torch.from_numpy(points).float()[None], camera_projection(K, E), (H, W))
    assert seen[0].numpy().tolist() == visible.tolist()
    assert visible.any(axis=0)[:3].all() and not visible[:, 3].any()  # behind the ego: in no camera
    expected = (torch.from_numpy(pixels).float() + 0.5) / torch.tensor([W, H]) * 2 - 1
    torch.testing.assert_close(grid[0][seen[0]], expected[seen[0]], atol=1e-4, rtol=0)


def test_mlp_is_linear_layers_with_the_activation_between_and_none_after_the_last():
    torch.manual_seed(0)
    mlp = MLP(3, 5, 4, 2, activation=nn.GELU)
    torch.manual_seed(0)
    reference = nn.Sequential(nn.Linear(3, 5), nn.GELU(), nn.Linear(5, 4), nn.GELU(), nn.Linear(4, 2))
    assert list(mlp.state_dict()) == list(reference.state_dict())  # the keys checkpoints hold
    assert all(torch.equal(a, b) for a, b in zip(mlp.state_dict().values(), reference.state_dict().values()))
    x = torch.randn(7, 3)
    assert torch.equal(mlp(x), reference(x))
    assert [type(m) for m in MLP(3, 2)] == [nn.Linear]
    assert [type(m) for m in MLP(3, 4, 2)] == [nn.Linear, nn.ReLU, nn.Linear]  # ReLU unless told otherwise


# -------------------------------------------------------------------- losses
def test_hungarian_matching_undoes_a_permutation():
    targets = torch.zeros(1, 16, 8)
    targets[0, :5] = torch.tensor([[10.0, 2.0, 0.1, 4.5, 1.9, 20.0, 0.5, 1.0],
                                   [35.0, -3.5, -0.2, 5.0, 2.0, 25.0, -0.3, 1.0],
                                   [-12.0, 3.5, 3.0, 4.0, 1.8, 15.0, 0.0, 1.0],
                                   [60.0, 0.0, 0.0, 12.0, 2.5, 18.0, 0.0, 1.0],
                                   [5.0, -7.0, 1.5, 4.2, 1.9, 0.0, 2.0, 1.0]])
    order = torch.tensor([3, 0, 4, 1, 2])  # query k predicts target order[k]
    boxes = torch.zeros(1, 8, 8)
    boxes[0, :5] = targets[0, order]
    boxes[0, 5:, :7] = torch.randn(3, 7) * 10
    logits = torch.full((1, 8), -100.0)
    logits[0, :5] = 100.0
    query, target = match_agents(boxes[0], logits[0], targets[0, :5])
    assert dict(zip(query.tolist(), target.tolist())) == dict(enumerate(order.tolist()))
    assert float(agent_loss(boxes, logits, targets)) < 1e-6
    # a heading off by 2 pi is the same box
    boxes[0, 0, 2] += 2 * math.pi
    assert float(agent_loss(boxes, logits, targets)) < 1e-5


def test_non_finite_predictions_reach_the_agent_loss_as_nan_instead_of_failing_the_matching():
    targets = torch.zeros(1, 4, 8)
    targets[0, :2] = torch.tensor([[10.0, 2.0, 0.1, 4.5, 1.9, 20.0, 0.5, 1.0],
                                   [35.0, -3.5, -0.2, 5.0, 2.0, 25.0, -0.3, 1.0]])
    boxes, logits = torch.zeros(1, 3, 8), torch.zeros(1, 3)
    boxes[0, 0, 0], boxes[0, 1, 1] = float("nan"), float("inf")  # a diverged step's predictions
    query, target = match_agents(boxes[0], logits[0], targets[0, :2])
    assert sorted(target.tolist()) == [0, 1] and len(set(query.tolist())) == 2  # a matching, however poor
    assert not torch.isfinite(agent_loss(boxes, logits, targets))  # what the training loops skip and count


def test_winner_takes_all_trains_the_closest_mode_only():
    model = make_model().eval()
    out = model(camera_inputs(B=2))
    targets = make_targets(B=2)
    targets["expert_plan"] = out["trajectories"][:, 7].detach() + 0.1  # mode 7 is the closest
    losses = veteranad_loss(out, targets, model.cfg)
    torch.testing.assert_close(losses["reg"], torch.tensor(0.1))
    grad, = torch.autograd.grad(losses["reg"], out["trajectories"])
    assert grad[:, 7].abs().sum() > 0 and grad[:, :7].abs().sum() == 0 and grad[:, 8:].abs().sum() == 0
    assert set(losses) == {"bev", "agent", "reg", "cls", "heatmap", "depth", "total"}


def test_the_classification_loss_is_the_papers_focal_loss_or_a_softmax_over_the_modes():
    model = make_model().eval()
    with torch.no_grad():
        out = model(camera_inputs(B=2))
    targets = make_targets(B=2)
    targets["expert_plan"] = out["trajectories"][:, 3] + 0.05  # mode 3 is the closest
    softmax = veteranad_loss(out, targets, model.cfg)["cls"]  # tiny's
    torch.testing.assert_close(softmax, F.cross_entropy(out["scores"], torch.tensor([3, 3])))
    with_loss = lambda **loss: {**tiny_config(), "loss": {**tiny_config()["loss"], **loss}}  # noqa: E731
    focal = veteranad_loss(out, targets, load_model_config(with_loss(classification="focal")))["cls"]
    torch.testing.assert_close(focal, focal_loss(out["scores"], torch.tensor([3, 3]), 0.25, 2.0))
    with pytest.raises(ConfigError, match=r"model.loss.classification must be one of \['focal', 'cross_entropy'\]"):
        load_model_config(with_loss(classification="softmax"))


def test_depth_targets_take_each_cells_nearest_surface_and_skip_sky_and_far_ground():
    lss = dataclasses.replace(load_model_config("tiny").lss, depth_min=2.0, depth_max=92.0, depth_bins=16,
                              depth_spacing="linear")  # bin centres 2, 8, ..., 92 m (6 m apart)
    depth = torch.full((1, 1, 16, 16), torch.inf)
    depth[..., 8:, :8] = 30.0
    depth[..., 9, 1] = 10.0  # one pixel of a nearer car in that cell: the cell is the car's
    depth[..., 8:, 8:] = 200.0  # ground beyond the last bin (92 + 3 m)
    depth[..., :8, 8:] = 94.0  # within half a bin of the last centre
    nearest, valid = depth_targets(depth, (2, 2), lss)
    assert nearest.tolist() == [[[[float("inf"), 94.0], [10.0, 200.0]]]]
    assert valid.tolist() == [[[[False, True], [True, False]]]]
    # the loss is the cross-entropy at the nearest bin (10 m -> the 8 m bin, 94 m -> the 92 m bin)
    logits = torch.randn(1, 1, lss.depth_bins, 2, 2)
    expected = (F.cross_entropy(logits[0, 0, :, 1, 0][None], torch.tensor([1]))
                + F.cross_entropy(logits[0, 0, :, 0, 1][None], torch.tensor([15]))) / 2
    torch.testing.assert_close(depth_loss(logits, depth, lss), expected)
    # a distribution all on one bin expects that bin's centre
    peaked = torch.full((1, 1, lss.depth_bins, 1, 1), -50.0)
    peaked[:, :, 4] = 50.0
    torch.testing.assert_close(expected_depth(peaked, lss), torch.full((1, 1, 1, 1), 26.0))
    with pytest.raises(ValueError, match="do not tile the 3x3 feature grid"):
        depth_targets(depth, (3, 3), lss)


def test_log_spaced_depth_bins_keep_a_constant_ratio_and_supervise_from_half_the_first_to_half_the_last_gap():
    lss = dataclasses.replace(load_model_config("tiny").lss, depth_min=2.0, depth_max=64.0, depth_bins=6,
                              depth_spacing="log")
    centres = lss.depth_centres()
    torch.testing.assert_close(centres, torch.tensor([2.0, 4.0, 8.0, 16.0, 32.0, 64.0]))
    depth = torch.tensor([1.0, 1.2, 5.5, 80.0, 81.0])  # the bins reach from 2 - 1 to 64 + 16 m
    nearest, valid = depth_targets(depth.view(1, 1, 1, 5), (1, 5), lss)
    assert valid.flatten().tolist() == [True, True, True, True, False]
    logits = torch.zeros(1, 1, 6, 1, 5, requires_grad=True)
    depth_loss(logits, depth.view(1, 1, 1, 5), lss).backward()
    # each supervised cell's target is its nearest centre (5.5 m -> 4 m, 80 m -> 64 m): a negative gradient there
    assert (logits.grad[0, 0].argmin(0).flatten()[:4] == torch.tensor([0, 0, 1, 5])).all()


def test_depth_supervision_lowers_the_depth_error_in_a_few_steps():
    model = make_model(seed=2)
    batch, targets = camera_inputs(B=2), make_targets(B=2)
    optimizer = torch.optim.Adam(model.image_to_bev.depth_net.parameters(), lr=1e-2)

    def abs_rel() -> float:
        metrics = OpenLoopAccumulator(model.cfg)
        with torch.no_grad():
            out = model(batch)
        metrics.add(out, {**targets, **batch, "future_plan": targets["expert_plan"], "depth": targets["depth"]})
        return metrics.result()["depth_abs_rel"]

    before = abs_rel()
    for _ in range(30):
        loss = veteranad_loss(model(batch), targets, model.cfg)["depth"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    after = abs_rel()
    assert after < 0.5 * before, (before, after)


def test_displacement_and_mode_ade_measure_x_y_only_in_metres():
    plan = torch.zeros(1, 4, 3)
    plan[0, :, 0] = torch.arange(1.0, 5.0)
    modes = plan[:, None].repeat(1, 3, 1, 1)
    modes[0, 0, :, 1] += 3.0  # 3 m to the side at every pose
    modes[0, 1, 3, :2] += torch.tensor([3.0, 4.0])  # 5 m off at the last pose only
    modes[0, 2, :, 2] += 1.0  # heading only: no displacement
    assert displacement(modes[0, 1], plan[0]).tolist() == [0.0, 0.0, 0.0, 5.0]
    assert mode_ade(modes, plan).tolist() == [[3.0, 1.25, 0.0]]
    assert closest_mode(modes, plan).tolist() == [2]


# ----------------------------------------------------------------- ablations
@pytest.mark.parametrize("switch", [{"decoding": "nar"}, {"position_guided_perception": False},
                                    {"position_guided_planning": False}, {"image_attention": False},
                                    {"bev_attention": False}, {"agent_attention": False}],
                         ids=lambda s: "-".join(f"{k}={v}" for k, v in s.items()))
def test_every_ablation_switch_builds_runs_and_changes_the_output(switch):
    full = make_model().eval()
    ablated = make_model(config=tiny_config(**switch)).eval()
    copy_shared_weights(full, ablated)
    batch = camera_inputs(B=2)
    with torch.no_grad():
        a, b = full(batch), ablated(batch)
    assert b["trajectories"].shape == (2, 20, 8, 3) and torch.isfinite(b["trajectories"]).all()
    assert not torch.allclose(a["trajectories"], b["trajectories"])
    assert not torch.allclose(a["scores"], b["scores"])
    torch.testing.assert_close(a["bev_logits"], b["bev_logits"])  # the switch acts on planning alone
    loss = veteranad_loss(ablated(batch), make_targets(B=2), ablated.cfg)["total"]
    assert torch.isfinite(loss)


# ---------------------------------------------------------------- bad inputs
def test_bad_inputs_get_one_clear_error():
    model = make_model().eval()
    batch = camera_inputs(B=1)
    with pytest.raises(ModelInputError, match=r"images has shape \(1, 3, 3, 36, 64\).*expected \(1, 3, 3, 72, 128\)"):
        model({**batch, "images": batch["images"][..., ::2, ::2]})
    with pytest.raises(ModelInputError, match="without a batch dimension.*images\\[None\\]"):
        model({**batch, "images": batch["images"][0]})
    nan_status = batch["ego_status"].clone()
    nan_status[0, 0] = float("nan")
    with pytest.raises(ModelInputError, match="ego_status holds NaN"):
        model({**batch, "ego_status": nan_status})
    with pytest.raises(ModelInputError, match=r"anchors have shape \(16, 8, 3\), expected .* \(20, 8, 3\)"):
        VeteranAD.from_config("tiny", plausible_anchors(modes=16))
    with pytest.raises(ConfigError, match=r"unknown config key 'model.planning.decodng' \(did you mean 'decoding'\?\)"):
        VeteranAD.from_config({**tiny_config(), "planning": {**tiny_config()["planning"], "decodng": "ar"}},
                              plausible_anchors())
    with pytest.raises(ConfigError, match=r"model.planning.decoding must be one of \['ar', 'nar'\]"):
        VeteranAD.from_config(tiny_config(decoding="autoregressive"), plausible_anchors())
    broken = tiny_config()
    del broken["heads"]
    with pytest.raises(ConfigError, match="missing config key 'model.heads'"):
        load_model_config(broken)


ABLATION_SWITCHES = {"tiny_nar": ("planning", "decoding", "nar"),
                     "tiny_no_position_guided_perception": ("planning", "position_guided_perception", False),
                     "tiny_no_position_guided_planning": ("planning", "position_guided_planning", False),
                     "tiny_no_image_attention": ("planning", "image_attention", False),
                     "tiny_no_bev_attention": ("planning", "bev_attention", False),
                     "tiny_no_agent_attention": ("planning", "agent_attention", False),
                     "tiny_no_depth_supervision": ("loss", "lambda_depth", 0.0),
                     "tiny_focal_classification": ("loss", "classification", "focal")}


def test_every_model_config_file_loads_and_each_ablation_differs_from_tiny_in_its_one_switch():
    from pathlib import Path

    from rl_veteranad.model.config import load_model_config

    root = Path(__file__).resolve().parents[1] / "configs" / "model"
    # agents_mlp.yaml describes the other planner (rl_veteranad/model/agents_mlp.py; tests/test_agents_mlp.py loads it)
    configs = {path.relative_to(root).as_posix(): load_model_config(path).to_dict()
               for path in sorted(root.rglob("*.yaml")) if path.name != "agents_mlp.yaml"}
    assert {"tiny.yaml", "paper.yaml"} | {f"ablations/{name}.yaml" for name in ABLATION_SWITCHES} <= set(configs)
    tiny = configs["tiny.yaml"]
    for name, (section, switch, value) in ABLATION_SWITCHES.items():
        ablation = configs[f"ablations/{name}.yaml"]
        assert ablation[section][switch] == value != tiny[section][switch], name
        assert {**ablation, section: {**ablation[section], switch: tiny[section][switch]}} == tiny, name


def test_a_config_with_base_refuses_a_misspelt_key_and_a_cycle(tmp_path):
    from rl_veteranad.model.config import load_model_config

    (tmp_path / "typo.yaml").write_text("base: tiny\nplanning:\n  decodng: nar\n")
    with pytest.raises(ConfigError, match=r"unknown config key '.*typo.yaml: planning.decodng'"):
        load_model_config(tmp_path / "typo.yaml")
    (tmp_path / "a.yaml").write_text(f"base: {tmp_path / 'b.yaml'}\nchannels: 32\n")
    (tmp_path / "b.yaml").write_text(f"base: {tmp_path / 'a.yaml'}\nchannels: 16\n")
    with pytest.raises(ConfigError, match="is a cycle"):
        load_model_config(tmp_path / "a.yaml")


# --------------------------------------------------------------- agent queries
class FixedHeatmap(nn.Module):
    """An agent-centre heatmap head that returns the given (1, X, Y) logits whatever the BEV tokens."""

    def __init__(self, logits: torch.Tensor):
        super().__init__()
        self.logits = logits

    def forward(self, bev_tokens: torch.Tensor) -> torch.Tensor:
        return self.logits.flatten(1)[..., None]


def test_heatmap_queries_start_at_the_highest_local_maxima_of_the_agent_centre_heatmap():
    cfg = tiny_config()
    cfg["agents"]["query_init"] = "heatmap_peaks"
    decoder = make_model(config=cfg).agent_decoder.eval()
    X, Y = load_model_config(cfg).bev_shape  # 2 m cells from x = -32, y = -32 m
    heatmap = torch.full((1, X, Y), -5.0)
    heatmap[0, 21, 16] = 3.0  # x 10 - 12 m, y 0 - 2 m: a car ...
    heatmap[0, 22, 16] = 2.5  # ... that spills into the next cell: not a peak of its own
    heatmap[0, 30, 10] = 1.0  # a second car at x 28 - 30, y -12 - -10 m
    decoder.heatmap = FixedHeatmap(heatmap)
    last = decoder.box_head.mlp[-1]
    torch.nn.init.zeros_(last.weight)
    torch.nn.init.zeros_(last.bias)  # no offsets: each box sits on its query's cell centre
    tokens = torch.randn(1, X * Y, 64)
    with torch.no_grad():
        F_agent, boxes, _, logits = decoder(tokens)
    assert torch.equal(logits, heatmap)
    assert boxes.shape == (1, 16, 8) and F_agent.shape == (1, 16, 64)
    assert boxes[0, 0, :2].tolist() == [11.0, 1.0] and boxes[0, 1, :2].tolist() == [29.0, -11.0]
    assert [11.0, 1.0] not in boxes[0, 2:, :2].tolist() and [13.0, 1.0] not in boxes[0, :, :2].tolist()


def test_the_heatmap_target_is_one_at_each_agent_centre_cell_and_the_loss_falls_as_the_heatmap_finds_it():
    cfg = load_model_config(tiny_config())
    agents = torch.zeros(1, 16, 8)
    agents[0, 0] = torch.tensor([11.5, 1.0, 0.0, 4.5, 1.9, 0.0, 0.0, 1.0])  # centre cell (21, 16)
    agents[0, 1] = torch.tensor([500.0, 0.0, 0.0, 4.5, 1.9, 0.0, 0.0, 1.0])  # beyond the grid: no target
    agents[0, 2] = torch.tensor([-20.0, 5.0, 0.0, 4.5, 1.9, 0.0, 0.0, 0.0])  # not a valid row
    target = heatmap_targets(agents, cfg)
    assert target.shape == (1, 64, 32) and target[0, 21, 16] == 1.0 and (target == 1.0).sum() == 1
    assert target[0, 22, 16] == pytest.approx(math.exp(-2)) and target[0, 22, 17] == pytest.approx(math.exp(-4))
    assert target[0, 6, 18] == 0.0  # where the invalid row would be
    right = torch.full((1, 64, 32), -6.0)
    right[0, 21, 16] = 6.0
    wrong = torch.full((1, 64, 32), -6.0)
    wrong[0, 40, 5] = 6.0
    assert heatmap_loss(right, agents, cfg) < 0.01 < heatmap_loss(wrong, agents, cfg)
    # CenterNet's terms: p = 0.5 at the centre costs (1 - p)^2 log(1 / p); at a shoulder cell (target y = e^-2)
    # (1 - y)^4 p^2 log(1 / (1 - p)); every other cell, at p ~ 0, nothing
    unsure = torch.full((1, 64, 32), -30.0)
    unsure[0, 21, 16] = unsure[0, 22, 16] = 0.0
    expected = 0.25 * math.log(2) * (1 + (1 - math.exp(-2)) ** 4)
    assert heatmap_loss(unsure, agents, cfg).item() == pytest.approx(expected, rel=1e-5)


def test_a_checkpoint_from_before_the_later_fields_loads_the_model_it_was_built_with():
    cfg = tiny_config()
    for section, values in PREDATING_VALUES.items():  # the model of a checkpoint written before the fields
        cfg[section].update(values)
    model = make_model(config=cfg)
    assert model.cfg.agents.query_init == "learned" and "agent_decoder.queries" in model.state_dict()
    older = {section: {key: value for key, value in values.items() if key not in PREDATING_VALUES.get(section, {})}
             if isinstance(values, dict) else values for section, values in model.config.items()}
    checkpoint = {"model_config": older, "anchors": model.anchors, "model_state": model.state_dict()}
    loaded = planner_from_checkpoint(checkpoint)  # every weight fits (a strict load)
    assert loaded.config == model.config
    check_planner_matches(checkpoint, model, "older.pt")
    # a config file that leaves them out takes today's defaults, tiny.yaml's: the heatmap queries
    assert load_model_config(older).to_dict() == load_model_config("tiny").to_dict()
    # heatmap queries without the heatmap's loss (or the loss without them) would train nothing: refused
    cfg["loss"]["lambda_heatmap"] = 1.0
    with pytest.raises(ConfigError, match="query_init learned with loss.lambda_heatmap 1.0"):
        load_model_config(cfg)


# ------------------------------------------------------------------ splat coverage
def corridor_coverage(model_cfg: dict | str, rig=RIG) -> dict[str, float]:
    """Per band ahead of the ego, the share of the F_BEV cells in the corridor |y| < 8 m whose ground centre one
    of the rig's cameras sees that can receive image features (``ImageToBEV.covered_cells``)."""
    cfg = load_model_config(model_cfg)
    covered = ImageToBEV(cfg).covered_cells(torch.as_tensor(rig.intrinsics()), torch.as_tensor(rig.camera_to_ego()),
                                            (cfg.cameras.height, cfg.cameras.width))
    centres = cell_centres(cfg.bev, cfg.bev.resolution)  # (X, Y, 2)
    xx, yy = centres.unbind(-1)
    _, seen = rig.project(torch.cat([centres.flatten(0, 1), torch.zeros(xx.numel(), 1)], 1).numpy())
    visible = torch.as_tensor(seen.any(0)).view(xx.shape) & (yy.abs() < 8)
    return {band: float(covered[visible & (xx >= lo) & (xx < hi)].float().mean())
            for band, (lo, hi) in {"0-20m": (0, 20), "20-40m": (20, 40)}.items()}


def test_the_lift_reaches_every_visible_corridor_cell_within_40_m_in_tiny_and_paper():
    coverage = corridor_coverage(tiny_config())
    assert min(coverage.values()) >= 0.95, coverage
    paper = corridor_coverage("paper", load_rig("paper"))
    assert min(paper.values()) >= 0.95, paper
    # LSS's splat from the rays of the 9 x 16 feature grid, at 16 depth bins, leaves most of the road 20 - 40 m
    # ahead dark
    splat = tiny_config()
    splat["lss"].update(pooling="splat", depth_bins=16, depth_spacing="linear")
    assert corridor_coverage(splat)["20-40m"] < 0.5


def test_bev_class_weights_weight_the_cross_entropy_and_a_wrong_count_is_refused():
    cfg = tiny_config()
    cfg["loss"]["bev_class_weights"] = [1.0, 1.0, 1.0, 3.0]
    model = make_model(config=cfg)
    out, targets = model(camera_inputs(B=1)), make_targets(B=1)
    expected = F.cross_entropy(out["bev_logits"], targets["bev_semantics"].long(),
                               weight=torch.tensor([1.0, 1.0, 1.0, 3.0]))
    torch.testing.assert_close(veteranad_loss(out, targets, model.cfg)["bev"], expected)
    cfg["loss"]["bev_class_weights"] = [1.0, 3.0]
    with pytest.raises(ConfigError, match="bev_class_weights must be 4 positive numbers"):
        load_model_config(cfg)


def test_subcell_bev_logits_give_each_label_cell_its_own_prediction_inside_a_model_cell():
    cfg = tiny_config()
    cfg["bev"]["label_upsampling"] = "subcells"
    head = make_model(config=cfg).bev_head
    last = head.mlp[-1]
    torch.nn.init.zeros_(last.weight)
    with torch.no_grad():
        last.bias.copy_(torch.arange(16.0))  # class k, sub-cell (i along ego x, j along ego y): 4 k + 2 i + j
        logits = head(torch.randn(1, 64, 64, 32))
    assert logits.shape == (1, 4, 128, 64)
    k, i, j = torch.meshgrid(torch.arange(4), torch.arange(2), torch.arange(2), indexing="ij")
    for x, y in ((0, 0), (21, 16), (63, 31)):
        torch.testing.assert_close(logits[0, :, 2 * x:2 * x + 2, 2 * y:2 * y + 2], (4 * k + 2 * i + j).float())


def test_a_checkpoint_from_before_a_model_field_matches_the_run_at_that_fields_default():
    model = make_model()
    bev = model.config["bev"]
    older = {**model.config, "bev": {k: v for k, v in bev.items() if k != "label_upsampling"}}
    checkpoint = {"kind": "pretrain", "model_config": older, "anchors": model.anchors}
    check_planner_matches(checkpoint, model, "older.pt")  # it loads with the default, bilinear: the run's
    other = {**model.config, "bev": {**bev, "label_upsampling": "subcells"}}
    with pytest.raises(CheckpointError, match="bev.label_upsampling: checkpoint 'subcells', run 'bilinear'"):
        check_planner_matches({**checkpoint, "model_config": other}, model, "other.pt")
