"""End-to-end learning (paper Sec. "End-to-end learning").

    L_total = lambda_1 L_BEV + lambda_2 L_agent + lambda_3 L_reg + lambda_4 L_cls
              + lambda_depth L_depth + lambda_heatmap L_heatmap

L_BEV: cross-entropy on the BEV segmentation (class-weighted by ``loss.bev_class_weights``).  L_agent: L1 on the boxes
matched to the valid ground-truth rows by the Hungarian algorithm, plus
binary cross-entropy on every query's validity (1 for matched queries).
L_reg: L1 between the expert plan and the mode closest to it (winner takes
all: the closest *predicted* trajectory, so that the score learns which
executed plan is best).  L_cls: sigmoid focal loss on S_f with the closest
mode as the positive (the paper), or ``loss.classification: cross_entropy``,
a softmax over the M modes with the closest one as the class.  L_depth (BEVDepth's lesson, not in the paper): cross-entropy of LSS's depth distribution
per feature cell against the depth bin of the nearest surface the renderer saw in the cell's pixels.  L_heatmap
(CenterPoint's, where the agent queries start at heatmap peaks): penalty-reduced focal loss of the agent-centre
heatmap against Gaussians around the agents' centre cells.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment

from rl_veteranad.model.config import LSSConfig, VeteranADConfig

BOX_REGRESSION = slice(0, 7)  # x, y, heading, length, width, vx, vy of an agent_boxes row
UNMATCHABLE = 1e9  # the matching cost that stands in for a non-finite one


def wrap_angle(angle: torch.Tensor) -> torch.Tensor:
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


def box_l1(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean L1 over the last axis of (..., 7) boxes (broadcast), the heading difference wrapped to [-pi, pi)."""
    diff = pred - target
    diff = torch.cat([diff[..., :2], wrap_angle(diff[..., 2:3]), diff[..., 3:]], dim=-1)
    return diff.abs().mean(-1)


