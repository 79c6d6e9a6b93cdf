"""Removed or just not seen? Whether a reference object's old place was looked at in the new trial and found free.

Each new frame projects every reference instance cloud (world frame) with its pose and K. Of the points that
fall inside the image at a usable depth, a point is *free* when the measured depth lies behind where its
surface was (the camera sees through the old place), *occupied* when the measured depth is at the surface,
and *occluded* when something nearer hides it (no evidence either way). A frame counts as free for the
object when at least `min_points` points are free or occupied and `free_fraction` of them are free, as
occupied when `occupied_fraction` of them are occupied; an occupied frame also notes which new instance the
mask shows there (the majority label of the occupied points, 0 for no mask). A place that another object now
fills, or where only unsegmented surface lies at the old depth (the support a flat object stood on), is no
evidence that the old object is still there: frames occupied by a new instance that is matched to another
reference object, or by no mask, count as free; not so an unmasked surface where the object stood above its
support (most of those points more than `margin_m` over the cloud's bottom, world z up): the support cannot lie
there, so something the segmenter missed does, and the frame counts as occupied (in no `occupied_by` count).
An unmatched reference object is removed when at least `min_free_frames` frames found its place free (so
counted) and more frames found it free than occupied; otherwise it is unseen.
A reference object is *hidden in place* when at least `min_hidden_frames` frames, and `hidden_fraction` of all the
frames that showed its place, found such an unmasked surface above its support there: something no mask claims
stands where it stood, in nearly every view (under a cover, or missed by the segmenter), so it is most likely still
there, and no new instance elsewhere takes its id (byenc_ros.open_world.verified_assignment). Dev scenes 7601-7610
and 8111-8115 / 8211-8215: every object covered in the new trial 0.99-1.00 of its frames, every other object at
most 0.40.
The same check runs the other way round (`hidden_in_reference`): the new instance clouds projected into coarse views
of the reference trial that the trainer keeps (`ReferenceViews`). A new instance whose place nearly every reference
view found covered by something no mask claimed was most likely there all along, unseen (under a cover, or missed by
the reference trial's segmenter): none of the reference objects.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Collection, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from byenc_ros.frames import Frame
from byenc_ros.mapping import MapConfig


@dataclass(frozen=True)
class PlaceCheckConfig:
    margin_m: float = 0.03  # depth tolerance of "at the surface"; depth noise + fusion voxel
    min_points: int = 30
    free_fraction: float = 0.6
    occupied_fraction: float = 0.3
    raised_fraction: float = 0.5  # of the unmasked surface points: above the support, something unsegmented is there
    raised_m: float = 0.015  # a measured point this high over the bottom of the old cloud is not on the support
    min_free_frames: int = 3
    min_hidden_frames: int = 3
    hidden_fraction: float = 0.8  # of the frames that showed the old place: unmasked surface above the support
    max_points: int = 400  # points per reference cloud that are projected (a fixed subsample)
    depth_min_m: float = 0.1
    depth_max_m: float = 6.0


@dataclass
class PlaceEvidence:
    """Per reference id, the new-trial frames that found its old place free / occupied, and of the occupied
    ones, how many showed which new instance there (occupied_by[reference id][new id], 0 = no mask; not counted:
    frames of an unmasked surface above the support)."""

    free: Counter = field(default_factory=Counter)
    occupied: Counter = field(default_factory=Counter)
    occupied_by: dict[int, Counter] = field(default_factory=dict)

    def removed(self, reference_id: int, config: PlaceCheckConfig, others: Collection[int] = ()) -> bool:
        """others: new instances matched to other reference objects (where they stand, this one is not)."""
        filled = sum(n for new_id, n in self.occupied_by.get(reference_id, {}).items()
                     if new_id in others or new_id == 0)
        free, occupied = self.free[reference_id] + filled, self.occupied[reference_id] - filled
        return free >= config.min_free_frames and free > occupied

    def hidden_in_place(self, config: PlaceCheckConfig) -> frozenset[int]:
        """Reference ids whose old place nearly every frame found occupied by an unmasked surface above the
        support (see the module docstring)."""
        hidden = set()
        for reference_id, occupied in self.occupied.items():
            unmasked = occupied - sum(self.occupied_by.get(reference_id, {}).values())
            shown = occupied + self.free[reference_id]
            if unmasked >= config.min_hidden_frames and unmasked >= config.hidden_fraction * shown:
                hidden.add(int(reference_id))
        return frozenset(hidden)

    def add(self, reference_id: int, verdict: str, new_id: int | None = 0) -> None:
        if verdict == "free":
            self.free[reference_id] += 1
        else:
            self.occupied[reference_id] += 1
            if new_id is not None:
                self.occupied_by.setdefault(reference_id, Counter())[new_id] += 1

    def merge(self, other: PlaceEvidence) -> None:
        self.free.update(other.free)
        self.occupied.update(other.occupied)
        for reference_id, by in other.occupied_by.items():
            self.occupied_by.setdefault(reference_id, Counter()).update(by)

    def to_payload(self) -> dict[str, dict]:
        return {"free": {str(i): n for i, n in sorted(self.free.items())},
                "occupied": {str(i): n for i, n in sorted(self.occupied.items())},
                "occupied_by": {str(i): {str(n): c for n, c in sorted(by.items())}
                                for i, by in sorted(self.occupied_by.items())}}

    @classmethod
    def from_payload(cls, payload: Mapping[str, Mapping]) -> PlaceEvidence:
        return cls(Counter({int(i): int(n) for i, n in payload["free"].items()}),
                   Counter({int(i): int(n) for i, n in payload["occupied"].items()}),
                   {int(i): Counter({int(n): int(c) for n, c in by.items()})
                    for i, by in payload.get("occupied_by", {}).items()})


def place_config(map_config: MapConfig) -> PlaceCheckConfig:
    """The default place checks with the depth range of the map."""
    return PlaceCheckConfig(depth_min_m=map_config.depth_min_m, depth_max_m=map_config.depth_max_m)


class PlaceChecker:
    """Accumulates PlaceEvidence over the frames of a new trial for fixed reference clouds."""

    def __init__(self, reference_clouds: Mapping[int, np.ndarray], config: PlaceCheckConfig = PlaceCheckConfig()):
        self.config = config
        rng = np.random.default_rng(0)
        self._points, self._bottom = {}, {}
        for reference_id, cloud in reference_clouds.items():
            xyz = np.asarray(cloud[:, :3], np.float64)
            if len(xyz) > config.max_points:
                xyz = xyz[np.sort(rng.choice(len(xyz), config.max_points, replace=False))]
            self._points[int(reference_id)] = xyz
            self._bottom[int(reference_id)] = float(np.percentile(xyz[:, 2], 2))  # where its support was
        self.evidence = PlaceEvidence()
        self.frames = 0

    def frame_verdicts(self, frame: Frame) -> dict[int, tuple[str, int | None]]:
        """{reference id: ("free", 0) | ("occupied", new instance id there, 0 for no mask, None for an unmasked
        surface above the support)} for the objects whose old place this frame shows."""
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
            v, u, z, camera = v[inside], u[inside], z[inside], camera[inside]
            measured = frame.depth_m[v, u]
            valid = np.isfinite(measured) & (measured > 0)
            free = int((valid & (measured > z + config.margin_m)).sum())
            at_surface = valid & (np.abs(measured - z) <= config.margin_m)
            occupied = int(at_surface.sum())
            seen = free + occupied
            if seen < config.min_points:
                continue
            if free >= config.free_fraction * seen:
                verdicts[reference_id] = ("free", 0)
            elif occupied >= config.occupied_fraction * seen:
                labels = frame.instances[v[at_surface], u[at_surface]]
                values, counts = np.unique(labels, return_counts=True)
                new_id = int(values[np.argmax(counts)])
                if new_id == 0:
                    unmasked = np.flatnonzero(at_surface)[labels == 0]
                    # the measured points, on the rays of the old surface points: how high over the support
                    heights = (camera[unmasked] * (measured[unmasked] / z[unmasked])[:, None]) @ R[2] + t[2]
                    if np.mean(heights - self._bottom[reference_id] > config.raised_m) >= config.raised_fraction:
                        new_id = None
                verdicts[reference_id] = ("occupied", new_id)
        return verdicts

    def update(self, frame: Frame) -> dict[int, tuple[str, int | None]]:
        """Add one new-trial frame's verdicts to the evidence; returns them."""
        verdicts = self.frame_verdicts(frame)
        for reference_id, (verdict, new_id) in verdicts.items():
            self.evidence.add(reference_id, verdict, new_id)
        self.frames += 1
        return verdicts


