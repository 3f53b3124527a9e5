"""The MLP decoders: BEV segmentation, agent boxes; the planner's offset and score heads are plain MLPs."""

from __future__ import annotations

from itertools import pairwise

import torch
import torch.nn.functional as F
from torch import nn

from rl_veteranad.model.config import BOX_FIELDS, VeteranADConfig

DETECTION_THRESHOLD = 0.5  # a query whose validity probability exceeds it is a detected agent


class MLP(nn.Sequential):
    """Linear layers of the given widths with ``activation`` between them (none after the last): every MLP of the
    planners and of the PPO heads."""

    def __init__(self, *widths: int, activation: type[nn.Module] = nn.ReLU):
        layers = []
        for k, (a, b) in enumerate(pairwise(widths)):
            layers += [nn.Linear(a, b)] + ([activation()] if k < len(widths) - 2 else [])
        super().__init__(*layers)


class BEVSegmentationHead(nn.Module):
    """Per-cell MLP on F_BEV; where F_BEV is coarser than the label grid, its logits are upsampled bilinearly, or
    (``bev.label_upsampling: subcells``) the MLP predicts every label cell inside its F_BEV cell."""

    def __init__(self, config: VeteranADConfig):
        super().__init__()
        bev = config.bev
        self.subcells = round(bev.resolution / bev.label_resolution) if bev.label_upsampling == "subcells" else 1
        self.mlp = MLP(config.channels, config.channels, bev.classes * self.subcells ** 2)
        self.label_shape = config.label_shape

    def forward(self, F_BEV: torch.Tensor) -> torch.Tensor:
        """F_BEV (B, C, X, Y) -> logits (B, classes, X_label, Y_label)."""
        logits = self.mlp(F_BEV.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)
        if self.subcells > 1:
            logits = F.pixel_shuffle(logits, self.subcells)
        if logits.shape[-2:] != self.label_shape:
            logits = F.interpolate(logits, size=self.label_shape, mode="bilinear", align_corners=False)
        return logits


class BoxHead(nn.Module):
    """F_agent -> boxes laid out as the env's agent_boxes rows, and a validity logit per query.

    Rows: x, y, heading, length, width, vx, vy (ego frame, m, rad, m/s), then the validity probability.  Queries
    with a reference position (their BEV cell) predict x, y as an offset from it, in cells.
    """

    def __init__(self, config: VeteranADConfig):
        super().__init__()
        self.mlp = MLP(config.channels, config.channels, BOX_FIELDS)
        p, v = config.position_scale, config.speed_scale
        self.register_buffer("scale", torch.tensor([p, p, 1.0, 1.0, 1.0, v, v]), persistent=False)
        self.cell_size = config.bev.resolution

    def forward(self, F_agent: torch.Tensor, reference_xy: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """F_agent (B, Q, C), reference_xy (B, Q, 2) or None -> boxes (B, Q, 8), validity logits (B, Q)."""
        out = self.mlp(F_agent)
        logits = out[..., -1]
        if reference_xy is None:
            fields = out[..., :-1] * self.scale
        else:
            fields = torch.cat([reference_xy + out[..., :2] * self.cell_size, out[..., 2:-1] * self.scale[2:]], -1)
        return torch.cat([fields, torch.sigmoid(logits)[..., None]], dim=-1), logits
