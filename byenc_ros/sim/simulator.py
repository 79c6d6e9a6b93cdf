"""Pybullet simulator of a pair of exploration trials (reference, new) of one room, with ground truth.

A camera loops around the room's inner region at 0.8-1.6 m height looking at the furniture and objects; every
frame gives RGB, metric depth, an instance mask, the pinhole K and the pose of the optical frame (x right, y
down, z forward) in the world. Between the trials a fraction of the objects moves, some are added or removed,
some are hidden in one trial under a cover that no mask shows, and the camera follows a new trajectory.
Realism options (each can be turned off): household palette colours, near-duplicate groups, a lighting and
exposure/white balance change between the trials, depth noise growing with distance, jittered mask borders. A
segmenter model (off by default) turns the instance image into what a per-frame segmenter gives: masks merged,
split or missed now and then, labels that change from frame to frame; gt.json then records each label's true
ids.

Rendering uses pybullet's TinyRenderer in DIRECT mode (CPU, no display), one client per simulator.
gt.json positions are centres of each object's world-axis-aligned visual bounding box.
"""

from __future__ import annotations

import json
import math
import tempfile
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import pybullet
from PIL import Image
from scipy import ndimage
from tqdm import tqdm

from byenc_ros.bag_io import TrialFormat, write_trial
from byenc_ros.evaluation import GT_FORMAT
from byenc_ros.frames import Frame
from byenc_ros.sim.scene import (
    DATA_DIR,
    Cover,
    Pose,
    Scene,
    SceneObject,
    generate_scene,
    quaternion_from_rpy,
    world_centre,
)

TRIALS = ("reference", "new")
DEFAULT_ADDED = DEFAULT_REMOVED = 2  # the default scene is an open world: objects come and go between the trials
DEFAULT_COVERED = 2  # and hides objects under a cover in one of the trials (one in each)
DEFAULT_DEPTH_NOISE_M = 0.0015  # depth noise sigma at 1 m; sigma(z) = DEPTH_NOISE * z^2 (Kinect-like)
VERTICAL_FOV_DEG = 50.0
NEAR_M, FAR_M = 0.05, 12.0
FRAME_PERIOD_NS = 100_000_000  # 10 Hz
STAMP0_NS = 1_700_000_000 * 10**9
TRIAL_GAP_NS = 86_400 * 10**9  # the new trial is recorded a day after the reference
MIN_SEEN_PIXELS = 50
OCCLUDED_MEDIAN_RATIO = 0.35  # see SceneSimulator.occluded_objects
MAX_INSTANCE_ID = 65535
LIGHT_KINDS = ("reference", "changed", "unrelated")


@dataclass(frozen=True)
class Realism:
    """Realism options; `Realism.easy()` turns every one off."""

    palette: bool = True
    near_duplicates: bool = True
    lighting_change: bool = True
    depth_noise: bool = True
    mask_noise: bool = True
    unrelated_light: bool = False  # with lighting_change: a new-trial light unrelated to the reference one

    @classmethod
    def easy(cls) -> Realism:
        return cls(**{f.name: False for f in fields(cls)})


@dataclass(frozen=True)
class Segmenter:
    """Per-frame segmenter model applied to each frame's instance image, in this order: touching masks merged in
    pairs, masks split along a line through their centroid, masks missed (probabilities per mask and frame), then,
    with per_frame_ids, every label replaced by a fresh random one each frame."""

    per_frame_ids: bool = False
    missed_masks: float = 0.0
    split_masks: float = 0.0
    merge_masks: float = 0.0

    def __post_init__(self) -> None:
        for name in ("missed_masks", "split_masks", "merge_masks"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"segmenter {name} must be a probability in [0, 1], got {value}")

    @property
    def active(self) -> bool:
        """Whether the model changes anything (else the instance image keeps the trial-consistent ids)."""
        return self.per_frame_ids or self.missed_masks > 0 or self.split_masks > 0 or self.merge_masks > 0


@dataclass(frozen=True)
class SimConfig:
    """Everything that defines a simulated trial pair; equal configs give identical output."""

    seed: int
    frames: int = 300
    width: int = 640
    height: int = 480
    move_fraction: float = 0.5
    add: int = DEFAULT_ADDED
    remove: int = DEFAULT_REMOVED
    depth_noise: float = DEFAULT_DEPTH_NOISE_M
    num_objects: int | None = None  # None: 15-30 drawn from the seed
    realism: Realism = field(default_factory=Realism)
    segmenter: Segmenter = field(default_factory=Segmenter)
    cover: int = DEFAULT_COVERED