VIEW_WIDTH_PX = 80  # a reference view samples depth and masks every (image width // this) pixels
MAX_REFERENCE_VIEWS = 1000  # views kept of a reference trial; a longer trial keeps every 2nd, 4th, ... frame


@dataclass(frozen=True)
class ReferenceViews:
    """Coarse views of the reference trial for `hidden_in_reference`: per kept frame, the depth and whether a mask
    claimed the pixel, sampled at the centre of every stride x stride block, with the intrinsics of the sampled
    image and the camera pose."""

    depth_m: np.ndarray  # (F, h, w) float16, 0 or NaN = invalid
    masked: np.ndarray  # (F, h, w) bool
    K: np.ndarray  # (F, 3, 3) float64
    T_world_cam: np.ndarray  # (F, 4, 4) float64

    def __len__(self) -> int:
        return len(self.depth_m)

    def frames(self) -> Iterator[Frame]:
        """Each view as a Frame (no colours; instances: 1 where a mask was, else 0)."""
        for index in range(len(self)):
            depth = self.depth_m[index].astype(np.float32)
            yield Frame(index, np.zeros((*depth.shape, 3), np.uint8), depth, self.masked[index].astype(np.int32),
                        self.K[index], self.T_world_cam[index])

    def save(self, path: Path) -> None:
        np.savez_compressed(path, depth_m=self.depth_m, masked=self.masked, K=self.K, T_world_cam=self.T_world_cam)

    @classmethod
    def load(cls, path: Path) -> ReferenceViews:
        """ValueError / OSError name the file."""
        with np.load(path) as data:
            missing = {"depth_m", "masked", "K", "T_world_cam"} - set(data.files)
            if missing:
                raise ValueError(f"{path}: not reference views (no {', '.join(sorted(missing))})")
            views = cls(data["depth_m"], data["masked"], data["K"], data["T_world_cam"])
        if not (len(views.masked) == len(views.K) == len(views.T_world_cam) == len(views)
                and views.masked.shape == views.depth_m.shape):
            raise ValueError(f"{path}: the arrays of the reference views disagree in shape")
        return views


