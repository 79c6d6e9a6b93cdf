"""Removed or just not seen? Whether a reference object's old place was looked at in the new trial and found free.

Each new frame projects every reference instance cloud (world frame) with its pose and K. Of the points that
fall inside the image at a usable depth, a point is *free* when the measured depth lies behind where its
surface was (the camera sees through the old place), *occupied* when the measured depth is at the surface,
and *occluded* when something nearer hides it (no evidence either way). A frame counts as free for the
object when at least `min_points` points are free or occupied and `free_fraction` of them are free, as
occupied when `occupied_fraction` of them are occupied. An unmatched reference object is removed when at
least `min_free_frames` frames found its place free and more frames found it free than occupied; otherwise
it is unseen.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from byenc_ros.frames import Frame
from byenc_ros.mapping import MapConfig


@dataclass(frozen=True)
class PlaceCheckConfig:
    margin_m: float = 0.03  # depth tolerance of "at the surface"; depth noise + fusion voxel
    min_points: int = 30
    free_fraction: float = 0.6
    occupied_fraction: float = 0.3
    min_free_frames: int = 3
    max_points: int = 400  # points per reference cloud that are projected (a fixed subsample)
    depth_min_m: float = 0.1
    depth_max_m: float = 6.0


@dataclass
class PlaceEvidence:
    """Per reference id, the new-trial frames that found its old place free / occupied."""

    free: Counter = field(default_factory=Counter)
    occupied: Counter = field(default_factory=Counter)

    def removed(self, reference_id: int, config: PlaceCheckConfig) -> bool:
        free, occupied = self.free[reference_id], self.occupied[reference_id]
        return free >= config.min_free_frames and free > occupied

    def merge(self, other: PlaceEvidence) -> None:
        self.free.update(other.free)
        self.occupied.update(other.occupied)

    def to_payload(self) -> dict[str, dict[str, int]]:
        return {"free": {str(i): n for i, n in sorted(self.free.items())},
                "occupied": {str(i): n for i, n in sorted(self.occupied.items())}}

    @classmethod
    def from_payload(cls, payload: Mapping[str, Mapping[str, int]]) -> PlaceEvidence:
        return cls(Counter({int(i): int(n) for i, n in payload["free"].items()}),
                   Counter({int(i): int(n) for i, n in payload["occupied"].items()}))


def place_config(map_config: MapConfig) -> PlaceCheckConfig:
    """The default place checks with the depth range of the map."""
    return PlaceCheckConfig(depth_min_m=map_config.depth_min_m, depth_max_m=map_config.depth_max_m)


class PlaceChecker:
    """Accumulates PlaceEvidence over the frames of a new trial for fixed reference clouds."""

    def __init__(self, reference_clouds: Mapping[int, np.ndarray], config: PlaceCheckConfig = PlaceCheckConfig()):
        self.config = config
        rng = np.random.default_rng(0)
        self._points = {}
        for reference_id, cloud in reference_clouds.items():
            xyz = np.asarray(cloud[:, :3], np.float64)
            if len(xyz) > config.max_points:
                xyz = xyz[np.sort(rng.choice(len(xyz), config.max_points, replace=False))]
            self._points[int(reference_id)] = xyz
        self.evidence = PlaceEvidence()
        self.frames = 0

    def frame_verdicts(self, frame: Frame) -> dict[int, str]:
        """{reference id: "free" | "occupied"} for the objects whose old place this frame shows."""
        config = self.config
        R, t = frame.T_world_cam[:3, :3], frame.T_world_cam[:3, 3]
        K, height, width = frame.K, frame.height, frame.width
        verdicts = {}
        for reference_id, xyz in self._points.items():
            camera = (xyz - t) @ R
            z = camera[:, 2]
            ahead = (z > config.depth_min_m) & (z < config.depth_max_m)
            if not ahead.any():
                continue
            camera, z = camera[ahead], z[ahead]
            u = np.floor(K[0, 0] * camera[:, 0] / z + K[0, 2]).astype(np.int64)
            v = np.floor(K[1, 1] * camera[:, 1] / z + K[1, 2]).astype(np.int64)
            inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
            if inside.sum() < config.min_points:
                continue
            measured = frame.depth_m[v[inside], u[inside]]
            z = z[inside]
            valid = np.isfinite(measured) & (measured > 0)
            free = int((valid & (measured > z + config.margin_m)).sum())
            occupied = int((valid & (np.abs(measured - z) <= config.margin_m)).sum())
            seen = free + occupied
            if seen < config.min_points:
                continue
            if free >= config.free_fraction * seen:
                verdicts[reference_id] = "free"
            elif occupied >= config.occupied_fraction * seen:
                verdicts[reference_id] = "occupied"
        return verdicts

    def update(self, frame: Frame) -> dict[int, str]:
        """Add one new-trial frame's verdicts to the evidence; returns them."""
        verdicts = self.frame_verdicts(frame)
        for reference_id, verdict in verdicts.items():
            (self.evidence.free if verdict == "free" else self.evidence.occupied)[reference_id] += 1
        self.frames += 1
        return verdicts