@dataclass(frozen=True)
class Lighting:
    """Light of TinyRenderer plus the camera's per-channel gain (exposure x white balance)."""

    direction: tuple[float, float, float]
    colour: tuple[float, float, float]
    ambient: float
    diffuse: float
    specular: float
    gain: tuple[float, float, float]


def draw_lighting(rng: np.random.Generator, kind: str) -> Lighting:
    """A light of kind "reference" (warm, high, exposure 1-1.1), "changed" (cool, another direction, exposure
    0.72-0.85 or 1.15-1.3) or "unrelated" (any colour temperature, direction and height down to 17 degrees
    above the horizon, harder light: less ambient, more diffuse, so deeper and longer shadows; exposure
    0.65-1.35, white balance +-15 %)."""
    if kind not in LIGHT_KINDS:
        raise ValueError(f"light kind {kind!r}; known: {', '.join(LIGHT_KINDS)}")
    unrelated = kind == "unrelated"
    azimuth, elevation = rng.uniform(0, 2 * math.pi), rng.uniform(0.3, 1.4) if unrelated else rng.uniform(0.8, 1.3)
    horizontal = math.cos(elevation)
    direction = (horizontal * math.cos(azimuth), horizontal * math.sin(azimuth), math.sin(elevation))
    warm = kind == "reference" or (unrelated and rng.uniform() < 0.5)
    colour = (1.0, rng.uniform(0.9, 0.96), rng.uniform(0.78, 0.88)) if warm else (
        rng.uniform(0.85, 0.92), rng.uniform(0.93, 0.98), 1.0)
    darker, brighter = rng.uniform(0.72, 0.85), rng.uniform(1.15, 1.3)
    if kind == "reference":
        exposure = rng.uniform(1.0, 1.1)
    else:
        exposure = rng.uniform(0.65, 1.35) if unrelated else rng.choice([darker, brighter])
    balance_range = (0.85, 1.15) if unrelated else (0.92, 1.08)
    balance = (rng.uniform(*balance_range), 1.0, rng.uniform(*balance_range))
    if unrelated:
        ambient, diffuse, specular = rng.uniform(0.25, 0.45), rng.uniform(0.5, 0.8), rng.uniform(0.05, 0.3)
    else:
        ambient, diffuse, specular = rng.uniform(0.5, 0.7), rng.uniform(0.3, 0.45), rng.uniform(0.05, 0.15)
    return Lighting(tuple(float(v) for v in direction), tuple(float(v) for v in colour), float(ambient),
                    float(diffuse), float(specular), tuple(float(exposure * b) for b in balance))


def intrinsics(width: int, height: int) -> np.ndarray:
    """Pinhole K of TinyRenderer's images, fx = fy = H / 2 / tan(fov_y / 2).

    The principal point is (W / 2, H / 2 - 1), not the image centre: fitted to rendered planes (back-
    projected floor points lie within 0.05 mm of z = 0 at any size), TinyRenderer's row sampling is
    offset by one pixel.
    """
    f = height / 2 / math.tan(math.radians(VERTICAL_FOV_DEG) / 2)
    return np.array([[f, 0.0, width / 2], [0.0, f, height / 2 - 1], [0.0, 0.0, 1.0]])


