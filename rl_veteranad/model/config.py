"""VeteranAD's knobs (configs/model/*.yaml), one dataclass per paper section.

Every field must be given in the YAML, so a config file is the whole description
of a model and a checkpoint's ``config`` rebuilds it.  The defaults are of
fields added later (``loss.lambda_depth``, ``loss.classification``,
``loss.lambda_heatmap``, ``loss.bev_class_weights``, ``lss.depth_spacing``,
``lss.pooling``, ``lss.sample_heights``, ``bev.label_upsampling``,
``agents.query_init``), at configs/model/tiny.yaml's values, the recommended
ones; a checkpoint's saved config written before a field existed loads with
PREDATING_VALUES instead, what it was built and trained with
(``checkpoint_model_config``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import torch

from rl_veteranad.common.config import ConfigError, load_config, merge

PLAN_FIELDS = 3  # a plan pose is (x, y, heading) in the ego frame
EGO_STATUS_FIELDS = 6  # speed, acceleration, yaw rate, command one-hot left / straight / right
BOX_FIELDS = 8  # x, y, heading, length, width, vx, vy, valid: the rows of the env's agent_boxes


@dataclass(frozen=True)
class CamerasConfig:
    """The rig the model is built for; every batch is checked against it."""

    num: int
    height: int
    width: int


@dataclass(frozen=True)
class EncoderConfig:
    """ResNet image encoder."""

    depth: Literal[18, 34]
    base_channels: int  # stage widths are base, 2 base, 4 base, 8 base (64 in the original ResNet)
    num_stages: Literal[2, 3, 4]  # F_img comes at the stride of the second-to-last stage used


@dataclass(frozen=True)
class BEVConfig:
    """The model's BEV grid and the label grid the segmentation is scored on (same extent)."""

    x_min: float
    x_max: float
    y_min: float
    y_max: float
    resolution: float  # [m] of F_BEV cells
    label_resolution: float  # [m] of the bev_semantics label; bev_logits are upsampled to it
    classes: int
    # how the logits reach the finer label grid: bilinear upsampling of one prediction per F_BEV cell, or one
    # prediction per label cell inside it ("subcells": the head's MLP gives (resolution / label_resolution)^2
    # logits per class, laid out by pixel shuffle), so that a 2 m cell can tell a 1 m lane marking from the road
    # beside it
    label_upsampling: Literal["bilinear", "subcells"] = "bilinear"


@dataclass(frozen=True)
class LSSConfig:
    """Lift-splat image-to-BEV."""

    depth_min: float  # [m] along the optical axis, first depth bin centre
    depth_max: float  # [m] last depth bin centre
    depth_bins: int
    z_min: float  # [m] frustum points outside [z_min, z_max) above the ground are not splatted (pooling: splat)
    z_max: float
    context_channels: int
    blocks: int  # residual blocks on F_BEV after the pooling
    # bin centres evenly spaced in depth, or in log depth (a constant relative step: as fine near as far in
    # AbsRel)
    depth_spacing: Literal["linear", "log"] = "log"
    # how the lifted features (depth distribution x context) reach F_BEV: LSS's splat of every frustum point into
    # the cell it falls in, or the cells' own sample: each cell's column, at sample_heights above the ground,
    # projected into the cameras, the context read there bilinearly and weighted by the depth distribution's
    # probability at that point's depth (LSS evaluated at the cells instead of at the pixels, as FB-BEV's
    # depth-aware backward projection: every cell a camera sees gets features)
    pooling: Literal["splat", "sample"] = "sample"
    sample_heights: tuple[float, ...] = (0.0, 0.5, 1.0, 1.5)  # [m] above the ground, for pooling: sample

    def depth_index(self, depth: torch.Tensor) -> torch.Tensor:
        """Depths [m] -> their position on the bin axis: 0 at the first centre, 1 at the second, ... (linear in
        depth or in log depth between centres, as the spacing)."""
        if self.depth_bins == 1:
            return torch.zeros_like(depth)
        if self.depth_spacing == "log":
            step = math.log(self.depth_max / self.depth_min) / (self.depth_bins - 1)
            return torch.log(depth.clamp(min=1e-3) / self.depth_min) / step
        return (depth - self.depth_min) / ((self.depth_max - self.depth_min) / (self.depth_bins - 1))

    def depth_centres(self) -> torch.Tensor:
        """(depth_bins,) the depth bin centres [m] from depth_min to depth_max, ``depth_spacing`` apart."""
        if self.depth_spacing == "log":
            return torch.logspace(math.log10(self.depth_min), math.log10(self.depth_max), self.depth_bins)
        return torch.linspace(self.depth_min, self.depth_max, self.depth_bins)


