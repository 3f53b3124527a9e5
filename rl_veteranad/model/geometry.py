"""Camera geometry shared by the lift (encoder.py) and the position-guided perception (perception.py): rays through
feature cells, and the projection of ego-frame points into the cameras.

Frames as the env's rig (envs/sensors.py): ego x forward, y left, z up from the ground; camera frame OpenCV's
(x right, y down, z forward), pixel centres at integer (u, v).
"""

from __future__ import annotations

import torch

NEAR = 0.1  # [m] a point must be this far in front of a camera to be seen (the env rig's near plane)


def cell_centres(bev, resolution: float) -> torch.Tensor:
    """(X, Y, 2) ego x, y [m] of the centres of the cells of ``resolution`` metres over a ``bev`` config's extent
    (F_BEV's cells at bev.resolution, the labels' at bev.label_resolution); X along ego x."""
    x = bev.x_min + (torch.arange(round((bev.x_max - bev.x_min) / resolution)) + 0.5) * resolution
    y = bev.y_min + (torch.arange(round((bev.y_max - bev.y_min) / resolution)) + 0.5) * resolution
    return torch.stack(torch.meshgrid(x, y, indexing="ij"), dim=-1)


def pixel_rays(intrinsics: torch.Tensor, camera_to_ego: torch.Tensor, h: int, w: int, image_hw: tuple[int, int]
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """Rays through the centres of an (h, w) feature grid laid over (H, W) images.

    intrinsics (..., 3, 3), camera_to_ego (..., 4, 4) -> camera origins (..., 3) and ray directions
    (..., h, w, 3) in the ego frame, scaled so that a ray reaches depth d (along the optical axis) at
    origin + d * ray.  Pixel centres follow OpenCV: feature cell (i, j) covers image pixels whose
    centre is at u = (j + 0.5) W / w - 0.5, v = (i + 0.5) H / h - 0.5.
    """
    H, W = image_hw
    device, dtype = intrinsics.device, intrinsics.dtype
    v = (torch.arange(h, device=device, dtype=dtype) + 0.5) * (H / h) - 0.5
    u = (torch.arange(w, device=device, dtype=dtype) + 0.5) * (W / w) - 0.5
    uv1 = torch.stack([*torch.meshgrid(u, v, indexing="xy"), torch.ones(h, w, device=device, dtype=dtype)], -1)
    rays_cam = uv1 @ torch.linalg.inv(intrinsics).unsqueeze(-3).transpose(-1, -2)  # (..., h, w, 3), z_cam = 1
    rotation = camera_to_ego[..., :3, :3].unsqueeze(-3)
    return camera_to_ego[..., :3, 3], rays_cam @ rotation.transpose(-1, -2)


def camera_projection(intrinsics: torch.Tensor, camera_to_ego: torch.Tensor) -> torch.Tensor:
    """(B, N, 3, 4) = K [R | t]^-1: homogeneous ego points -> (u z, v z, z), z the depth along the optical axis."""
    return intrinsics @ torch.linalg.inv(camera_to_ego)[..., :3, :]


def project_to_cameras(points: torch.Tensor, ego_to_pixel: torch.Tensor, image_hw: tuple[int, int]
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """Ego points (B, S, 3) -> grid_sample coordinates (B, N, S, 2) in every camera, and visibility (B, N, S).

    Points behind a camera (or nearer than NEAR) and points outside its image are not visible.
    """
    grid, _, visible = project_with_depth(points, ego_to_pixel, image_hw)
    return grid, visible


def project_with_depth(points: torch.Tensor, ego_to_pixel: torch.Tensor, image_hw: tuple[int, int]
                       ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """As project_to_cameras, with each point's depth along every camera's optical axis (B, N, S) [m] between."""
    H, W = image_hw
    p = points[:, None] @ ego_to_pixel[..., :3].transpose(-1, -2) + ego_to_pixel[..., None, :, 3]  # (B, N, S, 3)
    z = p[..., 2]
    uv = p[..., :2] / z.clamp(min=NEAR)[..., None]
    # OpenCV pixel centres at integer (u, v): pixel q spans [q - 0.5, q + 0.5]; align_corners=False
    grid = torch.stack([(uv[..., 0] + 0.5) / W, (uv[..., 1] + 0.5) / H], dim=-1) * 2 - 1
    visible = (z > NEAR) & (grid.abs() <= 1).all(dim=-1)
    return grid, z, visible
