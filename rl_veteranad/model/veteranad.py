"""VeteranAD ("Perception in Plan"): camera images -> BEV map, agent boxes, M planned trajectories and scores.

    F_img            = ImageEncoder(I)                         encoder.py
    F_BEV            = ImageToBEV(F_img | calibration)         encoder.py (LSS)
    bev_logits       = MLP(F_BEV)                              heads.py
    F_agent, boxes   = AgentDecoder(F_BEV)                     encoder.py (queries from learned embeddings or
                                                               from the peaks of an agent-centre heatmap)
    P_f, S_f, Q_traj = TrajectoryPlanner(anchors, ego status,  planning.py, with the
                                         scene)                planning-aware perception of perception.py

The anchors (M, T, 3), K-means centres of expert plans, are a buffer given at
construction, so a checkpoint carries the anchors its planner was trained with.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

import torch
from torch import nn

from rl_veteranad.model.config import (EGO_STATUS_FIELDS, PLAN_FIELDS, VeteranADConfig, checkpoint_model_config,
                                       load_model_config)
from rl_veteranad.model.encoder import AgentDecoder, ImageEncoder, ImageToBEV
from rl_veteranad.model.heads import BEVSegmentationHead
from rl_veteranad.model.geometry import camera_projection
from rl_veteranad.model.perception import Scene, bev_tokens
from rl_veteranad.model.planning import TrajectoryPlanner


# inductor with its C++ wrapper (measured: the Python wrapper's calls of the kernels took half the gain away);
# dynamic=False: a process plans at one or two batch sizes (its envs; the val episodes' one)
PLANNING_COMPILE = {"dynamic": False, "fullgraph": True, "options": {"cpp_wrapper": True}}


class ModelInputError(ValueError):
    """A batch or an anchor set the model cannot take; the message says what is wrong and how to fix it."""


class VeteranAD(nn.Module):
    planner: ClassVar[str] = "veteranad"  # its name in checkpoints and model configs (rl_veteranad/model/planners.py)
    # the outputs that show what it perceived, kept for a driving policy's pictures (policies.checkpoint_policy)
    perception_keys: ClassVar[tuple[str, ...]] = ("agent_boxes", "bev_logits")

    def __init__(self, config: VeteranADConfig, anchors: torch.Tensor):
        super().__init__()
        self.cfg = config
        self.config = config.to_dict()  # plain data, for checkpoints
        self.register_buffer("anchors", check_anchors(
            anchors, config.planning.modes, config.planning.steps,
            " from the model config (planning.modes, planning.steps); cluster the anchors with the same modes and "
            "steps, or set planning.modes / planning.steps to the anchor file's"))
        self.image_encoder = ImageEncoder(config)
        self.image_to_bev = ImageToBEV(config)
        self.bev_head = BEVSegmentationHead(config)
        self.agent_decoder = AgentDecoder(config)
        self.planning = TrajectoryPlanner(config)

    @classmethod
    def from_config(cls, model_cfg: str | Path | dict | VeteranADConfig, anchors: torch.Tensor) -> VeteranAD:
        """model_cfg: a name under configs/model ("tiny", "paper"), a YAML path, a plain mapping or a config."""
        return cls(load_model_config(model_cfg), anchors)

    @staticmethod
    def resolved_config(model_cfg: dict) -> dict:
        """A checkpoint's plain model config with every field it lacks at the value it predates (config.py
        PREDATING_VALUES): the config it loads with."""
        return checkpoint_model_config(model_cfg).to_dict()

    @property
    def observation_shapes(self) -> dict[str, tuple[int, ...]]:
        """The observation keys it reads and the shape of one observation of each (its camera rig)."""
        N, H, W = self.cfg.cameras.num, self.cfg.cameras.height, self.cfg.cameras.width
        return {"images": (N, 3, H, W), "camera_intrinsics": (N, 3, 3), "camera_to_ego": (N, 4, 4),
                "ego_status": (EGO_STATUS_FIELDS,)}

    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """batch: images (B, N, 3, H, W) uint8, or float on the same 0..255 scale; camera_intrinsics (B, N, 3, 3);
        camera_to_ego (B, N, 4, 4); ego_status (B, 6).  Returns

            bev_logits     (B, classes, X_label, Y_label)  on the label grid (first axis along ego x)
            depth_logits   (B, N, D, h, w)  LSS's depth distribution per feature cell, over lss depth bins
            agent_boxes    (B, Q, 8)  x, y, heading, length, width, vx, vy, validity probability
            agent_logits   (B, Q)     validity logits
            agent_heatmap  (B, X, Y)  agent-centre logits on F_BEV's cells (agents.query_init heatmap_peaks only)
            trajectories   (B, M, T, 3)  P_f, ego-frame poses (x, y, heading) at 0.5 s spacing
            scores         (B, M)     S_f logits
            features       (B, M, C)  Q_traj after the last planning step
            scene_feature  (B, C)     Q_traj averaged over the modes: the whole scene, ego status included
        """
        scene, perception = self.perceive(batch)
        return {**perception, **self.plan(scene, batch["ego_status"])}

    def plan(self, scene: Scene, ego_status: torch.Tensor, compiled: bool = False) -> dict[str, torch.Tensor]:
        """The planning alone (forward's second half) on a perceived Scene: trajectories, scores, features,
        scene_feature as forward returns them; ``compiled``: by ``compiled_planning`` where no gradient is taken."""
        planning = self.compiled_planning() if compiled and not torch.is_grad_enabled() else self.planning
        P_f, S_f, Q_traj = planning(self.anchors, ego_status.float(), scene)
        return {"trajectories": P_f, "scores": S_f, "features": Q_traj, "scene_feature": Q_traj.mean(dim=1)}

    def compiled_planning(self) -> nn.Module:
        """The planning compiled by torch.compile (PLANNING_COMPILE), made at the first call in each process and
        compiled again for each new batch size, with the same parameters.  The autoregressive loop's T steps of
        small ops are most of a batch-1 forward, and it is one graph with no break (the input checks are
        perceive's): measured at batch 1 on one thread, 9.9-13.7 -> 4.9-5.4 ms (docs/experiments.md: "Heads
        only against planning trains").  The compilation (minutes cold; inductor's cache on disk serves later
        processes) is not pickled: a worker process compiles its own."""
        compiled = self.__dict__.get("_compiled_planning")
        if compiled is None:
            compiled = torch.compile(self.planning, **PLANNING_COMPILE)
            self.__dict__["_compiled_planning"] = compiled  # not a submodule: not in the state dict
        return compiled

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state.pop("_compiled_planning", None)
        return state

    def perceive(self, batch: dict[str, torch.Tensor]) -> tuple[Scene, dict[str, torch.Tensor]]:
        """The image encoding alone (forward's first half): the Scene the planner reads, and forward's perception
        outputs (bev_logits, depth_logits, agent_boxes, agent_logits, [agent_heatmap])."""
        self.check_batch(batch)
        images = batch["images"]
        intrinsics, camera_to_ego = batch["camera_intrinsics"].float(), batch["camera_to_ego"].float()
        image_hw = tuple(images.shape[-2:])
        F_img = self.image_encoder(images)
        F_BEV, depth_logits = self.image_to_bev(F_img, intrinsics, camera_to_ego, image_hw)
        tokens = bev_tokens(F_BEV)
        F_agent, agent_boxes, agent_logits, agent_heatmap = self.agent_decoder(tokens)
        # the planner reads where the agents are; it must not move the boxes to suit its plan
        scene = Scene(F_img, F_BEV, tokens, F_agent, agent_boxes[..., :2].detach(), intrinsics, camera_to_ego,
                      camera_projection(intrinsics, camera_to_ego), image_hw)
        perception = {"bev_logits": self.bev_head(F_BEV), "depth_logits": depth_logits, "agent_boxes": agent_boxes,
                      "agent_logits": agent_logits}
        return scene, perception | ({} if agent_heatmap is None else {"agent_heatmap": agent_heatmap})

    def check_batch(self, batch: dict[str, torch.Tensor]) -> None:
        cams = self.cfg.cameras
        N, H, W = cams.num, cams.height, cams.width
        rig = f"this model is built for {N} cameras of {W}x{H} (model config cameras: num, width, height)"
        missing = [k for k in ("images", "camera_intrinsics", "camera_to_ego", "ego_status") if k not in batch]
        if missing:
            raise ModelInputError(f"batch lacks {missing}; forward() needs images, camera_intrinsics, camera_to_ego "
                                  "and ego_status, each with a leading batch dimension")
        images = batch["images"]
        if images.ndim == 4:
            raise ModelInputError(f"images has shape {tuple(images.shape)}, one observation without a batch "
                                  "dimension; add one (images[None], and the same for the other keys)")
        B = images.shape[0]
        expected = {"images": (B, N, 3, H, W), "camera_intrinsics": (B, N, 3, 3), "camera_to_ego": (B, N, 4, 4),
                    "ego_status": (B, EGO_STATUS_FIELDS)}
        for key, shape in expected.items():
            if tuple(batch[key].shape) != shape:
                raise ModelInputError(f"{key} has shape {tuple(batch[key].shape)}, expected {shape}: {rig}; render "
                                      "with the matching camera rig (configs/env/cameras) or build the model "
                                      "with a config whose cameras match the observation")
        if not (images.dtype == torch.uint8 or images.is_floating_point()):
            raise ModelInputError(f"images has dtype {images.dtype}; pass uint8 or float pixels on the 0..255 scale")
        for key in ("ego_status", "camera_intrinsics", "camera_to_ego") + (("images",) if images.is_floating_point()
                                                                           else ()):
            if not torch.isfinite(batch[key]).all():
                raise ModelInputError(f"{key} holds NaN or infinite values; fix the observation (the env always "
                                      f"gives finite {key}) or drop the sample")


def check_anchors(anchors: Any, modes: int | None, steps: int, shape_fix: str) -> torch.Tensor:
    """The anchors as a model buffer (a detached float32 copy); ModelInputError unless they are a finite
    (modes, steps, 3) tensor (``modes`` None: any number of them).  ``shape_fix`` ends the wrong-shape message:
    where the expected shape comes from and how to make the two agree."""
    expected = ("M" if modes is None else modes, steps, PLAN_FIELDS)
    if (not isinstance(anchors, torch.Tensor) or anchors.ndim != 3 or not len(anchors)
            or tuple(anchors.shape[1:]) != expected[1:] or modes is not None and len(anchors) != modes):
        got = tuple(anchors.shape) if isinstance(anchors, torch.Tensor) else type(anchors).__name__
        raise ModelInputError(f"anchors have shape {got}, expected (modes, steps, 3) = "
                              f"({', '.join(map(str, expected))}){shape_fix}")
    if not torch.isfinite(anchors).all():
        raise ModelInputError("anchors hold NaN or infinite values; recompute the anchor file")
    return anchors.detach().float().clone()
