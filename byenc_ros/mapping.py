"""Instance-level map and partial observations (paper Sec. IV-A, IV-B).

Each mask of a Frame is back-projected through depth and K; in the camera frame it becomes a partial
observation (centred XYZ + RGB, labelled by instance id), and transformed by the pose it is fused
into the world-frame cloud of its instance. Works frame by frame (live mapper) or over a whole bag.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d

from byenc_ros.frames import Frame, Observation
from byenc_ros.mask_tracking import INSTANCE_ID_MODES, MaskTracker, TrackingConfig

OBSERVATIONS_FORMAT = "byenc-observations/1"
MAP_FORMAT = "byenc-instance-map/1"
INSTANCES_NAME = "instances.npz"
MAP_DIR = "map"  # the reference map's folder in a model directory (byenc_ros.scene_model)
OBSERVATIONS_NAME = "observations.npz"
MASK_LABELS_NAME = "mask_labels.npz"  # per_frame: which instance each frame's mask label went to
MASK_LABELS_FORMAT = "byenc-mask-labels/1"


@dataclass(frozen=True)
class MapConfig:
    """Back-projection and fusion parameters. instance_ids: "consistent" (mask ids are the same object through
    the trial) or "per_frame" (a per-frame segmenter's labels, associated by byenc_ros.mask_tracking)."""

    min_points: int = 50
    depth_min_m: float = 0.1
    depth_max_m: float = 6.0
    voxel_size_m: float = 0.01
    outlier_mad_scale: float = 4.0
    outlier_min_m: float = 0.05
    keep_observations: bool = True
    colour_constancy: bool = True
    grey_level: float = 0.4
    instance_ids: str = "consistent"
    tracking: TrackingConfig = TrackingConfig()

    def __post_init__(self) -> None:
        if self.instance_ids not in INSTANCE_ID_MODES:
            raise ValueError(f"instance_ids '{self.instance_ids}' is not one of {', '.join(INSTANCE_ID_MODES)}")


def backproject_masks(frame: Frame, config: MapConfig) -> dict[int, np.ndarray]:
    """Instance id -> (N, 6) float32 camera-frame XYZ + RGB in [0, 1] for every mask with enough points.

    Depth outliers (mask pixels that hit the background at mask borders) are removed per mask
    with a median-absolute-deviation test on depth.
    """
    depth = frame.depth_m
    valid = (frame.instances > 0) & np.isfinite(depth) & (depth >= config.depth_min_m) & (depth <= config.depth_max_m)
    v, u = np.nonzero(valid)
    if v.size == 0:
        return {}
    ids = frame.instances[v, u]
    z = depth[v, u].astype(np.float64)
    K = frame.K
    xyz = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)
    rgb = frame.rgb[v, u].astype(np.float32) / 255.0
    order = np.argsort(ids, kind="stable")
    ids, xyz, rgb = ids[order], xyz[order], rgb[order]
    unique_ids, starts, counts = np.unique(ids, return_index=True, return_counts=True)
    clouds: dict[int, np.ndarray] = {}
    for instance_id, start, count in zip(unique_ids, starts, counts, strict=True):
        if count < config.min_points:
            continue
        part = slice(start, start + count)
        depths = xyz[part, 2]
        median = np.median(depths)
        spread = max(config.outlier_min_m, config.outlier_mad_scale * 1.4826 * np.median(np.abs(depths - median)))
        keep = np.abs(depths - median) <= spread
        if int(keep.sum()) < config.min_points:
            continue
        clouds[int(instance_id)] = np.hstack([xyz[part][keep], rgb[part][keep]]).astype(np.float32)
    return clouds


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """(N, 6) XYZ + RGB -> voxel-grid averaged (M, 6) float32 (open3d)."""
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[:, :3].astype(np.float64)))
    cloud.colors = o3d.utility.Vector3dVector(np.clip(points[:, 3:6], 0.0, 1.0).astype(np.float64))
    down = cloud.voxel_down_sample(voxel_size)
    return np.hstack([np.asarray(down.points), np.asarray(down.colors)]).astype(np.float32)