def look_at(eye: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
    """T_world_cam of the optical frame (x right, y down, z forward) at eye looking at target."""
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    right, up = math.cos(roll) * right + math.sin(roll) * up, -math.sin(roll) * right + math.cos(roll) * up
    T = np.eye(4)
    T[:3, :3] = np.stack([right, -up, forward], axis=1)
    T[:3, 3] = eye
    return T


def view_matrix(T_world_cam: np.ndarray) -> list[float]:
    """Column-major OpenGL view matrix of an optical-frame pose (GL camera: optical turned about x)."""
    T_gl = T_world_cam @ np.diag([1.0, -1.0, -1.0, 1.0])
    return [float(v) for v in np.linalg.inv(T_gl).T.reshape(-1)]


def linear_depth(buffer: np.ndarray) -> np.ndarray:
    """OpenGL depth buffer in [0, 1] -> metric z along the optical axis."""
    return (FAR_M * NEAR_M / (FAR_M - (FAR_M - NEAR_M) * buffer)).astype(np.float32)


def camera_trajectory(rng: np.random.Generator, scene: Scene, frames: int) -> list[np.ndarray]:
    """Loop around the inner region (random start, direction, 1-1.2 turns) with wandering height,
    distance and gaze; the camera looks at the near half of the inner region, so each object is seen
    close up once per loop and from farther away from the other sides."""
    ax, ay = scene.inner_half
    phase0, direction, turns = rng.uniform(0, 2 * math.pi), rng.choice([-1.0, 1.0]), rng.uniform(1.0, 1.2)
    k = rng.integers(2, 5, size=7)
    phi = rng.uniform(0, 2 * math.pi, size=7)
    poses = []
    for i in range(frames):
        theta = phase0 + direction * 2 * math.pi * turns * i / max(frames - 1, 1)
        radius = 1.0 + 0.1 * math.sin(k[0] * theta + phi[0])
        height = 1.2 + 0.3 * math.sin(k[1] * theta + phi[1]) + 0.08 * math.sin(k[2] * theta + phi[2])
        eye = np.array([(ax + 0.85) * radius * math.cos(theta), (ay + 0.85) * radius * math.sin(theta),
                        np.clip(height, 0.8, 1.6)])
        gaze = theta + 0.45 * math.sin(k[3] * theta + phi[3])
        reach = 0.15 + 0.55 * math.sin(k[4] * theta + phi[4])
        target = np.array([ax * reach * math.cos(gaze), ay * reach * math.sin(gaze),
                           0.35 + 0.15 * math.sin(k[5] * theta + phi[5])])
        poses.append(look_at(eye, target, 0.03 * math.sin(k[6] * theta + phi[6])))
    return poses


def jitter_mask_borders(labels: np.ndarray, rng: np.random.Generator, mean_px: float = 1.0,
                        std_px: float = 1.2, cell_px: int = 6) -> np.ndarray:
    """Erode (and rarely grow) each label's border by a smoothly varying random width.

    A label loses its pixels within f(u, v) of its border and takes background pixels within -f(u, v),
    with f a smooth random field of the given mean and spread (pixels): mostly 0-3 px of erosion,
    a 1 px bleed into the background along about 5 % of the border.
    """
    height, width = labels.shape
    coarse = rng.normal(mean_px, std_px, size=(height // cell_px + 2, width // cell_px + 2))
    width_field = ndimage.zoom(coarse, cell_px, order=1)[:height, :width]
    out = labels.copy()
    for label, box in enumerate(ndimage.find_objects(labels), start=1):
        if box is None:
            continue
        rows = slice(max(box[0].start - 3, 0), min(box[0].stop + 3, height))
        cols = slice(max(box[1].start - 3, 0), min(box[1].stop + 3, width))
        crop, f, region = labels[rows, cols], width_field[rows, cols], out[rows, cols]
        mask = crop == label
        region[mask & (ndimage.distance_transform_edt(mask) <= f)] = 0
        region[(crop == 0) & (ndimage.distance_transform_edt(~mask) <= -f)] = label
    return out


def touching_pairs(ids: np.ndarray) -> list[tuple[int, int]]:
    """Sorted pairs (a < b) of nonzero ids whose masks have 4-neighbouring pixels."""
    codes = []
    for first, second in ((ids[:, :-1], ids[:, 1:]), (ids[:-1, :], ids[1:, :])):
        touching = (first != second) & (first > 0) & (second > 0)
        low = np.minimum(first[touching], second[touching]).astype(np.int64)
        high = np.maximum(first[touching], second[touching]).astype(np.int64)
        codes.append(low * (MAX_INSTANCE_ID + 1) + high)
    return [(int(code) // (MAX_INSTANCE_ID + 1), int(code) % (MAX_INSTANCE_ID + 1))
            for code in np.unique(np.concatenate(codes))]


def spare_ids(used: set[int]) -> Iterator[int]:
    """Ids in 1..MAX_INSTANCE_ID not in used: those above the largest used id first, then the gaps below it."""
    top = max(used, default=0)
    yield from range(top + 1, MAX_INSTANCE_ID + 1)
    yield from (i for i in range(1, top) if i not in used)


def pixel_counts(ids: np.ndarray) -> dict[int, int]:
    """Nonzero id -> its number of pixels."""
    present, counts = np.unique(ids[ids > 0], return_counts=True)
    return {int(i): int(n) for i, n in zip(present, counts, strict=True)}


def apply_segmenter(ids: np.ndarray, segmenter: Segmenter, rng: np.random.Generator,
                    trial_ids: set[int]) -> tuple[np.ndarray, dict[int, dict[int, int]]]:
    """A segmenter's view of a trial-consistent id image: (label image, label -> true id -> pixels).

    Merge: each touching pair of masks joins under the first id with probability merge_masks, a mask merging
    at most once. Split: each mask is cut in two with probability split_masks along a random line through its
    pixel centroid, one part taking a spare id (not in trial_ids). Miss: each mask is dropped with probability
    missed_masks. With per_frame_ids, the labels left are replaced by random distinct ones in 1..65535.
    """
    labels = ids.copy()
    parts = {label: {label: count} for label, count in pixel_counts(ids).items()}
    if segmenter.merge_masks > 0:
        merged: set[int] = set()
        for first, second in touching_pairs(ids):
            if first in merged or second in merged or rng.random() >= segmenter.merge_masks:
                continue
            labels[labels == second] = first
            parts[first] |= parts.pop(second)
            merged.update((first, second))
    if segmenter.split_masks > 0:
        spare = spare_ids(trial_ids)
        for label in list(parts):
            if rng.random() >= segmenter.split_masks:
                continue
            v, u = np.nonzero(labels == label)
            angle = rng.uniform(0.0, math.pi)
            side = (u - u.mean()) * math.cos(angle) + (v - v.mean()) * math.sin(angle) > 0
            if side.all() or not side.any():
                continue
            half = next(spare)
            labels[v[side], u[side]] = half
            parts[label], parts[half] = pixel_counts(ids[v[~side], u[~side]]), pixel_counts(ids[v[side], u[side]])
    if segmenter.missed_masks > 0:
        for label in list(parts):
            if rng.random() < segmenter.missed_masks:
                labels[labels == label] = 0
                del parts[label]
    if segmenter.per_frame_ids and parts:
        fresh = (rng.choice(MAX_INSTANCE_ID, size=len(parts), replace=False) + 1).astype(labels.dtype)
        table = np.zeros(MAX_INSTANCE_ID + 1, labels.dtype)
        table[list(parts)] = fresh
        labels = table[labels]
        parts = {int(new): parts[old] for old, new in zip(list(parts), fresh, strict=True)}
    return labels, parts


def greyscale_texture(source: Path, target: Path) -> None:
    """Save a texture's luminance, normalised to a bright mean, so colour comes from the object colour."""
    image = Image.open(source).convert("L")
    image.thumbnail((512, 512))  # more texels than TinyRenderer samples at 640x480 only cost time
    grey = np.asarray(image, np.float32) * (0.85 * 255 / max(float(np.asarray(image).mean()), 1.0))
    Image.fromarray(np.clip(grey, 0, 255).astype(np.uint8)).convert("RGB").save(target, compress_level=1)


@dataclass
class TrialStats:
    """Per-object visibility of one rendered trial (object index -> values)."""

    max_pixels: dict[int, int] = field(default_factory=dict)
    scaled_areas: dict[int, list[float]] = field(default_factory=dict)  # pixels * z^2 while centre in view
    best_scaled_area: dict[int, float] = field(default_factory=dict)
    frames: int = 0


class SceneSimulator:
    """One scene in its own pybullet DIRECT client; renders each trial as a stream of Frames.

    `frames(trial)` re-creates the trial's objects and is reproducible (noise streams restart).
    `ground_truth()` needs both trials fully rendered. With the segmenter model active, `frame_labels` holds
    what it made of each frame: trial -> stamp -> output label -> true (trial-consistent) id -> pixels.
    """

    def __init__(self, config: SimConfig):
        if config.frames < 1 or config.width < 8 or config.height < 8:
            raise ValueError("need at least one frame of at least 8x8 pixels")
        self.config = config
        scene_seed, trajectory_seed, light_seed, id_seed = np.random.SeedSequence(config.seed).spawn(4)
        realism = config.realism
        self.scene = generate_scene(np.random.default_rng(scene_seed), config.num_objects,
                                    config.move_fraction, config.add, config.remove, realism.palette,
                                    realism.near_duplicates, config.cover)
        trajectory_rng = np.random.default_rng(trajectory_seed)
        self.trajectories = {trial: camera_trajectory(trajectory_rng, self.scene, config.frames)
                             for trial in TRIALS}
        light_rng = np.random.default_rng(light_seed)
        reference_light = draw_lighting(light_rng, "reference")
        new_light = (draw_lighting(light_rng, "unrelated" if realism.unrelated_light else "changed")
                     if realism.lighting_change else reference_light)
        self.lighting = {"reference": reference_light, "new": new_light}
        self.instance_ids = self._draw_instance_ids(np.random.default_rng(id_seed))
        self.K = intrinsics(config.width, config.height)
        self.projection = pybullet.computeProjectionMatrixFOV(VERTICAL_FOV_DEG, config.width / config.height,
                                                              NEAR_M, FAR_M)
        self.stats: dict[str, TrialStats] = {}
        self.frame_labels: dict[str, dict[int, dict[int, dict[int, int]]]] = {}
        self._texture_dir = tempfile.TemporaryDirectory(prefix="byenc_sim_")
        self.client = pybullet.connect(pybullet.DIRECT)
        self._textures: dict[str, int] = {}
        self._bodies: dict[int, int] = {}  # body id -> object index, -1 for a cover (no mask)
        self._build_room()

    def _draw_instance_ids(self, rng: np.random.Generator) -> dict[str, dict[int, int]]:
        """Random distinct ids in 1..65535 per trial, the two trials drawn from disjoint sets."""
        present = {trial: sorted(self.scene.poses[trial]) for trial in TRIALS}
        split = len(present["reference"])
        ids = rng.choice(MAX_INSTANCE_ID, size=split + len(present["new"]), replace=False) + 1
        return {"reference": dict(zip(present["reference"], (int(i) for i in ids[:split]), strict=True)),
                "new": dict(zip(present["new"], (int(i) for i in ids[split:]), strict=True))}

    def close(self) -> None:
        if self.client >= 0:
            pybullet.disconnect(physicsClientId=self.client)
            self.client = -1
        self._texture_dir.cleanup()

    def __enter__(self) -> SceneSimulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _box(self, centre: np.ndarray, half_extents: np.ndarray, colour: tuple[float, ...],
             yaw: float = 0.0) -> int:
        shape = pybullet.createVisualShape(pybullet.GEOM_BOX, halfExtents=[float(v) for v in half_extents],
                                           rgbaColor=[*colour, 1.0], physicsClientId=self.client)
        return pybullet.createMultiBody(0.0, -1, shape, basePosition=[float(v) for v in centre],
                                        baseOrientation=list(quaternion_from_rpy(0.0, 0.0, yaw)),
                                        physicsClientId=self.client)

    def _build_room(self) -> None:
        hx, hy = self.scene.room_half
        wall_height, thickness = 3.0, 0.05
        self._box(np.array([0.0, 0.0, -thickness]), np.array([hx, hy, thickness]), self.scene.floor_colour)
        walls = [((hx + thickness, 0.0), (thickness, hy)), ((-hx - thickness, 0.0), (thickness, hy)),
                 ((0.0, hy + thickness), (hx, thickness)), ((0.0, -hy - thickness), (hx, thickness))]
        for ((x, y), (half_x, half_y)), colour in zip(walls, self.scene.wall_colours, strict=True):
            self._box(np.array([x, y, wall_height / 2]), np.array([half_x, half_y, wall_height / 2]), colour)
        for piece in self.scene.furniture:
            for centre, half in piece.boxes():
                self._box(centre, half, piece.colour, piece.yaw)

    def _texture(self, relative: str) -> int:
        if relative not in self._textures:
            target = Path(self._texture_dir.name) / f"{len(self._textures)}.png"
            greyscale_texture(DATA_DIR / relative, target)
            self._textures[relative] = pybullet.loadTexture(str(target), physicsClientId=self.client)
        return self._textures[relative]

    def _add_object(self, index: int, obj: SceneObject, trial: str) -> None:
        pose = self.scene.poses[trial][index]
        placement = obj.placement
        orientation = list(quaternion_from_rpy(0.0, 0.0, pose.yaw))
        shape = pybullet.createVisualShape(
            pybullet.GEOM_MESH, fileName=str(DATA_DIR / placement.mesh), meshScale=list(placement.mesh_scale),
            visualFramePosition=list(placement.visual_position),
            visualFrameOrientation=list(placement.visual_orientation),
            rgbaColor=[*obj.colour, 1.0], physicsClientId=self.client)
        body = pybullet.createMultiBody(0.0, -1, shape, basePosition=list(pose.position),
                                        baseOrientation=orientation, physicsClientId=self.client)
        if obj.asset.texture is not None:
            pybullet.changeVisualShape(body, -1, textureUniqueId=self._texture(obj.asset.texture),
                                       rgbaColor=[*obj.colour, 1.0], physicsClientId=self.client)
        self._bodies[body] = index
        if obj.detail is not None:
            c, s = math.cos(pose.yaw), math.sin(pose.yaw)
            dx, dy, dz = obj.detail.centre
            centre = pose.position + np.array([c * dx - s * dy, s * dx + c * dy, dz])
            part = self._box(centre, np.asarray(obj.detail.half_extents), obj.detail.colour, pose.yaw)
            self._bodies[part] = index

    def _add_cover(self, cover: Cover) -> None:
        shape = pybullet.createVisualShape(pybullet.GEOM_CYLINDER, radius=cover.radius, length=cover.height,
                                           rgbaColor=[*cover.colour, 1.0], physicsClientId=self.client)
        body = pybullet.createMultiBody(0.0, -1, shape, basePosition=[cover.x, cover.y, cover.z + cover.height / 2],
                                        physicsClientId=self.client)
        self._bodies[body] = -1

    def _stage(self, trial: str) -> np.ndarray:
        """Put the trial's objects and covers into the world; returns the body-id -> label table (object index
        + 1; 0 for a cover, which no mask shows)."""
        for body in self._bodies:
            pybullet.removeBody(body, physicsClientId=self.client)
        self._bodies = {}
        for index in sorted(self.scene.poses[trial]):
            self._add_object(index, self.scene.objects[index], trial)
        for cover in self.scene.covers[trial].values():
            self._add_cover(cover)
        table = np.zeros(max(self._bodies) + 1 if self._bodies else 1, np.int32)
        for body, index in self._bodies.items():
            table[body] = index + 1
        return table

    def stamp_ns(self, trial: str, frame_index: int) -> int:
        start = STAMP0_NS + (self.config.seed % 100_000) * 10 * 10**9
        return start + (TRIAL_GAP_NS if trial == "new" else 0) + frame_index * FRAME_PERIOD_NS

    def frames(self, trial: str) -> Iterator[Frame]:
        """Render the trial frame by frame."""
        if trial not in TRIALS:
            raise ValueError(f"unknown trial {trial!r}; expected one of {TRIALS}")
        config, realism, light = self.config, self.config.realism, self.lighting[trial]
        noise_seed = np.random.SeedSequence(config.seed, spawn_key=(7, TRIALS.index(trial)))
        depth_rng, mask_rng = (np.random.default_rng(seed) for seed in noise_seed.spawn(2))
        labels_of_body = self._stage(trial)
        present = sorted(self.scene.poses[trial])
        centres = np.array([world_centre(self.scene.objects[i], self.scene.poses[trial][i]) for i in present])
        id_of_label = np.zeros(len(self.scene.objects) + 1, np.int32)
        for index in present:
            id_of_label[index + 1] = self.instance_ids[trial][index]
        stats = TrialStats()
        self.stats.pop(trial, None)
        segmenter = config.segmenter
        segmenter_rng = np.random.default_rng(np.random.SeedSequence(config.seed, spawn_key=(11, TRIALS.index(trial))))
        trial_ids = set(self.instance_ids[trial].values())
        records = self.frame_labels[trial] = {}
        gain = np.asarray(light.gain, np.float32)
        for frame_index, T_world_cam in enumerate(self.trajectories[trial]):
            _, _, rgba, depth_buffer, segmentation = pybullet.getCameraImage(
                config.width, config.height, view_matrix(T_world_cam), self.projection,
                lightDirection=list(light.direction), lightColor=list(light.colour), lightDistance=8.0,
                shadow=1, lightAmbientCoeff=light.ambient, lightDiffuseCoeff=light.diffuse,
                lightSpecularCoeff=light.specular, renderer=pybullet.ER_TINY_RENDERER,
                physicsClientId=self.client)
            shape = (config.height, config.width)
            segmentation = np.asarray(segmentation, np.int32).reshape(shape)
            rgb = np.asarray(rgba, np.uint8).reshape(*shape, 4)[..., :3].astype(np.float32) * gain
            depth = linear_depth(np.asarray(depth_buffer, np.float32).reshape(shape))
            depth[segmentation < 0] = 0.0
            if realism.depth_noise:
                depth += depth_rng.standard_normal(shape, np.float32) * config.depth_noise * depth * depth
                depth = np.maximum(depth, 0.0)
            bodies = np.clip(segmentation, 0, len(labels_of_body) - 1)
            labels = np.where(segmentation >= 0, labels_of_body[bodies], 0)
            if realism.mask_noise:
                labels = jitter_mask_borders(labels, mask_rng)
            self._count(stats, labels, present, centres, T_world_cam)
            instances, stamp = id_of_label[labels], self.stamp_ns(trial, frame_index)
            if segmenter.active:
                instances, records[stamp] = apply_segmenter(instances, segmenter, segmenter_rng, trial_ids)
            yield Frame(stamp, np.clip(rgb + 0.5, 0, 255).astype(np.uint8), depth, instances, self.K.copy(),
                        T_world_cam.copy())
        self.stats[trial] = stats

    def _count(self, stats: TrialStats, labels: np.ndarray, present: list[int], centres: np.ndarray,
               T_world_cam: np.ndarray) -> None:
        pixels = np.bincount(labels.reshape(-1), minlength=len(self.scene.objects) + 1)
        camera = (centres - T_world_cam[:3, 3]) @ T_world_cam[:3, :3]
        z = camera[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.K[0, 0] * camera[:, 0] / z + self.K[0, 2]
            v = self.K[1, 1] * camera[:, 1] / z + self.K[1, 2]
        in_view = (z > 0.2) & (u >= 0) & (u < self.config.width) & (v >= 0) & (v < self.config.height)
        for row, index in enumerate(present):
            count = int(pixels[index + 1])
            stats.max_pixels[index] = max(stats.max_pixels.get(index, 0), count)
            area = count * float(z[row]) ** 2 if z[row] > 0 else 0.0
            stats.best_scaled_area[index] = max(stats.best_scaled_area.get(index, 0.0), area)
            if in_view[row]:
                stats.scaled_areas.setdefault(index, []).append(area)
        stats.frames += 1

    def occluded_objects(self) -> set[int]:
        """Objects mostly hidden while in view: in either trial, over the frames whose view contains the
        object's centre, the median of pixels * z^2 is below OCCLUDED_MEDIAN_RATIO of its best value."""
        occluded = set()
        for stats in self.stats.values():
            for index, areas in stats.scaled_areas.items():
                best = stats.best_scaled_area[index]
                if best > 0 and float(np.median(areas)) < OCCLUDED_MEDIAN_RATIO * best:
                    occluded.add(index)
        return occluded

    def ground_truth(self) -> dict:
        """gt.json content. `objects`: objects seen (>= MIN_SEEN_PIXELS mask pixels in some frame) in both
        trials, positions = centre of the object's world-axis-aligned visual bounding box (attached part
        included) in each trial, and `motion`: the rigid motion of its body frame from the reference to the
        new trial (world-frame `translation`, `yaw_deg` about world z). Ids seen in one trial only: `added`
        (new ids of objects added in the new trial), `removed` (reference ids of objects taken away),
        `hidden_in_reference` / `hidden_in_new` (objects in both trials that one trajectory never shows:
        new ids seen only in the new trial / reference ids seen only in the reference trial);
        `covered_in_reference` / `covered_in_new`: those of them under a cover in that trial (new ids / reference
        ids; a cover hides nearly always, so these are in the hidden lists, unless a frame saw under it). Every id with
        a mask of >= MIN_SEEN_PIXELS is in exactly one place (visibility counts the true masks, before the
        segmenter model). With the segmenter model active, `segmenter` holds its options and `frame_labels`
        what each output label is made of: trial -> stamp_ns -> label -> true id -> pixels (keys as strings)."""
        missing = [t for t in TRIALS if t not in self.stats or self.stats[t].frames != self.config.frames]
        if missing:
            raise RuntimeError(f"render the trials {missing} fully before asking for ground truth")
        seen = {t: {i for i, n in self.stats[t].max_pixels.items() if n >= MIN_SEEN_PIXELS} for t in TRIALS}
        occluded = self.occluded_objects()
        objects = []
        for index in sorted(seen["reference"] & seen["new"]):
            obj = self.scene.objects[index]
            positions = {t: world_centre(obj, self.scene.poses[t][index]) for t in TRIALS}
            objects.append({
                "new_id": self.instance_ids["new"][index],
                "reference_id": self.instance_ids["reference"][index],
                "category": obj.asset.category,
                "moved": index in self.scene.moved,
                "reference_position": [round(float(v), 5) for v in positions["reference"]],
                "new_position": [round(float(v), 5) for v in positions["new"]],
                "motion": body_motion(self.scene.poses["reference"][index], self.scene.poses["new"][index]),
                "name": obj.name,
                "symmetry_yaws_deg": list(obj.symmetry_yaws_deg),
                "tags": sorted({*obj.tags, *(("occluded",) if index in occluded else ())}),
            })
        both = seen["reference"] & seen["new"]
        only_new, only_reference = seen["new"] - both, seen["reference"] - both
        new_ids, reference_ids = self.instance_ids["new"], self.instance_ids["reference"]
        gt = {
            "format": GT_FORMAT,
            "scene_seed": self.config.seed,
            "objects": objects,
            "added": sorted(new_ids[i] for i in only_new & self.scene.added),
            "removed": sorted(reference_ids[i] for i in only_reference & self.scene.removed),
            "hidden_in_reference": sorted(new_ids[i] for i in only_new - self.scene.added),
            "hidden_in_new": sorted(reference_ids[i] for i in only_reference - self.scene.removed),
            "covered_in_reference": sorted(new_ids[i] for i in self.scene.covers["reference"]),
            "covered_in_new": sorted(reference_ids[i] for i in self.scene.covers["new"]),
        }
        if self.config.segmenter.active:
            gt["segmenter"] = asdict(self.config.segmenter)
            gt["frame_labels"] = {
                trial: {str(stamp): {str(label): {str(true_id): count for true_id, count in sorted(parts.items())}
                                     for label, parts in sorted(labels.items())}
                        for stamp, labels in self.frame_labels[trial].items()}
                for trial in TRIALS}
        return gt


@dataclass(frozen=True)
class TrialReport:
    name: str
    path: Path
    frames: int
    seconds: float
    bag_bytes: int


@dataclass(frozen=True)
class SimulationReport:
    ground_truth: dict
    trials: list[TrialReport]

    @property
    def moved_count(self) -> int:
        return sum(1 for obj in self.ground_truth["objects"] if obj["moved"])


def body_motion(reference: Pose, new: Pose) -> dict:
    """World-frame rigid motion of an upright body from its reference pose to its new one: T_new T_reference^-1."""
    yaw = new.yaw - reference.yaw
    c, s = math.cos(yaw), math.sin(yaw)
    rotated = np.array([c * reference.x - s * reference.y, s * reference.x + c * reference.y, reference.z])
    translation = np.array([new.x, new.y, new.z]) - rotated
    return {"translation": [round(float(v), 5) for v in translation],
            "yaw_deg": round(math.degrees(math.atan2(s, c)), 4)}


def directory_bytes(path: Path) -> int:
    if path.is_dir():
        return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
    return path.stat().st_size


def simulate(out_dir: Path, seed: int, *, frames: int = 300, width: int = 640, height: int = 480,
             move_fraction: float = 0.5, add: int = DEFAULT_ADDED, remove: int = DEFAULT_REMOVED,
             depth_noise: float = DEFAULT_DEPTH_NOISE_M, realism: Realism | None = None,
             num_objects: int | None = None, progress: bool = False,
             trial_format: TrialFormat = TrialFormat(), segmenter: Segmenter | None = None,
             cover: int = DEFAULT_COVERED) -> SimulationReport:
    """Write out_dir/reference/ and out_dir/new/ trial bags (recorded as trial_format says) and out_dir/gt.json
    (see SceneSimulator.ground_truth); masks as the segmenter model makes them (default: none, true masks);
    with progress, a progress bar per trial on stderr."""
    config = SimConfig(seed, frames, width, height, move_fraction, add, remove, depth_noise, num_objects,
                       realism if realism is not None else Realism(),
                       segmenter if segmenter is not None else Segmenter(), cover)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    reports = []
    with SceneSimulator(config) as simulator:
        for trial in TRIALS:
            start = time.perf_counter()
            rendered = tqdm(simulator.frames(trial), total=frames, desc=f"simulate {trial}", unit="frame",
                            disable=not progress)
            count = write_trial(out_dir / trial, rendered, trial_format=trial_format)
            reports.append(TrialReport(trial, out_dir / trial, count, time.perf_counter() - start,
                                       directory_bytes(out_dir / trial)))
        gt = simulator.ground_truth()
    (out_dir / "gt.json").write_text(json.dumps(gt, indent=1) + "\n")
    return SimulationReport(gt, reports)

