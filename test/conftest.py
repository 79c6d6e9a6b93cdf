"""Shared fixtures: synthetic frames of a known scene (boxes seen by a pinhole camera)."""

from __future__ import annotations

import numpy as np
import pytest

from byenc_ros.frames import Frame

STAMP0_NS = 1_700_000_000_000_000_000


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Pose of a camera optical frame (z forward, y down) at eye looking at target; world z is up."""
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = eye
    return T


def plane_frame(index: int, width: int = 64, height: int = 48, seed: int = 0) -> Frame:
    """A frame looking at a fronto-parallel wall 2 m away that carries two rectangular instances."""
    rng = np.random.default_rng(seed + index)
    K = np.array([[60.0, 0.0, width / 2], [0.0, 60.0, height / 2], [0.0, 0.0, 1.0]])
    depth = np.full((height, width), 2.0, np.float32)
    instances = np.zeros((height, width), np.int32)
    instances[5:25, 5:25] = 7
    instances[20:45, 35:60] = 300
    rgb = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    T = np.eye(4)
    T[:3, 3] = [0.05 * index, 0.0, 0.0]
    return Frame(STAMP0_NS + index * 100_000_000, rgb, depth, instances, K, T)


@pytest.fixture
def plane_frames() -> list[Frame]:
    return [plane_frame(i) for i in range(4)]