class InstanceMap:
    """World-frame instance clouds fused from masks, with the partial observations behind them.

    With per_frame instance ids, each frame's masks are first given trial-consistent ids by a MaskTracker;
    instances it merges are merged in the map (`merged_ids`, stored observations relabelled) and ghosts (seen in
    fewer than `tracking.min_observations` frames) are left out of `instance_ids`, the clouds and `observations`.

    With colour_constancy, observation colours are white-balanced by a running grey-world estimate
    (mean RGB of all frames so far), so exposure and white-balance changes between trials cancel;
    fused instance clouds keep the raw colours. Observation colours stay on the 8-bit grid (k / 255), so
    they cross /byenc/observations (packed rgb) unchanged and the live encoder sees what the offline one does.
    """

    def __init__(self, config: MapConfig = MapConfig()):
        self.config = config
        self._fused: dict[int, np.ndarray] = {}
        self._pending: dict[int, list[np.ndarray]] = {}
        self._pending_points: dict[int, int] = {}
        self.observation_counts: dict[int, int] = {}
        self._observations: list[Observation] = []
        self.frames_integrated = 0
        self._colour_sum = np.zeros(3)
        self.tracker = MaskTracker(config.tracking) if config.instance_ids == "per_frame" else None
        self.mask_labels: list[tuple[int, int, int]] = []  # per_frame: (stamp, frame label, instance id as given)

    @property
    def observations(self) -> list[Observation]:
        """The partial observations kept so far, of the instances in `instance_ids`."""
        kept = set(self.instance_ids)
        return [o for o in self._observations if o.instance_id in kept]

    @property
    def merged_ids(self) -> dict[int, int]:
        """{merged-away id: surviving id} (per_frame; empty otherwise)."""
        return {} if self.tracker is None else self.tracker.merges()

    def _colour_gain(self, frame: Frame) -> np.ndarray:
        """Per-channel gain that maps the running grey-world illuminant to grey_level."""
        # integer sums per channel: the same mean to the bit, 0.9 instead of 6.8 ms on a 640x480 frame
        sums = np.array([frame.rgb[..., channel].sum(dtype=np.uint64) for channel in range(3)], np.float64)
        self._colour_sum += sums / (frame.rgb.shape[0] * frame.rgb.shape[1]) / 255.0
        illuminant = np.maximum(self._colour_sum / (self.frames_integrated + 1), 1e-3)
        return (self.config.grey_level / illuminant).astype(np.float32)

    def integrate(self, frame: Frame) -> list[Observation]:
        """Add one frame; returns its partial observations (one per usable mask)."""
        R, t = frame.T_world_cam[:3, :3], frame.T_world_cam[:3, 3]
        gain = self._colour_gain(frame) if self.config.colour_constancy else np.ones(3, np.float32)
        observations = []
        masks = backproject_masks(frame, self.config)
        if self.tracker is not None:
            masks = self._tracked(masks, frame.stamp_ns, R, t)
        for instance_id, points in masks.items():
            world = points[:, :3].astype(np.float64) @ R.T + t
            mean = points[:, :3].mean(axis=0)
            colour = np.rint(np.minimum(points[:, 3:] * gain, 1.0) * 255) / 255  # 8 bit, as in a PointCloud2 rgb
            centred = np.hstack([points[:, :3] - mean, colour]).astype(np.float32)
            observation = Observation(instance_id, frame.stamp_ns, centred, world.mean(axis=0))
            observations.append(observation)
            self._add_points(instance_id, np.hstack([world, points[:, 3:]]).astype(np.float32))
            self.observation_counts[instance_id] = self.observation_counts.get(instance_id, 0) + 1
        if self.config.keep_observations:
            self._observations.extend(observations)
        self.frames_integrated += 1
        return observations

    def _tracked(self, masks: dict[int, np.ndarray], stamp_ns: int, R: np.ndarray, t: np.ndarray
                 ) -> dict[int, np.ndarray]:
        """A frame's masks by frame label -> by tracked instance id (split halves joined), merges applied."""
        assert self.tracker is not None
        before = self.tracker.merges()
        labels = self.tracker.assign({label: points[:, :3].astype(np.float64) @ R.T + t
                                      for label, points in masks.items()})
        self.mask_labels.extend((stamp_ns, label, instance) for label, instance in labels.items())
        for old, new in self.tracker.merges().items():
            if old not in before:
                self._merge(old, new)
        parts: dict[int, list[np.ndarray]] = {}
        for label, instance in labels.items():
            parts.setdefault(instance, []).append(masks[label])
        return {instance: np.vstack(points) for instance, points in parts.items()}

    def _merge(self, old: int, new: int) -> None:
        """Instance `old` becomes part of `new`: points, observation counts, stored observations."""
        old_cloud = [self._fused.pop(old)] if old in self._fused else []
        pending = self._pending.pop(old, []) + old_cloud
        self._pending.setdefault(new, []).extend(pending)
        self._pending_points[new] = self._pending_points.get(new, 0) + self._pending_points.pop(old, 0)
        self.observation_counts[new] = self.observation_counts.get(new, 0) + self.observation_counts.pop(old, 0)
        for observation in self._observations:
            if observation.instance_id == old:
                observation.instance_id = new

    def integrate_all(self, frames: Iterable[Frame]) -> InstanceMap:
        """Integrate every frame of an iterable (e.g. a TrialReader); returns self."""
        for frame in frames:
            self.integrate(frame)
        return self

    def _add_points(self, instance_id: int, points: np.ndarray) -> None:
        down = voxel_downsample(points, self.config.voxel_size_m)
        self._pending.setdefault(instance_id, []).append(down)
        self._pending_points[instance_id] = self._pending_points.get(instance_id, 0) + len(down)
        fused = len(self._fused.get(instance_id, ()))
        if self._pending_points[instance_id] > max(fused, 20_000):
            self._fuse(instance_id)

    def _fuse(self, instance_id: int) -> None:
        if self._pending.get(instance_id):
            self._fused[instance_id] = self._fused_cloud(instance_id)
        self._pending.pop(instance_id, None)
        self._pending_points.pop(instance_id, None)

    def _fused_cloud(self, instance_id: int) -> np.ndarray:
        """Pending parts fused with the stored cloud, without storing the result."""
        parts = list(self._pending.get(instance_id, []))
        if not parts:
            return self._fused[instance_id]
        if instance_id in self._fused:
            parts.append(self._fused[instance_id])
        return voxel_downsample(np.vstack(parts), self.config.voxel_size_m)

    @property
    def instance_ids(self) -> list[int]:
        """Ids of the instances in the map (per_frame: those seen in at least tracking.min_observations frames)."""
        ids = set(self._fused) | set(self._pending)
        if self.tracker is not None:
            ids = {i for i in ids if self.observation_counts.get(i, 0) >= self.config.tracking.min_observations}
        return sorted(ids)

    def instance_cloud(self, instance_id: int) -> np.ndarray:
        """(N, 6) float32 world XYZ + RGB of one instance, voxel-downsampled.

        Reading does not change the map, so a map read while it grows (the live mapper) ends up
        identical to one read only at the end (the offline evaluator).
        """
        return self._fused_cloud(instance_id)

    def instance_clouds(self) -> dict[int, np.ndarray]:
        return {instance_id: self.instance_cloud(instance_id) for instance_id in self.instance_ids}

    def centroids(self) -> dict[int, np.ndarray]:
        """Instance id -> (3,) world centroid of its fused cloud."""
        return {i: cloud[:, :3].mean(axis=0).astype(np.float64) for i, cloud in self.instance_clouds().items()}

    def save(self, out_dir: Path) -> None:
        """instances.npz, instances/instance_<id>.ply and observations.npz under out_dir."""
        out_dir = Path(out_dir)
        (out_dir / "instances").mkdir(parents=True, exist_ok=True)
        clouds = self.instance_clouds()
        save_instance_clouds(out_dir / INSTANCES_NAME, clouds, self.observation_counts)
        for instance_id, cloud in clouds.items():
            pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud[:, :3].astype(np.float64)))
            pcd.colors = o3d.utility.Vector3dVector(cloud[:, 3:6].astype(np.float64))
            o3d.io.write_point_cloud(str(out_dir / "instances" / f"instance_{instance_id}.ply"), pcd)
        if self.config.keep_observations:
            save_observations(out_dir / OBSERVATIONS_NAME, self.observations)
        if self.tracker is not None:
            save_mask_labels(out_dir / MASK_LABELS_NAME, self.resolved_mask_labels())

    def resolved_mask_labels(self) -> list[tuple[int, int, int]]:
        """(stamp, frame label, instance id now) of every tracked mask (per_frame)."""
        merges = self.merged_ids
        return [(stamp, label, merges.get(instance, instance)) for stamp, label, instance in self.mask_labels]

    def summary_rows(self) -> list[tuple[int, int, int]]:
        """(instance id, observations, fused points) per instance."""
        return [(i, self.observation_counts.get(i, 0), len(self.instance_cloud(i))) for i in self.instance_ids]