@dataclass(frozen=True)
class AgentsConfig:
    """Agent queries decoded from F_BEV by Transformer blocks."""

    queries: int
    blocks: int
    # where the queries start: learned embeddings (DETR), or the F_BEV cells at the highest peaks of an agent-centre
    # heatmap, each box an offset from its cell (CenterPoint's heatmap, TransFusion's query initialization)
    query_init: Literal["learned", "heatmap_peaks"] = "heatmap_peaks"


@dataclass(frozen=True)
class PlanningConfig:
    """Planning-aware holistic perception + localized autoregressive trajectory planning, and their ablations."""

    modes: int  # M
    steps: int  # T
    decoding: Literal["ar", "nar"]
    position_guided_perception: bool
    position_guided_planning: bool
    image_attention: bool
    bev_attention: bool
    agent_attention: bool
    sampling_points: int  # deformable samples around each guiding point
    reference_height: float  # [m] z at which the guiding points (x, y on the ground plan) are projected


@dataclass(frozen=True)
class LossConfig:
    """L_total = lambda_bev L_BEV + lambda_agent L_agent + lambda_reg L_reg + lambda_cls L_cls (paper lambda_1..4)."""

    lambda_bev: float
    lambda_agent: float
    lambda_reg: float
    lambda_cls: float
    focal_alpha: float
    focal_gamma: float
    # LSS's depth distribution against the rendered depth (BEVDepth); 0 switches it off
    lambda_depth: float = 1.0
    # L_cls: the paper's sigmoid focal loss on S_f, or a softmax cross-entropy over the M modes (the closest mode
    # the class)
    classification: Literal["focal", "cross_entropy"] = "cross_entropy"
    # the agent-centre heatmap of agents.query_init heatmap_peaks: CenterNet's penalty-reduced focal loss against a
    # Gaussian around each agent's centre cell (0 where the queries are learned)
    lambda_heatmap: float = 1.0
    # L_BEV's cross-entropy weight of each class (bev.classes of them): vehicles are under 1 % of the cells, and
    # unweighted they are never predicted; empty: all 1
    bev_class_weights: tuple[float, ...] = (1.0, 1.0, 1.0, 3.0)


