"""Planning-aware holistic perception (paper Sec. "Planning-aware holistic perception").

At the guiding points P_t the trajectory queries gather what lies along their
plan, with three cross-attentions:

    Q_traj  = CrossAttn(Q = Q_traj, K, V = F_img)      position-guided: P_t projected into every camera
    Q_traj  = CrossAttn(Q = Q_traj, K, V = F_BEV)      position-guided: P_t on the BEV grid
    F_AgRel = Concat(Q_traj, F_agent, F_DisRel)        F_DisRel = MLP(offsets agent - P_t)
    Q_traj  = CrossAttn(Q = Q_traj, K, V = F_AgRel)    distance-aware agent attention

Position guidance is deformable sampling (DETR3D / SparseBEV): learned offsets
around each reference point, bilinear samples via grid_sample, learned weights.
Without position guidance (the paper's ablation) the first two become plain
multi-head attention over all image / BEV tokens and F_DisRel is left out.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from rl_veteranad.model.config import BEVConfig, VeteranADConfig
from rl_veteranad.model.geometry import pixel_rays, project_to_cameras
from rl_veteranad.model.heads import MLP

SCENE_STORED = ("F_img", "F_BEV", "F_agent", "agent_xy", "intrinsics", "camera_to_ego", "ego_to_pixel")


class Scene(NamedTuple):
    """What the encoder saw, read by the perception at every planning step."""

    F_img: torch.Tensor  # (B, N, C, h, w)
    F_BEV: torch.Tensor  # (B, C, X, Y)
    bev_tokens: torch.Tensor  # (B, X Y, C), F_BEV as a set
    F_agent: torch.Tensor  # (B, A, C)
    agent_xy: torch.Tensor  # (B, A, 2) decoded agent positions, ego frame
    intrinsics: torch.Tensor  # (B, N, 3, 3)
    camera_to_ego: torch.Tensor  # (B, N, 4, 4)
    ego_to_pixel: torch.Tensor  # (B, N, 3, 4) projection matrices, see camera_projection
    image_hw: tuple[int, int]

    def stored(self) -> dict[str, torch.Tensor]:
        """The tensors a stored scene keeps (SCENE_STORED: bev_tokens is F_BEV as a set, image_hw the rig's)."""
        return {name: getattr(self, name) for name in SCENE_STORED}

    @classmethod
    def from_stored(cls, tensors: dict[str, torch.Tensor], image_hw: tuple[int, int]) -> Scene:
        F_BEV = tensors["F_BEV"]
        return cls(bev_tokens=bev_tokens(F_BEV), image_hw=image_hw, **tensors)


def bev_tokens(F_BEV: torch.Tensor) -> torch.Tensor:
    """F_BEV (B, C, X, Y) -> its cells as a set of tokens (B, X Y, C), positions included."""
    return F_BEV.flatten(2).transpose(1, 2)


def pose_features(P: torch.Tensor, position_scale: float) -> torch.Tensor:
    """Poses (..., 3) as x, y, heading -> (..., 4) MLP inputs x / s, y / s, sin, cos."""
    return torch.cat([P[..., :2] / position_scale, torch.sin(P[..., 2:]), torch.cos(P[..., 2:])], dim=-1)


def project_to_bev(points: torch.Tensor, bev: BEVConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Ego points (B, S, 3) -> grid_sample coordinates (B, 1, S, 2) on F_BEV (B, C, X, Y), and inside (B, 1, S)."""
    # grid_sample's first coordinate indexes the last axis (Y, ego y), the second the X axis (ego x)
    gx = (points[..., 1] - bev.y_min) / (bev.y_max - bev.y_min)
    gy = (points[..., 0] - bev.x_min) / (bev.x_max - bev.x_min)
    grid = torch.stack([gx, gy], dim=-1)[:, None] * 2 - 1
    return grid, (grid.abs() <= 1).all(dim=-1)


class PositionGuidedCrossAttention(nn.Module):
    """Deformable cross-attention of queries (B, M, C) on feature maps around their reference points.

    Each query has G reference points (G = 1 at a planning step, T in the NAR ablation); around each,
    K sampling points at learned 3D offsets are projected into the V views (cameras, or the one BEV
    grid), sampled bilinearly, averaged over the views that see them, and summed with learned
    per-head weights (softmax over the G K samples).
    """

    def __init__(self, channels: int, heads: int, points: int):
        super().__init__()
        self.heads, self.points = heads, points
        self.offsets = nn.Linear(channels, points * 3)
        self.weights = nn.Linear(channels, heads * points)
        self.value = nn.Linear(channels, channels)
        self.out = nn.Linear(channels, channels)
        # start from a 1 m ring of samples around the reference point (as Deformable DETR starts from a ring)
        nn.init.zeros_(self.offsets.weight)
        angle = torch.arange(points) * (2 * math.pi / points)
        with torch.no_grad():
            self.offsets.bias.copy_(torch.stack([angle.cos(), angle.sin(), torch.zeros(points)], -1).flatten())

    def forward(self, Q_traj: torch.Tensor, Q_pos: torch.Tensor, references: torch.Tensor, maps: torch.Tensor,
                project: Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
        """Q_traj (B, M, C), Q_pos (B, M, G, C), references (B, M, G, 3) ego points, maps (B, V, C, h, w)."""
        B, M, G, _ = references.shape
        C, K, H = Q_traj.shape[-1], self.points, self.heads
        q = Q_traj[:, :, None] + Q_pos
        samples = references[:, :, :, None] + self.offsets(q).view(B, M, G, K, 3)
        grid, visible = project(samples.view(B, M * G * K, 3))  # (B, V, S, 2), (B, V, S)
        V = maps.shape[1]
        sampled = F.grid_sample(maps.flatten(0, 1), grid.flatten(0, 1)[:, :, None], align_corners=False)
        sampled = sampled.view(B, V, C, M * G * K)
        seen = visible[:, :, None].to(sampled.dtype)
        # the mean over the views that see a sample (DETR3D); a sample no view sees reads zeros
        features = ((sampled * seen).sum(1) / seen.sum(1).clamp(min=1)).transpose(1, 2)  # (B, S, C)
        values = self.value(features).view(B, M, G * K, H, C // H)
        weights = self.weights(q).view(B, M, G, H, K).transpose(3, 4).reshape(B, M, G * K, H).softmax(dim=2)
        return self.out((weights[..., None] * values).sum(2).reshape(B, M, C))


class DistanceAwareAgentCrossAttention(nn.Module):
    """Q_traj attends, per mode, to its own distance-aware agent features F_AgRel (QCNet / SIMPL style)."""

    def __init__(self, config: VeteranADConfig):
        super().__init__()
        C = config.channels
        self.heads = config.heads
        self.guided = config.planning.position_guided_perception
        self.position_scale = config.position_scale
        if self.guided:
            self.distance_mlp = MLP(3, C, C)  # -> F_DisRel
        self.query = nn.Linear(C, C)
        # the key / value projection of F_AgRel = Concat(Q_traj, F_agent, F_DisRel), which also aligns its 3 C
        # channels to C, is a Linear on the concatenation: kept as its three blocks, so that Q_traj and F_agent
        # are projected once per mode / agent instead of once per (mode, agent) pair
        self.key_value_traj = nn.Linear(C, 2 * C)
        self.key_value_agent = nn.Linear(C, 2 * C, bias=False)
        if self.guided:
            self.key_value_distance = nn.Linear(C, 2 * C, bias=False)
        self.out = nn.Linear(C, C)

    def forward(self, Q_traj: torch.Tensor, P_t: torch.Tensor | None, F_agent: torch.Tensor, agent_xy: torch.Tensor
                ) -> torch.Tensor:
        """Q_traj (B, M, C), P_t (B, M, G, 3) guiding points, F_agent (B, A, C), agent_xy (B, A, 2).

        Each mode attends over its G x A (guiding point, agent) pairs: A agents at a planning step, each
        agent once per guiding point in the NAR ablation.
        """
        B, M, C = Q_traj.shape
        H = self.heads
        key_value = self.key_value_traj(Q_traj)[:, :, None, None] + self.key_value_agent(F_agent)[:, None, None]
        if self.guided:
            d = agent_xy[:, None, None] - P_t[..., None, :2]  # (B, M, G, A, 2)
            cos, sin = torch.cos(P_t[..., 2:]), torch.sin(P_t[..., 2:])  # (B, M, G, 1): broadcast over agents
            # the agent as seen from the guiding pose: ahead / beside, and how far
            local = torch.stack([cos * d[..., 0] + sin * d[..., 1], cos * d[..., 1] - sin * d[..., 0]], dim=-1)
            distance = torch.sqrt((local ** 2).sum(-1, keepdim=True) + 1e-6)
            F_DisRel = self.distance_mlp(torch.cat([local, distance], -1) / self.position_scale)
            key_value = key_value + self.key_value_distance(F_DisRel)  # (B, M, G, A, 2 C)
        key, value = key_value.view(B, M, -1, 2, H, C // H).unbind(dim=3)  # (B, M, G A, H, C / H) each
        query = self.query(Q_traj).view(B, M, 1, H, C // H)
        weights = ((query * key).sum(-1) / math.sqrt(C // H)).softmax(dim=2)  # (B, M, G A, H)
        return self.out((weights[..., None] * value).sum(2).reshape(B, M, C))


class PlanningAwarePerception(nn.Module):
    """One perception step: image, BEV and agent cross-attention at the guiding points, then an FFN.

    Post-norm residual blocks (DETR decoder style).  Each attention can be switched off (the paper's
    attention ablation); its LayerNorm then is not built either.
    """

    def __init__(self, config: VeteranADConfig):
        super().__init__()
        p, C = config.planning, config.channels
        self.guided = p.position_guided_perception
        self.position_scale, self.reference_height, self.bev = config.position_scale, p.reference_height, config.bev

        def attention():
            if self.guided:
                return PositionGuidedCrossAttention(C, config.heads, p.sampling_points)
            return nn.MultiheadAttention(C, config.heads, dropout=0.0, batch_first=True)

        if self.guided:
            self.pose_embed = MLP(4, C, C)
        self.image_attention = attention() if p.image_attention else None
        self.bev_attention = attention() if p.bev_attention else None
        self.agent_attention = DistanceAwareAgentCrossAttention(config) if p.agent_attention else None
        if p.image_attention and not self.guided:
            self.ray_embed = nn.Linear(3, C)  # image token positions: the direction of its ray (PETR)
        self.norms = nn.ModuleDict({name: nn.LayerNorm(C) for name in ("image", "bev", "agent")
                                    if getattr(p, f"{name}_attention")})
        self.ffn = MLP(C, config.ffn_channels, C)
        self.ffn_norm = nn.LayerNorm(C)

    def forward(self, Q_traj: torch.Tensor, P_t: torch.Tensor, scene: Scene) -> torch.Tensor:
        """Q_traj (B, M, C), guiding points P_t (B, M, G, 3) as (x, y, heading) -> Q_traj (B, M, C)."""
        guide = self.guide(P_t) if self.guided else None
        if self.image_attention is not None:
            Q_traj = self.norms["image"](Q_traj + self.image_cross_attention(Q_traj, guide, scene))
        if self.bev_attention is not None:
            Q_traj = self.norms["bev"](Q_traj + self.bev_cross_attention(Q_traj, guide, scene))
        if self.agent_attention is not None:
            out = self.agent_attention(Q_traj, P_t if self.guided else None, scene.F_agent, scene.agent_xy)
            Q_traj = self.norms["agent"](Q_traj + out)
        return self.ffn_norm(Q_traj + self.ffn(Q_traj))

    def image_cross_attention(self, Q_traj: torch.Tensor, guide: tuple | None, scene: Scene) -> torch.Tensor:
        if self.guided:
            return self.image_attention(Q_traj, *guide, scene.F_img,
                                        lambda points: project_to_cameras(points, scene.ego_to_pixel, scene.image_hw))
        tokens = scene.F_img.permute(0, 1, 3, 4, 2).flatten(1, 3)  # (B, N h w, C)
        _, rays = pixel_rays(scene.intrinsics, scene.camera_to_ego, *scene.F_img.shape[-2:], scene.image_hw)
        keys = tokens + self.ray_embed(F.normalize(rays, dim=-1).flatten(1, 3))
        return self.image_attention(Q_traj, keys, tokens, need_weights=False)[0]

    def bev_cross_attention(self, Q_traj: torch.Tensor, guide: tuple | None, scene: Scene) -> torch.Tensor:
        if self.guided:
            return self.bev_attention(Q_traj, *guide, scene.F_BEV[:, None],
                                      lambda points: project_to_bev(points, self.bev))
        return self.bev_attention(Q_traj, scene.bev_tokens, scene.bev_tokens, need_weights=False)[0]

    def guide(self, P_t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Guiding points -> their query embedding Q_pos (B, M, G, C) and 3D reference points (B, M, G, 3)."""
        Q_pos = self.pose_embed(pose_features(P_t, self.position_scale))
        references = torch.cat([P_t[..., :2], torch.full_like(P_t[..., :1], self.reference_height)], dim=-1)
        return Q_pos, references
