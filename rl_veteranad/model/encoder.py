"""Image encoding (paper Sec. "Image encoding").

    F_img   = ImageEncoder(I)                                 ResNet + neck
    F_BEV   = ImageToBEV(F_img)                               LSS with the rig's calibration (splatted, or
                                                              sampled at the BEV cells: lss.pooling)
    F_agent = Transformer(Q = F_agent, K, V = F_BEV)          agent queries over BEV tokens (learned, or
                                                              started at agent-heatmap peaks: agents.query_init)

Normalization is GroupNorm, not ResNet's BatchNorm: the model is fine-tuned by
PPO, where the same weights must give the same output in the rollout and in
the update whatever the batch is (batch statistics would make the importance
ratio differ from 1 before any update).  Nothing is pretrained (no torchvision).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from rl_veteranad.model.config import VeteranADConfig
from rl_veteranad.model.geometry import camera_projection, cell_centres, pixel_rays, project_with_depth
from rl_veteranad.model.heads import MLP, BoxHead

STAGE_BLOCKS = {18: (2, 2, 2, 2), 34: (3, 4, 6, 3)}
HEATMAP_PRIOR_LOGIT = -math.log((1 - 0.1) / 0.1)  # CenterNet's start: every cell an agent centre with p = 0.1


def norm(channels: int) -> nn.GroupNorm:
    # groups of 4 channels for narrow layers, 32 groups (GroupNorm's default) once wide enough
    return nn.GroupNorm(min(32, max(1, channels // 4)), channels)


class BasicBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.norm1 = norm(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.norm2 = norm(c_out)
        self.shortcut = (nn.Identity() if stride == 1 and c_in == c_out else
                         nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), norm(c_out)))

    def forward(self, x):
        y = F.relu(self.norm1(self.conv1(x)))
        return F.relu(self.norm2(self.conv2(y)) + self.shortcut(x))


class ImageEncoder(nn.Module):
    """ResNet-18/34 stages, then an LSS-style neck that upsamples the last stage onto the one before it."""

    def __init__(self, config: VeteranADConfig):
        super().__init__()
        c = config.encoder.base_channels
        self.stem = nn.Sequential(nn.Conv2d(3, c, 7, 2, 3, bias=False), norm(c), nn.ReLU(), nn.MaxPool2d(3, 2, 1))
        widths = [c * 2 ** k for k in range(config.encoder.num_stages)]
        stages, c_in = [], c
        for k, (width, blocks) in enumerate(zip(widths, STAGE_BLOCKS[config.encoder.depth])):
            stride = 1 if k == 0 else 2
            stages.append(nn.Sequential(*[BasicBlock(c_in if b == 0 else width, width, stride if b == 0 else 1)
                                          for b in range(blocks)]))
            c_in = width
        self.stages = nn.ModuleList(stages)
        self.neck = nn.Sequential(nn.Conv2d(widths[-2] + widths[-1], config.channels, 1, bias=False),
                                  norm(config.channels), nn.ReLU())

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """images (B, N, 3, H, W) in [0, 255] -> F_img (B, N, C, h, w)."""
        B, N = images.shape[:2]
        # centred on mid-grey so that the stem sees O(1) inputs; channels-last runs the CPU convolutions
        # and max pooling markedly faster (and suits GPU tensor cores)
        x = (images.flatten(0, 1).float() / 255.0 - 0.5).contiguous(memory_format=torch.channels_last)
        x = self.stem(x)
        features = []
        for stage in self.stages:
            x = stage(x)
            features.append(x)
        coarse, fine = features[-1], features[-2]
        coarse = F.interpolate(coarse, size=fine.shape[-2:], mode="bilinear", align_corners=False)
        F_img = self.neck(torch.cat([fine, coarse], dim=1))
        return F_img.unflatten(0, (B, N))


def one_rig(intrinsics: torch.Tensor, camera_to_ego: torch.Tensor) -> bool:
    """Whether every sample of the batch (B, N, 3, 3), (B, N, 4, 4) has the same calibration (the rule)."""
    return bool((intrinsics == intrinsics[:1]).all() and (camera_to_ego == camera_to_ego[:1]).all())


class ImageToBEV(nn.Module):
    """Lift-Splat-Shoot: a depth distribution per pixel times its context feature, summed into BEV cells.

    Which BEV cell each (camera, depth bin, pixel) frustum point falls into depends only on the
    calibration, so it is computed once per rig and cached, keyed by the calibration tensors (``per_rig``).

    ``lss.pooling: sample`` pools the other way round (FB-BEV's depth-aware backward projection): each BEV
    cell's column, at ``lss.sample_heights``, is projected into the cameras, and the context there is summed,
    weighted by the depth distribution's probability at the point's depth.  The splat's frustum points thin out
    with distance (9 x 16 feature rays per camera leave two thirds of the road 20-40 m ahead without a single
    point); the sample reaches every cell a camera sees.  Which points each camera sees, where, and at which
    depth, is again the rig's alone and cached: only those are sampled.
    """

    def __init__(self, config: VeteranADConfig):
        super().__init__()
        lss, bev = config.lss, config.bev
        self.bev, self.lss, self.stride = bev, lss, config.feature_stride
        self.X, self.Y = config.bev_shape
        self.D, self.C_ctx = lss.depth_bins, lss.context_channels
        self.register_buffer("depths", lss.depth_centres(), persistent=False)
        self.depth_net = nn.Conv2d(config.channels, self.D + self.C_ctx, 1)
        self.bev_encoder = nn.Sequential(
            nn.Conv2d(self.C_ctx, config.channels, 1, bias=False), norm(config.channels), nn.ReLU(),
            *[BasicBlock(config.channels, config.channels) for _ in range(lss.blocks)])
        # learned cell positions: cells no camera sees (behind the ego) would otherwise all look alike, and the
        # attentions that read F_BEV as a set of tokens need to know where each token lies
        self.bev_pos = nn.Parameter(torch.randn(config.channels, self.X, self.Y) * 0.02)
        self._cache: dict[str, tuple] = {}  # per_rig's
        if lss.pooling == "sample":
            xy = cell_centres(bev, bev.resolution)[:, :, None].expand(-1, -1, len(lss.sample_heights), -1)
            z = torch.tensor(lss.sample_heights, dtype=torch.float32).expand(*xy.shape[:3])
            self.register_buffer("column_points", torch.cat([xy, z[..., None]], -1).flatten(0, 2),
                                 persistent=False)  # (X Y Z, 3) ego points, cell by cell

    def forward(self, F_img: torch.Tensor, intrinsics: torch.Tensor, camera_to_ego: torch.Tensor,
                image_hw: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
        """F_img (B, N, C, h, w) -> F_BEV (B, C, X, Y) (X runs along ego x, Y along ego y) and the depth logits
        (B, N, D, h, w) over the bin centres ``depths`` (what the depth loss supervises)."""
        out = self.depth_net(F_img.flatten(0, 1))
        views = F_img.shape[:2]  # (B, N)
        depth, context = out[:, : self.D].softmax(dim=1).unflatten(0, views), out[:, self.D:].unflatten(0, views)
        pool = self.sample if self.lss.pooling == "sample" else self.splat
        F_BEV = self.bev_encoder(pool(depth, context, intrinsics, camera_to_ego, image_hw)) + self.bev_pos
        return F_BEV, out[:, : self.D].unflatten(0, views)

    def sample(self, depth: torch.Tensor, context: torch.Tensor, intrinsics: torch.Tensor,
               camera_to_ego: torch.Tensor, image_hw: tuple[int, int]) -> torch.Tensor:
        """depth (B, N, D, h, w) probabilities, context (B, N, C_ctx, h, w) -> (B, C_ctx, X, Y): per cell, the sum
        over its column's points and the cameras that see them of p(the point's depth | its pixel) x context."""
        if not one_rig(intrinsics, camera_to_ego):  # each sample with its own rig's plan, not cached
            return torch.cat([self.pool_sampled(depth[b:b + 1], context[b:b + 1],
                                                self._sample_plan(intrinsics[b], camera_to_ego[b], image_hw))
                              for b in range(depth.shape[0])])
        K, E = intrinsics[0], camera_to_ego[0]
        return self.pool_sampled(depth, context, self.per_rig("sample", K, E, (tuple(image_hw), K.device),
                                                              lambda: self._sample_plan(K, E, image_hw)))

    def pool_sampled(self, depth: torch.Tensor, context: torch.Tensor, plan: list[tuple]) -> torch.Tensor:
        """sample() with one rig's plan for the whole batch."""
        B = depth.shape[0]
        pooled = context.new_zeros(B, context.shape[2], self.X * self.Y)
        for camera, (grid, volume_grid, cells) in enumerate(plan):
            features = F.grid_sample(context[:, camera], grid.expand(B, -1, -1, -1), align_corners=False)[..., 0]
            probability = F.grid_sample(depth[:, camera, None], volume_grid.expand(B, -1, -1, -1, -1),
                                        align_corners=False).view(B, 1, -1)
            pooled.index_add_(2, cells, features * probability)
        return pooled.view(B, -1, self.X, self.Y)

    def _sample_plan(self, K: torch.Tensor, E: torch.Tensor, image_hw: tuple[int, int]) -> list[tuple]:
        """Per camera of the rig (N, 3, 3), (N, 4, 4): where its visible column points are, as grid_sample grids
        on F_img (1, S_n, 1, 2) and on the depth x pixel volume (1, S_n, 1, 1, 3), and their cells (S_n,)."""
        grid, z, visible = project_with_depth(self.column_points[None], camera_projection(K[None], E[None]), image_hw)
        position = self.lss.depth_index(z[0])  # (N, S) on the bin axis; over half a bin beyond the ends: unsampled
        keep = visible[0] & (position > -0.5) & (position < self.D - 0.5)
        # the depth axis as grid_sample's third coordinate (align_corners=False: bin k's centre at (k + 0.5) / D):
        # trilinear in the depth x pixel volume reads 8 values per point, not all D bins
        bin_axis = (position + 0.5) / self.D * 2 - 1
        plan = []
        for camera in range(len(K)):
            points = keep[camera].nonzero()[:, 0]
            camera_grid = grid[0, camera, points]
            plan.append((camera_grid[None, :, None], torch.cat([camera_grid, bin_axis[camera, points, None]], -1)
                         .view(1, -1, 1, 1, 3), torch.div(points, len(self.lss.sample_heights), rounding_mode="floor")))
        return plan

    def per_rig(self, name: str, K: torch.Tensor, E: torch.Tensor, key: tuple, compute):
        """``compute()`` for the rig K (N, 3, 3), E (N, 4, 4), cached under ``name`` until the calibration or
        ``key`` changes: what depends on the rig alone is computed once, whatever the batch size."""
        cache = self._cache.get(name)
        if cache is None or cache[0] != key or not (torch.equal(cache[1], K) and torch.equal(cache[2], E)):
            # normal tensors even when first met under inference_mode, so that a later training step can use them
            with torch.inference_mode(False):
                self._cache[name] = cache = (key, K.clone(), E.clone(), compute())
        return cache[3]

    def covered_cells(self, intrinsics: torch.Tensor, camera_to_ego: torch.Tensor, image_hw: tuple[int, int]
                      ) -> torch.Tensor:
        """(X, Y) bool: the F_BEV cells that can receive image features at all from the rig (N, 3, 3), (N, 4, 4):
        those a frustum point falls into (splat), or those with a column point that sample() reads."""
        if self.lss.pooling == "sample":
            cells = torch.cat([cells for *_, cells in self._sample_plan(intrinsics, camera_to_ego, image_hw)])
        else:
            cells = self._frustum_cells(intrinsics, camera_to_ego, image_hw[0] // self.stride,
                                        image_hw[1] // self.stride, image_hw).flatten()
        hit = torch.zeros(self.X * self.Y + 1, dtype=torch.bool, device=cells.device)
        hit[cells] = True
        return hit[:-1].view(self.X, self.Y)

    def splat(self, depth: torch.Tensor, context: torch.Tensor, intrinsics: torch.Tensor,
              camera_to_ego: torch.Tensor, image_hw: tuple[int, int]) -> torch.Tensor:
        """depth (B, N, D, h, w) probabilities, context (B, N, C_ctx, h, w) -> (B, C_ctx, X, Y) cell sums."""
        B, h, w = depth.shape[0], *depth.shape[-2:]
        cells = self.frustum_cells(intrinsics, camera_to_ego, h, w, image_hw)  # (B, N D h w)
        # the outer product depth x context, one row per frustum point (camera, depth bin, pixel)
        points = (depth.unsqueeze(3) * context.unsqueeze(2)).permute(0, 1, 2, 4, 5, 3).reshape(B, -1, context.shape[2])
        # points outside the grid go to one spare cell per sample that is dropped afterwards
        index = (cells + torch.arange(B, device=cells.device)[:, None] * (self.X * self.Y + 1)).reshape(-1)
        bev = points.new_zeros(B * (self.X * self.Y + 1), points.shape[-1]).index_add_(0, index, points.flatten(0, 1))
        bev = bev.view(B, self.X * self.Y + 1, -1)[:, :-1]
        return bev.transpose(1, 2).reshape(B, -1, self.X, self.Y)

    def frustum_cells(self, intrinsics: torch.Tensor, camera_to_ego: torch.Tensor, h: int, w: int,
                      image_hw: tuple[int, int]) -> torch.Tensor:
        """(B, N D h w) long: the flat BEV cell of every frustum point, X Y where it falls outside the grid."""
        if not one_rig(intrinsics, camera_to_ego):
            return self._frustum_cells(intrinsics, camera_to_ego, h, w, image_hw)  # a batch mixing rigs
        # one rig for the whole batch (the rule): cached by its calibration, whatever the batch size
        K, E = intrinsics[0], camera_to_ego[0]
        cells = self.per_rig("splat", K, E, (h, w, tuple(image_hw), K.device),
                             lambda: self._frustum_cells(K, E, h, w, image_hw))
        return cells.expand(intrinsics.shape[0], -1)

    def _frustum_cells(self, intrinsics, camera_to_ego, h, w, image_hw) -> torch.Tensor:
        """intrinsics (..., N, 3, 3), camera_to_ego (..., N, 4, 4) -> (..., N D h w) cells."""
        origins, rays = pixel_rays(intrinsics.float(), camera_to_ego.float(), h, w, image_hw)
        points = origins[..., None, None, None, :] + self.depths[:, None, None, None] * rays[..., None, :, :, :]
        bev, lss = self.bev, self.lss
        ix = torch.floor((points[..., 0] - bev.x_min) / bev.resolution).long()
        iy = torch.floor((points[..., 1] - bev.y_min) / bev.resolution).long()
        z = points[..., 2]
        inside = (ix >= 0) & (ix < self.X) & (iy >= 0) & (iy < self.Y) & (z >= lss.z_min) & (z < lss.z_max)
        return torch.where(inside, ix * self.Y + iy, self.X * self.Y).flatten(-4)


class AgentDecoder(nn.Module):
    """Agent queries attend to the BEV tokens through Transformer blocks -> F_agent, decoded into boxes.

    ``agents.query_init``: the queries are learned embeddings (DETR), or the BEV tokens at the ``queries`` highest
    local maxima (3x3) of an agent-centre heatmap read from every BEV token (CenterPoint), each box an offset from
    its cell (TransFusion): a query starts where an agent probably is instead of having to find it through
    attention alone, and the heatmap learns from a dense per-cell target instead of from the matched queries only.
    """

    def __init__(self, config: VeteranADConfig):
        super().__init__()
        self.num_queries = config.agents.queries
        self.from_heatmap = config.agents.query_init == "heatmap_peaks"
        if self.from_heatmap:
            self.bev_shape = config.bev_shape
            self.heatmap = MLP(config.channels, config.channels, 1)
            nn.init.constant_(self.heatmap[-1].bias, HEATMAP_PRIOR_LOGIT)
            self.register_buffer("cell_xy", cell_centres(config.bev, config.bev.resolution).flatten(0, 1),
                                 persistent=False)  # (X Y, 2), in bev_tokens' order
        else:
            self.queries = nn.Parameter(torch.randn(config.agents.queries, config.channels))  # N(0, 1) as nn.Embedding
        # dropout 0: PPO needs a deterministic policy given its weights
        self.blocks = nn.ModuleList([
            nn.TransformerDecoderLayer(config.channels, config.heads, config.ffn_channels, dropout=0.0,
                                       batch_first=True) for _ in range(config.agents.blocks)])
        self.box_head = BoxHead(config)

    def forward(self, bev_tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """bev_tokens (B, X Y, C) -> F_agent (B, Q, C), boxes (B, Q, 8), logits (B, Q), and the heatmap logits
        (B, X, Y) (None for learned queries)."""
        reference_xy = heatmap = None
        if self.from_heatmap:
            heatmap = self.heatmap(bev_tokens).view(-1, *self.bev_shape)
            score = heatmap.detach()
            peaks = torch.where(score == F.max_pool2d(score[:, None], 3, 1, 1)[:, 0], score, score.new_tensor(-1e4))
            cells = peaks.flatten(1).topk(self.num_queries, dim=1).indices  # (B, Q)
            F_agent = bev_tokens.gather(1, cells[..., None].expand(-1, -1, bev_tokens.shape[-1]))
            reference_xy = self.cell_xy[cells]
        else:
            F_agent = self.queries.expand(bev_tokens.shape[0], -1, -1)
        for block in self.blocks:
            F_agent = block(F_agent, bev_tokens)
        boxes, logits = self.box_head(F_agent, reference_xy)
        return F_agent, boxes, logits, heatmap
