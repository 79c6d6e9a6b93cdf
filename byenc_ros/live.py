"""Pure helpers of the live nodes (no rclpy): warnings throttled per problem kind, frame checks, and
the array layouts of the /byenc/observations and /byenc/instances clouds.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence

import numpy as np

from byenc_ros.frames import Frame, Observation

_NUMBER = re.compile(r"[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?")


def problem_kind(message: str) -> str:
    """The message with its numbers masked: 'frame 12: pose quaternion ... (norm 1.2)' -> one kind."""
    return _NUMBER.sub("#", message)


class WarningThrottle:
    """At most one warning per problem kind and period; counts what it held back."""

    def __init__(self, period_s: float):
        self.period_s = float(period_s)
        self._last_s: dict[str, float] = {}
        self._held: dict[str, int] = {}

    def admit(self, message: str, now_s: float) -> int | None:
        """None: hold this one back. Otherwise log it; the number held back since the last one of its kind."""
        kind = problem_kind(message)
        last = self._last_s.get(kind)
        if last is not None and now_s - last < self.period_s:
            self._held[kind] = self._held.get(kind, 0) + 1
            return None
        self._last_s[kind] = now_s
        return self._held.pop(kind, 0)


def frame_problems(frame: Frame) -> list[str]:
    """What makes a converted frame useless for the map (empty mask, no valid depth under the masks)."""
    masked = frame.instances > 0
    if not masked.any():
        return ["instance mask is empty (all zero): no objects in this frame"]
    depth = frame.depth_m[masked]
    if not (np.isfinite(depth) & (depth > 0)).any():
        return [f"depth is invalid (NaN, inf or 0) at all {int(masked.sum())} masked pixels"]
    return []


def observation_cloud(observations: Sequence[Observation], T_world_cam: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A frame's observations as one camera-frame cloud: (N, 3) float32 xyz, (N, 3) rgb in [0, 1], (N,) ids.

    Each observation's centred points are moved back to their camera-frame mean (the world centroid
    seen from the camera).
    """
    if not observations:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32), np.zeros(0, np.uint32)
    R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
    xyz = [o.points[:, :3].astype(np.float64) + (o.world_centroid - t) @ R for o in observations]
    ids = [np.full(o.num_points, o.instance_id, np.uint32) for o in observations]
    return (np.vstack(xyz).astype(np.float32), np.vstack([o.points[:, 3:6] for o in observations]),
            np.concatenate(ids))


def observations_from_cloud(xyz: np.ndarray, rgb: np.ndarray, instance_ids: np.ndarray
                            ) -> tuple[list[int], list[np.ndarray]]:
    """Inverse of observation_cloud: sorted ids and per id the (N, 6) float32 centred XYZ + RGB in [0, 1]."""
    new_ids, points = [], []
    for instance_id, part in _groups(instance_ids):
        centred = xyz[part].astype(np.float64)
        centred -= centred.mean(axis=0)
        colour = rgb[part].astype(np.float32) / np.float32(255.0)
        new_ids.append(int(instance_id))
        points.append(np.hstack([centred.astype(np.float32), colour]))
    return new_ids, points


def instances_cloud(clouds: Mapping[int, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Instance clouds {id: (N, 6) world XYZ + RGB} -> one cloud (xyz, rgb, ids)."""
    ids = sorted(clouds)
    if not ids:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32), np.zeros(0, np.uint32)
    points = np.vstack([clouds[i] for i in ids])
    labels = np.concatenate([np.full(len(clouds[i]), i, np.uint32) for i in ids])
    return points[:, :3], points[:, 3:6], labels


def clouds_from_instances(xyz: np.ndarray, rgb: np.ndarray, instance_ids: np.ndarray) -> dict[int, np.ndarray]:
    """Inverse of instances_cloud: {id: (N, 6) float32 world XYZ + RGB in [0, 1]}."""
    colour = rgb.astype(np.float32) / np.float32(255.0)
    return {i: np.hstack([xyz[part], colour[part]]).astype(np.float32) for i, part in _groups(instance_ids)}


def _groups(instance_ids: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """(id, point indices) per non-zero id, by increasing id."""
    if len(instance_ids) == 0:
        return []
    order = np.argsort(instance_ids, kind="stable")
    ids, starts = np.unique(instance_ids[order], return_index=True)
    return [(int(i), part) for i, part in zip(ids.tolist(), np.split(order, starts[1:]), strict=True) if i != 0]