def _concatenate(arrays: list[np.ndarray], width: int) -> tuple[np.ndarray, np.ndarray]:
    offsets = np.cumsum([0] + [len(a) for a in arrays]).astype(np.int64)
    data = np.vstack(arrays).astype(np.float32) if arrays else np.zeros((0, width), np.float32)
    return data, offsets


def save_instance_clouds(path: Path, clouds: dict[int, np.ndarray], observation_counts: dict[int, int]) -> None:
    """Instance clouds as one compressed npz (ids, offsets, points, observation counts)."""
    ids = sorted(clouds)
    points, offsets = _concatenate([clouds[i] for i in ids], 6)
    np.savez_compressed(
        path, format=MAP_FORMAT, instance_ids=np.asarray(ids, np.int64), offsets=offsets, points=points,
        observation_counts=np.asarray([observation_counts.get(i, 0) for i in ids], np.int64),
    )


def load_instance_clouds(path: Path) -> tuple[dict[int, np.ndarray], dict[int, int]]:
    """Inverse of save_instance_clouds: (id -> (N, 6) cloud, id -> observation count)."""
    with np.load(path, allow_pickle=False) as data:
        _check_format(path, data, MAP_FORMAT)
        ids, offsets, points = data["instance_ids"], data["offsets"], data["points"]
        counts = data["observation_counts"]
        clouds = {int(i): points[offsets[n] : offsets[n + 1]] for n, i in enumerate(ids)}
        return clouds, {int(i): int(c) for i, c in zip(ids, counts, strict=True)}