@dataclass(frozen=True)
class VeteranADConfig:
    cameras: CamerasConfig
    encoder: EncoderConfig
    bev: BEVConfig
    lss: LSSConfig
    agents: AgentsConfig
    planning: PlanningConfig
    loss: LossConfig
    channels: int  # C
    heads: int
    ffn_channels: int
    position_scale: float  # [m] positions enter and leave the MLPs divided by this, so they work at O(1)
    speed_scale: float  # [m/s] likewise for speeds

    def __post_init__(self):
        positive = {
            "cameras.num": self.cameras.num, "cameras.height": self.cameras.height,
            "cameras.width": self.cameras.width, "encoder.base_channels": self.encoder.base_channels,
            "bev.resolution": self.bev.resolution, "bev.label_resolution": self.bev.label_resolution,
            "bev.classes": self.bev.classes, "lss.depth_bins": self.lss.depth_bins,
            "lss.context_channels": self.lss.context_channels, "agents.queries": self.agents.queries,
            "planning.modes": self.planning.modes, "planning.steps": self.planning.steps,
            "planning.sampling_points": self.planning.sampling_points, "channels": self.channels,
            "heads": self.heads, "ffn_channels": self.ffn_channels, "position_scale": self.position_scale,
            "speed_scale": self.speed_scale, "lss.depth_min": self.lss.depth_min,
        }
        for key, value in positive.items():
            if value <= 0:
                raise ConfigError(f"config key '{key}' must be > 0, got {value}")
        if self.channels % self.heads:
            raise ConfigError(f"channels ({self.channels}) must be divisible by heads ({self.heads})")
        if self.lss.depth_max <= self.lss.depth_min or self.lss.z_max <= self.lss.z_min:
            raise ConfigError("lss needs depth_min < depth_max and z_min < z_max")
        bev = self.bev
        for lo, hi, axis in ((bev.x_min, bev.x_max, "x"), (bev.y_min, bev.y_max, "y")):
            for res, key in ((bev.resolution, "resolution"), (bev.label_resolution, "label_resolution")):
                cells = (hi - lo) / res
                if hi <= lo or abs(cells - round(cells)) > 1e-6:
                    raise ConfigError(f"bev {axis} extent [{lo}, {hi}] must be a positive whole number of "
                                      f"bev.{key} = {res} m cells")
        if (self.agents.query_init == "heatmap_peaks") != (self.loss.lambda_heatmap > 0):
            raise ConfigError(f"agents.query_init {self.agents.query_init} with loss.lambda_heatmap "
                              f"{self.loss.lambda_heatmap}: the heatmap the queries start from is trained only with "
                              "lambda_heatmap > 0, and exists only for query_init heatmap_peaks; set both or neither")
        if self.lss.pooling == "sample" and not self.lss.sample_heights:
            raise ConfigError("lss.pooling sample needs lss.sample_heights, the heights [m] of each cell's column "
                              "points (e.g. [0.0, 0.5, 1.0, 1.5])")
        weights = self.loss.bev_class_weights
        if weights and (len(weights) != bev.classes or min(weights) <= 0):
            raise ConfigError(f"loss.bev_class_weights must be {bev.classes} positive numbers (one per bev class) "
                              f"or empty, got {list(weights)}")
        factor = bev.resolution / bev.label_resolution
        if factor < 1 or abs(factor - round(factor)) > 1e-6:
            raise ConfigError(f"bev.resolution ({bev.resolution} m) must be a whole multiple of bev.label_resolution "
                              f"({bev.label_resolution} m): the logits are upsampled to the labels")

    @property
    def bev_shape(self) -> tuple[int, int]:
        """(X, Y) cells of F_BEV; the first axis runs along ego x, as the bev_semantics label."""
        b = self.bev
        return round((b.x_max - b.x_min) / b.resolution), round((b.y_max - b.y_min) / b.resolution)

    @property
    def feature_stride(self) -> int:
        """Image pixels per F_img cell: the stem's 4, then 2 per stage after the first, up to the second-to-last."""
        return 4 * 2 ** (self.encoder.num_stages - 2)

    @property
    def label_shape(self) -> tuple[int, int]:
        b = self.bev
        return round((b.x_max - b.x_min) / b.label_resolution), round((b.y_max - b.y_min) / b.label_resolution)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def load_model_config(config: str | Path | dict | VeteranADConfig) -> VeteranADConfig:
    """A model config from a name under configs/model ("tiny", "paper"), a YAML path, or a plain mapping."""
    return load_config(VeteranADConfig, config, "model")


# the fields added after the first checkpoints, at what a checkpoint whose saved config predates each was built and
# trained with; the dataclass defaults are tiny.yaml's, which such a checkpoint must not take
PREDATING_VALUES = {
    "bev": {"label_upsampling": "bilinear"},
    "lss": {"depth_spacing": "linear", "pooling": "splat", "sample_heights": [0.0, 0.5, 1.0, 1.5]},
    "agents": {"query_init": "learned"},
    "loss": {"lambda_depth": 0.0, "classification": "focal", "lambda_heatmap": 0.0, "bev_class_weights": []},
}


def checkpoint_model_config(saved: dict) -> VeteranADConfig:
    """A checkpoint's saved model config, a field it lacks at its PREDATING_VALUES value: the model it holds."""
    return load_model_config(merge(PREDATING_VALUES, saved, strict=False))
