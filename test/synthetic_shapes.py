"""Synthetic partial observations of simple objects, for encoder tests and benchmarks.

Each object is a box, cylinder or sphere with its own size and two-tone colour. A view places a
camera at a random distance, azimuth and elevation, keeps the surface points that face it (exact
visibility for convex shapes), adds depth noise along the viewing rays and expresses the points in
the camera optical frame, centred on their mean, like `Observation.points`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SHAPES = ("box", "cylinder", "sphere")


@dataclass(frozen=True)
class ShapeObject:
    """A synthetic object: shape kind, dimensions in metres (box: x, y, z; cylinder: r, r, h; sphere:
    r, r, r), main and top colours (RGB in [0, 1])."""

    shape: str
    dims: tuple[float, float, float]
    color: tuple[float, float, float]
    top_color: tuple[float, float, float]


def random_objects(
    count: int,
    rng: np.random.Generator,
    near_duplicates: int = 0,
    size_spread: float = 0.1,
    color_spread: float = 0.08,
) -> list[ShapeObject]:
    """`count` random objects; the last `near_duplicates` copy one of the others with sizes scaled
    within +-size_spread and colours moved within +-color_spread."""
    if not 0 <= near_duplicates < count:
        raise ValueError(f"near_duplicates must be in [0, {count}), got {near_duplicates}")
    objects: list[ShapeObject] = []
    for _ in range(count - near_duplicates):
        shape = SHAPES[int(rng.integers(0, len(SHAPES)))]
        if shape == "box":
            dims = tuple(float(d) for d in rng.uniform(0.05, 0.4, 3))
        elif shape == "cylinder":
            radius = float(rng.uniform(0.03, 0.2))
            dims = (radius, radius, float(rng.uniform(0.05, 0.4)))
        else:
            dims = (float(rng.uniform(0.04, 0.2)),) * 3
        objects.append(ShapeObject(shape, dims, _color(rng.random(3)), _color(rng.random(3))))
    for _ in range(near_duplicates):
        base = objects[int(rng.integers(0, count - near_duplicates))]
        scale = rng.uniform(1.0 - size_spread, 1.0 + size_spread, 3)
        if base.shape == "cylinder":
            scale[1] = scale[0]
        elif base.shape == "sphere":
            scale[:] = scale[0]
        dims = tuple(float(d) for d in np.asarray(base.dims) * scale)
        objects.append(
            ShapeObject(
                base.shape,
                dims,
                _color(np.asarray(base.color) + rng.uniform(-color_spread, color_spread, 3)),
                _color(np.asarray(base.top_color) + rng.uniform(-color_spread, color_spread, 3)),
            )
        )
    return objects


def _color(values: np.ndarray) -> tuple[float, float, float]:
    r, g, b = np.clip(values, 0.0, 1.0)
    return float(r), float(g), float(b)


def _surface_samples(obj: ShapeObject, count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Uniform surface points and outward normals of an object centred at the origin, z up."""
    if obj.shape == "sphere":
        normals = rng.normal(size=(count, 3))
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        return normals * obj.dims[0], normals
    if obj.shape == "box":
        half = np.asarray(obj.dims) / 2.0
        areas = np.array([half[1] * half[2], half[0] * half[2], half[0] * half[1]]).repeat(2)
        faces = rng.choice(6, size=count, p=areas / areas.sum())
        points = rng.uniform(-half, half, size=(count, 3))
        axis, sign = faces // 2, np.where(faces % 2 == 0, 1.0, -1.0)
        points[np.arange(count), axis] = sign * half[axis]
        normals = np.zeros((count, 3))
        normals[np.arange(count), axis] = sign
        return points, normals
    radius, height = obj.dims[0], obj.dims[2]
    side_area, cap_area = 2 * np.pi * radius * height, np.pi * radius**2
    on_side = rng.random(count) < side_area / (side_area + 2 * cap_area)
    theta = rng.uniform(0.0, 2 * np.pi, count)
    rho = np.where(on_side, radius, radius * np.sqrt(rng.random(count)))
    cap_z = np.where(rng.random(count) < 0.5, 1.0, -1.0) * height / 2
    z = np.where(on_side, rng.uniform(-height / 2, height / 2, count), cap_z)
    points = np.stack([rho * np.cos(theta), rho * np.sin(theta), z], axis=1)
    normals = np.where(on_side[:, None], np.stack([np.cos(theta), np.sin(theta), 0 * theta], axis=1), 0.0)
    normals[~on_side, 2] = np.sign(z[~on_side])
    return points, normals


def partial_view(
    obj: ShapeObject,
    rng: np.random.Generator,
    num_points: int,
    depth_noise_m: float = 0.002,
    brightness_range: tuple[float, float] = (0.85, 1.15),
) -> np.ndarray:
    """One camera-frame partial observation with about `num_points` points -> (n, 6) float32.

    Colours get a per-view brightness factor drawn from brightness_range (lighting / exposure changes)
    and per-point noise."""
    distance = rng.uniform(0.8, 2.0)
    azimuth, elevation = rng.uniform(0.0, 2 * np.pi), np.radians(rng.uniform(10.0, 60.0))
    camera = distance * np.array(
        [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)]
    )
    points, normals = _surface_samples(obj, 3 * num_points, rng)
    visible = ((camera - points) * normals).sum(axis=1) > 0
    points = points[visible][:num_points]
    top = points[:, 2] > 0.35 * obj.dims[2] if obj.shape != "sphere" else points[:, 2] > 0.5 * obj.dims[2]
    colors = np.where(top[:, None], obj.top_color, obj.color) * rng.uniform(*brightness_range)
    colors += rng.normal(0.0, 0.02, (len(points), 3))
    forward = -camera / distance
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    cam_points = (points - camera) @ np.stack([right, down, forward], axis=1)
    rays = cam_points / np.linalg.norm(cam_points, axis=1, keepdims=True)
    cam_points += rays * rng.normal(0.0, depth_noise_m, (len(points), 1))
    cam_points -= cam_points.mean(axis=0)
    return np.hstack([cam_points, np.clip(colors, 0.0, 1.0)]).astype(np.float32)


def make_scene(
    num_objects: int,
    views_per_object: int,
    seed: int,
    points_range: tuple[int, int] = (2000, 8000),
    near_duplicates: int = 0,
    size_spread: float = 0.1,
    color_spread: float = 0.08,
) -> tuple[list[ShapeObject], list[np.ndarray], np.ndarray]:
    """Objects (see `random_objects`) and `views_per_object` partial views of each
    -> (objects, points_list, labels)."""
    rng = np.random.default_rng(seed)
    objects = random_objects(num_objects, rng, near_duplicates, size_spread, color_spread)
    return (objects, *views_of(objects, views_per_object, rng, points_range))


def views_of(
    objects: list[ShapeObject],
    views_per_object: int,
    rng: np.random.Generator,
    points_range: tuple[int, int] = (2000, 8000),
) -> tuple[list[np.ndarray], np.ndarray]:
    """New partial views of given objects (e.g. a second trial) -> (points_list, labels = object index)."""
    points_list = [
        partial_view(obj, rng, int(rng.integers(points_range[0], points_range[1] + 1)))
        for obj in objects
        for _ in range(views_per_object)
    ]
    return points_list, np.repeat(np.arange(len(objects)), views_per_object)