def save_observations(path: Path, observations: list[Observation]) -> None:
    """Observations as one compressed npz (concatenated points + offsets, ids, stamps, centroids)."""
    points, offsets = _concatenate([o.points for o in observations], 6)
    np.savez_compressed(
        path, format=OBSERVATIONS_FORMAT, points=points, offsets=offsets,
        instance_ids=np.asarray([o.instance_id for o in observations], np.int64),
        stamps_ns=np.asarray([o.stamp_ns for o in observations], np.int64),
        world_centroids=np.asarray([o.world_centroid for o in observations], np.float64).reshape(-1, 3),
    )


def save_mask_labels(path: Path, rows: list[tuple[int, int, int]]) -> None:
    """(stamp, frame label, instance id) rows as a compressed npz."""
    table = np.asarray(rows, np.int64).reshape(-1, 3)
    np.savez_compressed(path, format=MASK_LABELS_FORMAT, stamps_ns=table[:, 0], labels=table[:, 1],
                        instance_ids=table[:, 2])


def load_mask_labels(path: Path) -> list[tuple[int, int, int]]:
    """Inverse of save_mask_labels."""
    with np.load(path, allow_pickle=False) as data:
        _check_format(path, data, MASK_LABELS_FORMAT)
        return [(int(s), int(label), int(i)) for s, label, i in zip(data["stamps_ns"], data["labels"],
                                                                     data["instance_ids"], strict=True)]


def load_observations(path: Path) -> list[Observation]:
    """Inverse of save_observations."""
    with np.load(path, allow_pickle=False) as data:
        _check_format(path, data, OBSERVATIONS_FORMAT)
        points, offsets = data["points"], data["offsets"]
        return [
            Observation(int(i), int(s), points[offsets[n] : offsets[n + 1]], c)
            for n, (i, s, c) in enumerate(zip(data["instance_ids"], data["stamps_ns"], data["world_centroids"],
                                              strict=True))
        ]


def _check_format(path: Path, data: np.lib.npyio.NpzFile, expected: str) -> None:
    found = str(data["format"]) if "format" in data.files else "none"
    if found != expected:
        raise ValueError(f"{path}: format '{found}', expected '{expected}'")


def draw_top_down(clouds: dict[int, np.ndarray], path: Path, title: str = "instance map") -> None:
    """Top-down (x, y) PNG of instance clouds, one colour per instance, labelled with ids."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(figsize=(8, 8))
    palette = plt.get_cmap("tab20")
    for n, (instance_id, cloud) in enumerate(sorted(clouds.items())):
        colour = palette(n % 20)
        axes.scatter(cloud[:, 0], cloud[:, 1], s=1, color=colour)
        cx, cy = cloud[:, 0].mean(), cloud[:, 1].mean()
        axes.annotate(str(instance_id), (cx, cy), fontsize=8, ha="center", va="center",
                      bbox={"boxstyle": "round,pad=0.2", "fc": "white", "ec": colour, "alpha": 0.8})
    axes.set_aspect("equal")
    axes.set_xlabel("x [m]")
    axes.set_ylabel("y [m]")
    axes.set_title(f"{title} ({len(clouds)} instances)")
    axes.grid(True, alpha=0.3)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