def match_agents(boxes: torch.Tensor, logits: torch.Tensor, targets: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Hungarian matching of one sample: boxes (Q, 8), logits (Q,), valid targets (G, 8) -> query, target indices."""
    cost = box_l1(boxes[:, None, BOX_REGRESSION], targets[None, :, BOX_REGRESSION]) - torch.sigmoid(logits)[:, None]
    # non-finite predictions (a diverged step) match somehow and reach the loss as NaN / inf, which the training
    # loops skip and count; scipy would refuse the whole matrix
    cost = torch.nan_to_num(cost.detach(), nan=UNMATCHABLE, posinf=UNMATCHABLE, neginf=-UNMATCHABLE)
    rows, cols = linear_sum_assignment(cost.cpu().numpy())
    return torch.as_tensor(rows, device=boxes.device), torch.as_tensor(cols, device=boxes.device)


def agent_loss(boxes: torch.Tensor, logits: torch.Tensor, agent_boxes: torch.Tensor) -> torch.Tensor:
    """boxes (B, Q, 8), logits (B, Q), agent_boxes (B, N_max, 8) labels whose last column marks valid rows."""
    l1, matched, label = boxes.new_zeros(()), 0, torch.zeros_like(logits)
    for b in range(boxes.shape[0]):
        targets = agent_boxes[b][agent_boxes[b, :, 7] > 0.5]
        query, target = match_agents(boxes[b], logits[b], targets)
        l1 = l1 + box_l1(boxes[b, query, BOX_REGRESSION], targets[target, BOX_REGRESSION]).sum()
        matched += len(query)
        label[b, query] = 1.0
    return l1 / max(matched, 1) + F.binary_cross_entropy_with_logits(logits, label)


HEATMAP_SIGMA = 0.5  # [cells] of the Gaussian around an agent's centre cell: its 4-neighbours get exp(-2) = 0.14


def heatmap_targets(agent_boxes: torch.Tensor, config: VeteranADConfig) -> torch.Tensor:
    """agent_boxes (B, N_max, 8) labels -> (B, X, Y) CenterNet targets on F_BEV's cells: 1 at the cell holding each
    valid agent's centre, a Gaussian of HEATMAP_SIGMA cells around it, the maximum where agents overlap."""
    bev, (X, Y) = config.bev, config.bev_shape
    ix = torch.floor((agent_boxes[..., 0] - bev.x_min) / bev.resolution)
    iy = torch.floor((agent_boxes[..., 1] - bev.y_min) / bev.resolution)
    valid = (agent_boxes[..., 7] > 0.5) & (ix >= 0) & (ix < X) & (iy >= 0) & (iy < Y)
    gx = torch.arange(X, device=agent_boxes.device, dtype=agent_boxes.dtype)
    gy = torch.arange(Y, device=agent_boxes.device, dtype=agent_boxes.dtype)
    squared = (gx[:, None] - ix[..., None, None]) ** 2 + (gy[None, :] - iy[..., None, None]) ** 2  # (B, N, X, Y)
    gaussian = torch.exp(-squared / (2 * HEATMAP_SIGMA ** 2)) * valid[..., None, None]
    return gaussian.amax(dim=1) if gaussian.shape[1] else gaussian.new_zeros(len(agent_boxes), X, Y)


def heatmap_loss(logits: torch.Tensor, agent_boxes: torch.Tensor, config: VeteranADConfig,
                 alpha: float = 2.0, beta: float = 4.0) -> torch.Tensor:
    """CenterNet's penalty-reduced focal loss of the heatmap logits (B, X, Y), normalized by the number of agent
    centre cells (agents sharing a cell count once; agents beyond the grid not at all)."""
    target = heatmap_targets(agent_boxes.to(logits.dtype), config)
    positive = target == 1.0
    log_p, log_not_p = F.logsigmoid(logits), F.logsigmoid(-logits)
    p = torch.sigmoid(logits)
    loss = torch.where(positive, (1 - p) ** alpha * -log_p, (1 - target) ** beta * p ** alpha * -log_not_p)
    return loss.sum() / positive.sum().clamp(min=1)


def displacement(poses: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """(..., T) distance [m] in x, y between poses (..., T, 3) and targets (broadcast): the L2 error."""
    return (poses[..., :2] - targets[..., :2]).norm(dim=-1)


def mode_ade(trajectories: torch.Tensor, plan: torch.Tensor) -> torch.Tensor:
    """(B, M, T, 3), (B, T, 3) -> (B, M) average displacement error [m] of each mode from the plan."""
    return displacement(trajectories, plan[:, None]).mean(-1)


def closest_mode(trajectories: torch.Tensor, expert_plan: torch.Tensor) -> torch.Tensor:
    """(B, M, T, 3), (B, T, 3) -> (B,) the mode whose points are nearest the expert's (mean L2 over x, y)."""
    return mode_ade(trajectories, expert_plan).detach().argmin(dim=1)


def focal_loss(logits: torch.Tensor, positive: torch.Tensor, alpha: float, gamma: float) -> torch.Tensor:
    """Sigmoid focal loss of (B, M) logits, one positive mode per sample, normalized by the positives."""
    target = F.one_hot(positive, logits.shape[1]).to(logits.dtype)
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    p_t = p * target + (1 - p) * (1 - target)
    alpha_t = alpha * target + (1 - alpha) * (1 - target)
    return (alpha_t * (1 - p_t) ** gamma * ce).sum() / logits.shape[0]


def depth_targets(depth: torch.Tensor, cells: tuple[int, int], lss: LSSConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel depth (B, N, H, W) [m, inf: sky] -> the depth of the nearest surface in each feature cell
    (B, N, h, w) (BEVDepth's min-pooling: a cell that holds a car's edge is the car's) and whether it lies within
    half a bin of the bin centres (sky and far ground are not supervised)."""
    h, w = cells
    H, W = depth.shape[-2:]
    if H % h or W % w:
        raise ValueError(f"depth labels of {H}x{W} pixels do not tile the {h}x{w} feature grid; render at a "
                         "multiple of the encoder's stride")
    nearest = -F.max_pool2d(-depth.float().flatten(0, 1), (H // h, W // w)).unflatten(0, depth.shape[:2])
    centres = lss.depth_centres().to(depth.device)
    if len(centres) > 1:  # half the first and half the last gap (they differ when the bins are log-spaced)
        low, high = centres[0] - (centres[1] - centres[0]) / 2, centres[-1] + (centres[-1] - centres[-2]) / 2
    else:
        low, high = -float("inf"), float("inf")
    valid = torch.isfinite(nearest) & (nearest >= low) & (nearest <= high)
    return nearest, valid


def depth_loss(depth_logits: torch.Tensor, depth: torch.Tensor, lss: LSSConfig) -> torch.Tensor:
    """Cross-entropy of the depth logits (B, N, D, h, w) against the bin nearest each cell's surface depth."""
    nearest, valid = depth_targets(depth, depth_logits.shape[-2:], lss)
    if not valid.any():
        return depth_logits.sum() * 0.0
    centres = lss.depth_centres().to(depth_logits.device)
    bins = (nearest[..., None] - centres).abs().argmin(-1)
    logits = depth_logits.movedim(2, -1)[valid]  # (cells, D)
    return F.cross_entropy(logits, bins[valid])


def expected_depth(depth_logits: torch.Tensor, lss: LSSConfig) -> torch.Tensor:
    """The mean of each cell's depth distribution (B, N, h, w) [m]."""
    return (depth_logits.softmax(2) * lss.depth_centres().to(depth_logits.device)[:, None, None]).sum(2)


# each loss's weight in the loss config (the paper's lambda_1..4, then ours)
LOSS_WEIGHTS = {"bev": "lambda_bev", "agent": "lambda_agent", "reg": "lambda_reg", "cls": "lambda_cls",
                "heatmap": "lambda_heatmap", "depth": "lambda_depth"}


def perception_label_keys(config: VeteranADConfig) -> tuple[str, ...]:
    """The labels the perception's losses read: the BEV map, the boxes, and the cameras' depth when the loss
    weighs it (``loss.lambda_depth``)."""
    return ("bev_semantics", "agent_boxes", *(("depth",) if config.loss.lambda_depth > 0 else ()))


def perception_losses(output: dict, targets: dict, config: VeteranADConfig) -> dict[str, torch.Tensor]:
    """The perception's losses of VeteranAD.perceive's (or forward's) output: {bev, agent, [heatmap,] [depth]};
    targets with bev_semantics (B, X, Y), agent_boxes (B, N_max, 8), and depth (B, N, H, W) when
    ``loss.lambda_depth`` > 0 (``perception_label_keys``)."""
    loss_cfg = config.loss
    missing = [k for k in perception_label_keys(config) if k not in targets]
    if missing:
        raise KeyError(f"perception_losses: targets lack {missing}; collect demonstrations with labels on "
                       "(env compute_labels: true, expert_plan_label: true, a camera rig for depth)")
    if targets["bev_semantics"].shape[-2:] != output["bev_logits"].shape[-2:]:
        raise ValueError(f"bev_semantics has shape {tuple(targets['bev_semantics'].shape)} but the model predicts "
                         f"{tuple(output['bev_logits'].shape[-2:])} cells; set the model's bev grid "
                         "(x/y extent, label_resolution) to the env's bev config")
    bev_logits = output["bev_logits"]
    weights = bev_logits.new_tensor(loss_cfg.bev_class_weights) if loss_cfg.bev_class_weights else None
    agent_boxes = targets["agent_boxes"].to(bev_logits.dtype)
    losses = {"bev": F.cross_entropy(bev_logits, targets["bev_semantics"].long(), weight=weights),
              "agent": agent_loss(output["agent_boxes"], output["agent_logits"], agent_boxes)}
    if "agent_heatmap" in output:
        losses["heatmap"] = heatmap_loss(output["agent_heatmap"], agent_boxes, config)
    if "depth" in targets:
        losses["depth"] = depth_loss(output["depth_logits"], targets["depth"], config.lss)
    return losses


def weighted_total(losses: dict[str, torch.Tensor], config: VeteranADConfig) -> torch.Tensor:
    """Sum of the losses, each times its weight in the loss config (LOSS_WEIGHTS)."""
    return sum(getattr(config.loss, LOSS_WEIGHTS[name]) * value for name, value in losses.items())


def veteranad_loss(output: dict, targets: dict, config: VeteranADConfig) -> dict[str, torch.Tensor]:
    """output of VeteranAD.forward; targets as perception_losses' and expert_plan (B, T, 3) -> {bev, agent, reg,
    cls, [heatmap,] [depth,] total}."""
    if "expert_plan" not in targets:
        raise KeyError("veteranad_loss: targets lack ['expert_plan']; collect demonstrations with labels on "
                       "(env compute_labels: true, expert_plan_label: true, a camera rig for depth)")
    losses = perception_losses(output, targets, config)
    P_f, S_f = output["trajectories"], output["scores"]
    expert_plan = targets["expert_plan"].to(P_f.dtype)
    best = closest_mode(P_f, expert_plan)
    loss_cfg = config.loss
    losses["reg"] = (P_f[torch.arange(len(best)), best] - expert_plan).abs().mean()
    losses["cls"] = (focal_loss(S_f, best, loss_cfg.focal_alpha, loss_cfg.focal_gamma)
                     if loss_cfg.classification == "focal" else F.cross_entropy(S_f, best))
    losses["total"] = weighted_total(losses, config)
    return losses
