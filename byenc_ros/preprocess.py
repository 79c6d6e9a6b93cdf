"""Encoder input preparation (paper Sec. IV-C): fixed-size sampling and contrastive augmentation.

The same `preprocess_points` serves training, the memory bank and live inference. Preprocess each
observation once and augment the cached, fixed-size batches in torch every iteration. Thinning a large mask
to 2 x num_points points before the voxel grid and farthest point sampling (the default subsample_factor of
TrainConfig) took the preprocessing of 2000-8000-point views from 1.0-1.2 to 0.3-0.6 ms per cloud (256 points),
with the same `bye` success over 15 fresh scenes retrained both ways (README, Measured).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import open3d as o3d
import torch


def preprocess_points(
    points: np.ndarray, num_points: int = 1024, voxel_size: float = 0.01, subsample_factor: int = 0
) -> np.ndarray:
    """One (N, 6) XYZ+RGB observation -> (num_points, 6) float32 encoder input.

    Above num_points: with subsample_factor > 0, a cloud of more than subsample_factor x num_points points is
    first thinned to that many, evenly spaced in its given order (a mask's pixels come in raster order, so this
    is a regular subsample of its pixels); then open3d voxel downsampling at voxel_size (colours averaged), and
    open3d farthest point sampling to num_points if still larger (the paper's rule is subsample_factor 0).
    Fewer points: padded by deterministic resampling with replacement (the points repeated in order), so that
    batches are fixed-size; repeated points do not change a max-pooled feature. XYZ are re-centred on the mean
    of the distinct kept points.
    Non-finite rows are dropped; a cloud with no finite point raises ValueError.
    """
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 6:
        raise ValueError(f"expected an (N, 6) XYZ+RGB array, got shape {pts.shape}")
    if not np.isfinite(pts).all():  # the whole-array test first: the per-row one took 0.16 ms of ~0.9
        pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) == 0:
        raise ValueError("point cloud has no finite points")
    if len(pts) > num_points:
        pool = subsample_factor * num_points
        if 0 < pool < len(pts):
            pts = pts[np.arange(pool) * len(pts) // pool]
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts[:, :3].astype(np.float64)))
        cloud.colors = o3d.utility.Vector3dVector(pts[:, 3:].astype(np.float64))
        cloud = cloud.voxel_down_sample(voxel_size)
        if len(cloud.points) > num_points:
            cloud = cloud.farthest_point_down_sample(num_points)
        pts = np.empty((len(cloud.points), 6), dtype=np.float32)
        pts[:, :3], pts[:, 3:] = cloud.points, cloud.colors
    else:
        pts = pts.copy()  # centred below: never the caller's array
    pts[:, :3] -= pts[:, :3].mean(axis=0)
    if len(pts) < num_points:
        pts = pts[np.arange(num_points) % len(pts)]
    return pts


def preprocess_batch(
    points_list: Sequence[np.ndarray], num_points: int = 1024, voxel_size: float = 0.01, subsample_factor: int = 0
) -> np.ndarray:
    """`preprocess_points` on every cloud -> (B, num_points, 6) float32."""
    if len(points_list) == 0:
        return np.zeros((0, num_points, 6), dtype=np.float32)
    return np.stack([preprocess_points(p, num_points, voxel_size, subsample_factor) for p in points_list])


def _axis_rotations(angles: torch.Tensor, axis: int) -> torch.Tensor:
    """(B,) angles in radians -> (B, 3, 3) rotations about the given axis (0 = X, 1 = Y, 2 = Z)."""
    c, s = torch.cos(angles), torch.sin(angles)
    rot = torch.zeros(len(angles), 3, 3, dtype=angles.dtype, device=angles.device)
    i, j = [a for a in range(3) if a != axis]
    rot[:, axis, axis] = 1.0
    rot[:, i, i] = c
    rot[:, i, j] = -s
    rot[:, j, i] = s
    rot[:, j, j] = c
    return rot


def augment(
    points: torch.Tensor,
    rng: torch.Generator,
    jitter_max: float = 0.03,
    rot_max_deg: float = 30.0,
    brightness_max: float = 0.0,
    channel_gain_max: float = 0.0,
) -> torch.Tensor:
    """Random jitter, rotations about X, Y and Z, then colour gains, of a (B, N, 6) batch.

    Paper augmentation: each coordinate moves by U(-jitter_max, jitter_max) metres; each cloud is then
    rotated about X, Y and Z in turn by angles of magnitude up to rot_max_deg, each drawn
    U(-rot_max_deg, rot_max_deg). Added here (0 = off): each cloud's RGB is multiplied by a brightness
    factor U(1 - brightness_max, 1 + brightness_max) and per-channel gains U(1 - channel_gain_max,
    1 + channel_gain_max) (exposure / white-balance / light-colour changes between trials), then clipped
    to [0, 1]. `rng` must live on the batch's device. Batched torch measured ~4x faster than a
    per-cloud numpy loop (3 vs 13 ms for 128 x 256 points), both small next to a training step.
    """
    batch, count, _ = points.shape
    opts = {"generator": rng, "device": points.device, "dtype": points.dtype}
    xyz = points[..., :3] + (torch.rand(batch, count, 3, **opts) * 2.0 - 1.0) * jitter_max
    max_rad = math.radians(rot_max_deg)
    rotation = torch.eye(3, device=points.device, dtype=points.dtype).expand(batch, 3, 3)
    for axis in range(3):
        angles = (torch.rand(batch, **opts) * 2.0 - 1.0) * max_rad
        rotation = _axis_rotations(angles, axis) @ rotation
    rgb = points[..., 3:]
    if brightness_max > 0.0 or channel_gain_max > 0.0:
        brightness = 1.0 + (torch.rand(batch, 1, 1, **opts) * 2.0 - 1.0) * brightness_max
        gains = 1.0 + (torch.rand(batch, 1, 3, **opts) * 2.0 - 1.0) * channel_gain_max
        rgb = (rgb * brightness * gains).clamp(0.0, 1.0)
    return torch.cat([xyz @ rotation.transpose(1, 2), rgb], dim=-1)