def coarse_view(frame: Frame, view_width_px: int = VIEW_WIDTH_PX) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(depth float16, masked bool, K) of a frame sampled every max(1, width // view_width_px) pixels, at the
    centre of each block (K of the sampled image: pixel (u, v) of it is block (u, v))."""
    stride = max(1, frame.width // view_width_px)
    start = stride // 2
    K = frame.K.astype(np.float64).copy()
    K[:2] /= stride
    return (frame.depth_m[start::stride, start::stride].astype(np.float16),
            frame.instances[start::stride, start::stride] > 0, K)


class ReferenceViewRecorder:
    """Keeps a coarse view (`coarse_view`) of every frame it is shown, at most max_views: past that, every second
    kept view is dropped and from then on only every second frame of those it would have kept is. A frame of
    another image size than the first one kept is not kept (`skipped` counts them)."""

    def __init__(self, view_width_px: int = VIEW_WIDTH_PX, max_views: int = MAX_REFERENCE_VIEWS):
        self.view_width_px, self.max_views = view_width_px, max_views
        self._views: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self._interval, self._seen, self.skipped = 1, 0, 0

    def add(self, frame: Frame) -> None:
        if self._seen % self._interval == 0:
            view = (*coarse_view(frame, self.view_width_px), frame.T_world_cam.astype(np.float64))
            if self._views and view[0].shape != self._views[0][0].shape:
                self.skipped += 1
            else:
                self._views.append(view)
            if len(self._views) > self.max_views:
                self._views, self._interval = self._views[::2], 2 * self._interval
        self._seen += 1

    def recorded(self, frames: Iterable[Frame]) -> Iterator[Frame]:
        """The frames, each added on its way through."""
        for frame in frames:
            self.add(frame)
            yield frame

    def views(self) -> ReferenceViews:
        if not self._views:
            raise ValueError("no frames were recorded")
        depth, masked, K, poses = (np.stack(parts) for parts in zip(*self._views, strict=True))
        return ReferenceViews(depth, masked, K, poses)


def hidden_in_reference(views: ReferenceViews, new_clouds: Mapping[int, np.ndarray],
                        config: PlaceCheckConfig = PlaceCheckConfig()) -> frozenset[int]:
    """New instances (world-frame clouds) whose place the reference views show covered by something no mask
    claimed: `PlaceEvidence.hidden_in_place` with the trials' roles swapped (see the module docstring)."""
    checker = PlaceChecker(new_clouds, config)
    for frame in views.frames():
        checker.update(frame)
    return checker.evidence.hidden_in_place(config)
