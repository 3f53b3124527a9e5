"""Localized autoregressive trajectory planning (paper Sec. "Localized autoregressive trajectory planning").

Q_traj (M, C) starts from the M anchored trajectories and the ego status.  For t = 1..T:

    P_t     = A_t + (P_f,t-1 - A_t-1)                 the guiding point: the anchor, moved by the refinement so far
    Q_traj  = MLN(Q_traj | P_t, P_t - P_f,t-1)         motion-aware layer norm moves the queries from t-1 to t
    Q_traj  = PlanningAwarePerception(Q_traj, P_t)     perceive along the plan, at P_t
    P_ft    = P_t + dP_ft,   dP_ft = MLP(Q_traj)

and at t = T the classification score S_f = MLP(Q_traj).  Carrying the refined
point into the next guiding point is what makes the decoding autoregressive in
space as well as through Q_traj: step t perceives where the plan, as refined up
to t - 1, actually goes.

Ablations: ``decoding: nar`` perceives once at all T anchor points and predicts
all offsets at once (no MLN); ``position_guided_planning: false`` regresses the
points P_ft themselves instead of offsets from the guiding points (which still
follow the plan as above).
"""

from __future__ import annotations

import torch
from torch import nn

from rl_veteranad.model.config import EGO_STATUS_FIELDS, PLAN_FIELDS, VeteranADConfig
from rl_veteranad.model.heads import MLP
from rl_veteranad.model.perception import PlanningAwarePerception, Scene, pose_features


class MotionAwareLayerNorm(nn.Module):
    """StreamPETR's MLN: LayerNorm whose scale and shift are predicted from the motion."""

    def __init__(self, channels: int, motion_dim: int):
        super().__init__()
        self.norm = nn.LayerNorm(channels, elementwise_affine=False)
        self.modulation = MLP(motion_dim, channels, 2 * channels)

    def forward(self, Q_traj: torch.Tensor, motion: torch.Tensor) -> torch.Tensor:
        gamma, beta = self.modulation(motion).chunk(2, dim=-1)
        return self.norm(Q_traj) * (1 + gamma) + beta


class TrajectoryPlanner(nn.Module):
    def __init__(self, config: VeteranADConfig):
        super().__init__()
        p, C = config.planning, config.channels
        self.T, self.autoregressive = p.steps, p.decoding == "ar"
        self.position_guided_planning = p.position_guided_planning
        self.position_scale = config.position_scale
        self.anchor_embed = MLP(p.steps * 4, C, C)
        self.ego_embed = MLP(EGO_STATUS_FIELDS, C, C)
        # the ego status at O(1): speed in speed_scale units; acceleration, yaw rate and command are already
        speed = config.speed_scale
        self.register_buffer("ego_scale", torch.tensor([speed, 1.0, 1.0, 1.0, 1.0, 1.0]), persistent=False)
        # directly regressed points (ablation) leave the MLP in position_scale units, offsets in metres
        s = config.position_scale
        self.register_buffer("point_unit", torch.tensor([s, s, 1.0]), persistent=False)
        if self.autoregressive:
            self.motion_norm = MotionAwareLayerNorm(C, 8)
        self.perception = PlanningAwarePerception(config)
        self.offset_head = MLP(C, C, PLAN_FIELDS * (1 if self.autoregressive else p.steps))
        self.score_head = MLP(C, C, 1)

    def forward(self, anchors: torch.Tensor, ego_status: torch.Tensor, scene: Scene
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """anchors (M, T, 3), ego_status (B, 6) -> P_f (B, M, T, 3), S_f (B, M) logits, Q_traj (B, M, C)."""
        B = ego_status.shape[0]
        A = anchors.expand(B, -1, -1, -1)
        Q_traj = (self.anchor_embed(pose_features(A, self.position_scale).flatten(2))
                  + self.ego_embed(ego_status / self.ego_scale)[:, None])
        if self.autoregressive:
            P_f, Q_traj = self._autoregressive(Q_traj, A, scene)
        else:
            Q_traj = self.perception(Q_traj, A, scene)
            P_f = self._points(A, self.offset_head(Q_traj).view(A.shape))
        return P_f, self.score_head(Q_traj).squeeze(-1), Q_traj

    def _autoregressive(self, Q_traj: torch.Tensor, A: torch.Tensor, scene: Scene
                        ) -> tuple[torch.Tensor, torch.Tensor]:
        P_ft = torch.zeros_like(A[:, :, 0])  # P_f,0: the ego now, at the ego frame's origin
        A_prev = torch.zeros_like(P_ft)
        P_f = []
        for t in range(self.T):
            P_t = A[:, :, t] + (P_ft - A_prev)
            motion = torch.cat([pose_features(P_t, self.position_scale),
                                pose_features(P_t - P_ft, self.position_scale)], dim=-1)
            Q_traj = self.motion_norm(Q_traj, motion)
            Q_traj = self.perception(Q_traj, P_t[:, :, None], scene)
            P_ft = self._points(P_t, self.offset_head(Q_traj))
            P_f.append(P_ft)
            A_prev = A[:, :, t]
        return torch.stack(P_f, dim=2), Q_traj

    def _points(self, P_t: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        return P_t + out if self.position_guided_planning else out * self.point_unit
