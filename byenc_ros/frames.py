"""Core data types shared by the bag reader, the mapper, the simulator and the nodes."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Frame:
    """One synchronised RGB-D + instance-mask + pose sample.

    rgb: (H, W, 3) uint8. depth_m: (H, W) float32 metres, 0 or NaN = invalid.
    instances: (H, W) int32 instance ids, 0 = no instance.
    K: (3, 3) float64 intrinsics. T_world_cam: (4, 4) float64 pose of the camera
    optical frame (x right, y down, z forward) in the world frame. frame_id: the images' frame ("" unknown).
    """

    stamp_ns: int
    rgb: np.ndarray
    depth_m: np.ndarray
    instances: np.ndarray
    K: np.ndarray
    T_world_cam: np.ndarray
    frame_id: str = ""

    @property
    def height(self) -> int:
        return int(self.depth_m.shape[0])

    @property
    def width(self) -> int:
        return int(self.depth_m.shape[1])


@dataclass
class Observation:
    """A partial point cloud of one instance seen in one frame.

    points: (N, 6) float32, camera-frame XYZ centred on their mean, then RGB in [0, 1].
    world_centroid: (3,) float64 centroid of the points in the world frame.
    """

    instance_id: int
    stamp_ns: int
    points: np.ndarray
    world_centroid: np.ndarray

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])
