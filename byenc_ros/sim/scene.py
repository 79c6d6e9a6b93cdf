"""Scene layout for the trial simulator: asset catalogue, furniture, objects and their poses per trial.

Pure numpy (pybullet_data only locates the meshes). Every object is a pybullet_data mesh rescaled to
a household size, coloured from a palette, and placed upright (random yaw) on a furniture top or on
the floor of the room's inner region. Body frame of an object: origin at the centre of its bounding
box footprint, z = 0 at its lowest point.
"""

from __future__ import annotations

import colorsys
import functools
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pybullet_data
from scipy.spatial import cKDTree

from byenc_ros.conversions import quaternion_to_rotation

DATA_DIR = Path(pybullet_data.getDataPath())
RANDOM_URDF_COUNT = 500  # random_urdfs 000..499 only
THIN_M = 0.03  # smallest bounding-box side below which an object is tagged "thin"
# half extents (m) of the parts that tell near-duplicate copies apart: plate, post, bar, cube
DETAIL_SHAPES_M = ((0.02, 0.02, 0.005), (0.01, 0.01, 0.025), (0.025, 0.008, 0.008), (0.015, 0.015, 0.015))
MIN_MOVE_M = 0.3  # a moved object ends at least this far from where it was
NEAR_DUPLICATE_KINDS = ("part", "scale")  # copies told apart by an attached part / by their size alone
SCALE_STEP = (1.15, 1.2)  # each member of a "scale" group is this much larger than the next
COVER_GAP_M = 0.005  # a cover's wall stands this far outside the object's footprint circle, its top above the object
COVER_COLOURS = ("dark_grey", "black", "wood")

PALETTE: dict[str, tuple[float, float, float]] = {
    "white": (0.90, 0.90, 0.88),
    "light_grey": (0.68, 0.68, 0.68),
    "dark_grey": (0.36, 0.36, 0.37),
    "black": (0.10, 0.10, 0.11),
    "wood": (0.60, 0.43, 0.26),
    "red": (0.72, 0.13, 0.12),
    "blue": (0.16, 0.30, 0.66),
}
PALETTE_WEIGHTS = np.array([0.2, 0.15, 0.15, 0.1, 0.15, 0.12, 0.13])
HALF_PI = math.pi / 2
SYMMETRY_STEP_DEG = 5.0
SYMMETRY_SAMPLES = 20000  # surface points of the symmetry test


@dataclass(frozen=True)
class Asset:
    """A movable-object mesh of pybullet_data and how to make it a household object."""

    key: str
    category: str
    mesh: str  # relative to pybullet_data
    size_range: tuple[float, float]  # longest bounding-box side [m]
    upright_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    aspect: tuple[float, float, float] = (1.0, 1.0, 1.0)  # non-uniform scale of a unit mesh
    texture: str | None = None  # relative to pybullet_data; used as greyscale detail
    near_duplicate_ok: bool = True


def named_assets() -> list[Asset]:
    """The named household objects of pybullet_data."""
    return [
        Asset("mug", "mug", "objects/mug.obj", (0.09, 0.13)),
        Asset("duck", "duck", "duck.obj", (0.08, 0.15), (HALF_PI, 0.0, 0.0), texture="duckCM.png"),
        Asset("teddy", "teddy", "teddy2_VHACD_CHs.obj", (0.2, 0.35), (HALF_PI, 0.0, 0.0)),
        Asset("lego", "lego", "lego/lego.obj", (0.04, 0.08), (HALF_PI, 0.0, 0.0)),
        Asset("jenga", "jenga", "jenga/jenga.obj", (0.12, 0.18), aspect=(0.15, 0.05, 0.03),
              texture="jenga/jenga.png", near_duplicate_ok=False),
        Asset("domino", "domino", "domino/domino.obj", (0.05, 0.09), texture="domino/domino.jpg",
              near_duplicate_ok=False),
        Asset("soccerball", "soccerball", "soccerball.obj", (0.12, 0.22), texture="colors16.png"),
        Asset("tray", "tray", "tray/tray_textured.obj", (0.3, 0.4), texture="tray/tray.jpg",
              near_duplicate_ok=False),
        Asset("toy_cube", "toy", "toys/cube.obj", (0.05, 0.1)),
        Asset("toy_cylinder", "toy", "toys/cylinder.obj", (0.05, 0.1)),
        Asset("toy_prism", "toy", "toys/prism.obj", (0.05, 0.1)),
        Asset("shape_sorter", "toy", "toys/shape_sorter.obj", (0.15, 0.25), texture="table/table.png"),
        Asset("concave_box", "toy", "toys/concave_box.obj", (0.2, 0.3), texture="checker_grid.jpg",
              near_duplicate_ok=False),
    ]


def random_urdf_asset(index: int) -> Asset:
    """Mesh of pybullet_data/random_urdfs/<index>; only 000..499 exist in this catalogue."""
    if not 0 <= index < RANDOM_URDF_COUNT:
        raise ValueError(f"random_urdfs index {index} outside 0..{RANDOM_URDF_COUNT - 1}")
    mesh = f"random_urdfs/{index:03d}/{index:03d}.obj"
    return Asset(f"random_urdf_{index:03d}", "random_urdf", mesh, (0.06, 0.25))


@functools.lru_cache(maxsize=64)
def read_mesh(mesh: str) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) float64 vertices and (M, 3) triangle indices of an OBJ file (polygons fanned into triangles;
    vertices that no face references dropped)."""
    vertices: list[list[float]] = []
    faces: list[list[int]] = []
    with open(DATA_DIR / mesh, encoding="utf-8", errors="replace") as handle:
        for line in handle:
            if line.startswith("v "):
                vertices.append([float(value) for value in line.split()[1:4]])
            elif line.startswith("f "):
                corners = [int(token.split("/")[0]) for token in line.split()[1:]]
                corners = [c - 1 if c > 0 else len(vertices) + c for c in corners]
                faces.extend([corners[0], corners[i], corners[i + 1]] for i in range(1, len(corners) - 1))
    used, triangles = np.unique(np.asarray(faces, np.int64), return_inverse=True)
    return np.asarray(vertices, np.float64)[used], triangles.reshape(-1, 3)


def triangle_areas(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    a, b, c = (vertices[triangles[:, i]] for i in range(3))
    return np.linalg.norm(np.cross(b - a, c - a), axis=1) / 2


def mesh_area(placement: MeshPlacement) -> float:
    return float(triangle_areas(placement.vertices, placement.triangles).sum())


def surface_samples(vertices: np.ndarray, triangles: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """(count, 3) points drawn uniformly over the area of a triangle mesh."""
    area = triangle_areas(vertices, triangles)
    chosen = rng.choice(len(triangles), size=count, p=area / area.sum())
    a, b, c = (vertices[triangles[chosen, i]] for i in range(3))
    r1, r2 = np.sqrt(rng.random((count, 1))), rng.random((count, 1))
    return (1 - r1) * a + r1 * (1 - r2) * b + r1 * r2 * c


def quaternion_from_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """(x, y, z, w) of R = Rz(yaw) Ry(pitch) Rx(roll), pybullet's convention."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array([sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
                     cr * cp * sy - sr * sp * cy, cr * cp * cy + sr * sp * sy])


def yaw_rotation(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class MeshPlacement:
    """How pybullet must load a mesh so that its body frame follows the module convention."""

    mesh: str
    mesh_scale: tuple[float, float, float]
    visual_position: tuple[float, float, float]
    visual_orientation: tuple[float, float, float, float]
    vertices: np.ndarray = field(repr=False)  # (N, 3) body-frame vertices
    triangles: np.ndarray = field(repr=False)  # (M, 3) indices into vertices


def place_mesh(asset: Asset, longest_side: float) -> MeshPlacement:
    """Scale the asset's mesh to `longest_side`, stand it upright, centre it on its footprint."""
    raw, triangles = read_mesh(asset.mesh)
    raw = raw * np.asarray(asset.aspect)
    q = quaternion_from_rpy(*asset.upright_rpy)
    upright = raw @ quaternion_to_rotation(*q).T
    scale = longest_side / float(np.max(upright.max(axis=0) - upright.min(axis=0)))
    upright *= scale
    lo, hi = upright.min(axis=0), upright.max(axis=0)
    offset = np.array([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
    mesh_scale = tuple(float(v) for v in np.asarray(asset.aspect) * scale)
    return MeshPlacement(asset.mesh, mesh_scale, tuple(float(v) for v in offset), tuple(float(v) for v in q),
                         upright + offset, triangles)


@dataclass(frozen=True)
class DetailPart:
    """A small box of another colour attached to an object (part of the same instance)."""

    half_extents: tuple[float, float, float]
    centre: tuple[float, float, float]  # body frame of the object it is attached to
    colour: tuple[float, float, float]

    def vertices(self) -> np.ndarray:
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64)
        return corners * np.asarray(self.half_extents) + np.asarray(self.centre)

    def surface_samples(self, count: int, rng: np.random.Generator) -> np.ndarray:
        """(count, 3) points drawn uniformly over the box's faces."""
        half = np.asarray(self.half_extents)
        face_areas = np.array([half[1] * half[2], half[0] * half[2], half[0] * half[1]])
        axes = rng.choice(3, size=count, p=face_areas / face_areas.sum())
        points = rng.uniform(-1.0, 1.0, (count, 3))
        points[np.arange(count), axes] = rng.choice([-1.0, 1.0], size=count)
        return points * half + np.asarray(self.centre)


@dataclass(frozen=True)
class SceneObject:
    """A movable object: mesh, colour, optional attached detail, tags for gt.json."""

    name: str
    asset: Asset
    placement: MeshPlacement
    colour: tuple[float, float, float]
    detail: DetailPart | None
    tags: tuple[str, ...]

    @functools.cached_property
    def body_vertices(self) -> np.ndarray:
        """All body-frame vertices, detail part included."""
        if self.detail is None:
            return self.placement.vertices
        return np.vstack([self.placement.vertices, self.detail.vertices()])

    @functools.cached_property
    def symmetry_yaws_deg(self) -> tuple[float, ...]:
        """Yaws about the body z axis that map the object's surface, detail part included, onto itself: (0,) for
        an asymmetric object, (0, 180) for a box, every 5 degrees for a body of revolution (one that fits every
        30 degrees). A yaw fits when the 99th percentile of the distances from turned surface samples to the
        surface is within twice that of unturned ones (the sampling's own noise). Only multiples of 30 and 45
        degrees are tried: a small turn moves a small object's points less than the noise. Textures are not
        counted (they are finer than what a 1 cm cloud resolves)."""
        rng = np.random.default_rng(0)

        def samples(count: int) -> np.ndarray:
            points = surface_samples(self.placement.vertices, self.placement.triangles, count, rng)
            if self.detail is None:
                return points
            detail_area = 8 * np.prod(self.detail.half_extents) * np.sum(1 / np.asarray(self.detail.half_extents))
            detail_count = max(10, int(count * detail_area / mesh_area(self.placement)))
            return np.vstack([points, self.detail.surface_samples(detail_count, rng)])

        tree, probes = cKDTree(samples(SYMMETRY_SAMPLES)), samples(SYMMETRY_SAMPLES // 10)
        noise = np.quantile(tree.query(probes)[0], 0.99)
        fitting = [float(yaw) for yaw in sorted({*range(30, 360, 30), *range(45, 360, 45)})
                   if np.quantile(tree.query(probes @ yaw_rotation(math.radians(yaw)).T)[0], 0.99) <= 2.0 * noise]
        if all(yaw in fitting for yaw in range(30, 360, 30)):
            return tuple(float(yaw) for yaw in np.arange(0.0, 360.0, SYMMETRY_STEP_DEG))
        return (0.0, *fitting)

    @property
    def radius(self) -> float:
        """Footprint radius around the body origin."""
        return float(np.max(np.linalg.norm(self.body_vertices[:, :2], axis=1)))

    @property
    def height(self) -> float:
        return float(self.body_vertices[:, 2].max())


@dataclass(frozen=True)
class Pose:
    """Object pose: body origin (footprint centre, lowest point) in world, yaw about world z, support
    (index of the furniture piece it stands on, -1 for the floor)."""

    x: float
    y: float
    z: float
    yaw: float
    support: int

    @property
    def position(self) -> np.ndarray:
        return np.array([self.x, self.y, self.z])


def world_vertices(obj: SceneObject, pose: Pose) -> np.ndarray:
    return obj.body_vertices @ yaw_rotation(pose.yaw).T + pose.position


def world_centre(obj: SceneObject, pose: Pose) -> np.ndarray:
    """Centre of the world-axis-aligned bounding box of the object's visual geometry (detail included)."""
    vertices = world_vertices(obj, pose)
    return (vertices.min(axis=0) + vertices.max(axis=0)) / 2


@dataclass(frozen=True)
class Furniture:
    """A table (top on four legs) or a solid box piece (cabinet, bench), axis `yaw` in world."""

    kind: str
    x: float
    y: float
    yaw: float
    half_size: tuple[float, float]  # footprint half extents [m]
    height: float
    colour: tuple[float, float, float]
    top_thickness: float = 0.04
    leg_half: float = 0.025

    @property
    def has_legs(self) -> bool:
        return self.kind in ("table", "side_table")

    def boxes(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(world centre, half extents in the furniture frame) of each box making up the piece."""
        hx, hy = self.half_size
        if not self.has_legs:
            return [(np.array([self.x, self.y, self.height / 2]), np.array([hx, hy, self.height / 2]))]
        R = yaw_rotation(self.yaw)
        top = np.array([self.x, self.y, self.height - self.top_thickness / 2])
        boxes = [(top, np.array([hx, hy, self.top_thickness / 2]))]
        leg_height = self.height - self.top_thickness
        for sx in (-1, 1):
            for sy in (-1, 1):
                inset = 2 * self.leg_half
                local = np.array([sx * (hx - inset), sy * (hy - inset), leg_height / 2])
                centre = R @ local + np.array([self.x, self.y, 0.0])
                boxes.append((centre, np.array([self.leg_half, self.leg_half, leg_height / 2])))
        return boxes

    def to_local(self, x: float, y: float) -> tuple[float, float]:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        dx, dy = x - self.x, y - self.y
        return c * dx + s * dy, -s * dx + c * dy

    def circle_overlaps(self, x: float, y: float, r: float) -> bool:
        lx, ly = self.to_local(x, y)
        dx = max(abs(lx) - self.half_size[0], 0.0)
        dy = max(abs(ly) - self.half_size[1], 0.0)
        return dx * dx + dy * dy < r * r

    def circle_inside(self, x: float, y: float, r: float, margin: float) -> bool:
        lx, ly = self.to_local(x, y)
        return abs(lx) <= self.half_size[0] - r - margin and abs(ly) <= self.half_size[1] - r - margin

    def corners(self) -> np.ndarray:
        hx, hy = self.half_size
        local = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return local @ np.array([[c, s], [-s, c]]) + np.array([self.x, self.y])


def rectangles_overlap(a: Furniture, b: Furniture, gap: float) -> bool:
    """Separating-axis test of two footprints, each inflated by gap / 2."""
    for piece in (a, b):
        c, s = math.cos(piece.yaw), math.sin(piece.yaw)
        for axis, half in ((np.array([c, s]), piece.half_size[0]), (np.array([-s, c]), piece.half_size[1])):
            centre = axis @ np.array([piece.x, piece.y])
            other = b if piece is a else a
            projections = other.corners() @ axis
            if projections.min() > centre + half + gap or projections.max() < centre - half - gap:
                return False
    return True


@dataclass
class Scene:
    """Room, furniture, every object of both trials and its pose in each trial it is part of."""

    room_half: tuple[float, float]
    inner_half: tuple[float, float]
    floor_colour: tuple[float, float, float]
    wall_colours: list[tuple[float, float, float]]
    furniture: list[Furniture]
    objects: list[SceneObject]
    poses: dict[str, dict[int, Pose]]  # trial -> object index -> pose
    moved: set[int]
    added: set[int]
    removed: set[int]
    covers: dict[str, dict[int, Cover]] = field(default_factory=lambda: {"reference": {}, "new": {}})


@dataclass(frozen=True)
class Cover:
    """An upturned bin over an object in one trial: a closed cylinder standing on the object's support that no
    mask shows (the segmenter does not know it), so that trial's camera never sees the object."""

    x: float
    y: float
    z: float  # bottom
    radius: float
    height: float
    colour: tuple[float, float, float]


def cover_over(obj: SceneObject, pose: Pose, colour: tuple[float, float, float]) -> Cover:
    return Cover(pose.x, pose.y, pose.z, obj.radius + COVER_GAP_M, obj.height + COVER_GAP_M, colour)


def draw_covers(rng: np.random.Generator, objects: list[SceneObject], poses: dict[str, dict[int, Pose]],
                common: list[int], moved: set[int], count: int) -> dict[str, dict[int, Cover]]:
    """`count` objects of both trials under a cover in one of them, alternately the new trial (objects that stay
    where they were: their place is looked at but hidden) and the reference trial; fewer when too few objects."""
    covers: dict[str, dict[int, Cover]] = {"reference": {}, "new": {}}
    candidates = {"new": [i for i in common if i not in moved], "reference": list(common)}
    for turn in range(count):
        trial = ("new", "reference")[turn % 2]
        free = [i for i in candidates[trial] if all(i not in chosen for chosen in covers.values())]
        if not free:
            continue
        index = int(rng.choice(free))
        colour = jitter_colour(rng, PALETTE[COVER_COLOURS[int(rng.integers(len(COVER_COLOURS)))]])
        covers[trial][index] = cover_over(objects[index], poses[trial][index], colour)
    return covers


def jitter_colour(rng: np.random.Generator, rgb: tuple[float, float, float]) -> tuple[float, float, float]:
    """Slight shade jitter: common brightness +-7 %, per channel +-0.02."""
    shade = rng.uniform(0.93, 1.07)
    return tuple(float(np.clip(c * shade + rng.uniform(-0.02, 0.02), 0.0, 1.0)) for c in rgb)


class ColourSource:
    """Palette colours (household look) or, without palette, a distinct saturated hue per draw."""

    def __init__(self, rng: np.random.Generator, palette: bool):
        self.rng = rng
        self.palette = palette
        self.hue = rng.uniform()
        self.names = list(PALETTE)

    def draw(self, avoid: tuple[str, ...] = ()) -> tuple[str, tuple[float, float, float]]:
        if not self.palette:
            self.hue = (self.hue + 0.618034) % 1.0
            rgb = colorsys.hsv_to_rgb(self.hue, self.rng.uniform(0.75, 1.0), self.rng.uniform(0.75, 1.0))
            return f"hue_{self.hue:.3f}", (float(rgb[0]), float(rgb[1]), float(rgb[2]))
        choices = [i for i, name in enumerate(self.names) if name not in avoid]
        weights = PALETTE_WEIGHTS[choices] / PALETTE_WEIGHTS[choices].sum()
        name = self.names[int(self.rng.choice(choices, p=weights))]
        return name, jitter_colour(self.rng, PALETTE[name])


FURNITURE_KINDS = {
    # kind: (x half-size range, y half-size range, height range)
    "table": ((0.4, 0.65), (0.3, 0.45), (0.45, 0.75)),
    "side_table": ((0.25, 0.35), (0.25, 0.35), (0.5, 0.7)),
    "cabinet": ((0.35, 0.55), (0.2, 0.25), (0.5, 0.9)),
    "bench": ((0.45, 0.65), (0.17, 0.22), (0.4, 0.5)),
}


def furniture_colour(rng: np.random.Generator) -> tuple[float, float, float]:
    name = ["wood", "wood", "white", "light_grey", "dark_grey"][int(rng.integers(5))]
    return jitter_colour(rng, PALETTE[name])


def make_furniture(rng: np.random.Generator, inner_half: tuple[float, float]) -> list[Furniture]:
    """2-4 non-overlapping pieces inside the inner region, the first a table; a piece that finds no
    free spot is replaced by a side table."""
    count = int(rng.integers(2, 5))
    kinds = ["table"] + [str(k) for k in rng.choice(list(FURNITURE_KINDS), size=count - 1)]
    pieces: list[Furniture] = []
    for kind in kinds:
        for attempt in range(600):
            shape_kind = kind if attempt < 300 else "side_table"
            hx_range, hy_range, h_range = FURNITURE_KINDS[shape_kind]
            half = (float(rng.uniform(*hx_range)), float(rng.uniform(*hy_range)))
            x = float(rng.uniform(-inner_half[0], inner_half[0]))
            y = float(rng.uniform(-inner_half[1], inner_half[1]))
            yaw, height = float(rng.uniform(-math.pi, math.pi)), float(rng.uniform(*h_range))
            piece = Furniture(shape_kind, x, y, yaw, half, height, furniture_colour(rng))
            inside = bool(np.all(np.abs(piece.corners()) <= np.asarray(inner_half)))
            if inside and not any(rectangles_overlap(piece, other, 0.3) for other in pieces):
                pieces.append(piece)
                break
    return pieces


class Placer:
    """Rejection sampling of non-overlapping upright placements on furniture tops and the floor."""

    def __init__(self, rng: np.random.Generator, inner_half: tuple[float, float], furniture: list[Furniture]):
        self.rng = rng
        self.inner_half = inner_half
        self.furniture = furniture
        self.occupied: dict[int, tuple[float, float, float, int]] = {}  # object -> (x, y, r, support)

    def fits(self, obj: SceneObject, x: float, y: float, support: int) -> bool:
        r = obj.radius
        for ox, oy, other_r, other_support in self.occupied.values():
            if other_support == support and math.hypot(x - ox, y - oy) < r + other_r + 0.02:
                return False
        if support >= 0:
            return self.furniture[support].circle_inside(x, y, r, 0.01)
        if abs(x) > self.inner_half[0] - r or abs(y) > self.inner_half[1] - r:
            return False
        for piece in self.furniture:
            under_top = piece.has_legs and obj.height < piece.height - piece.top_thickness - 0.05
            if under_top and piece.circle_inside(x, y, r, 3 * piece.leg_half):
                continue
            if piece.circle_overlaps(x, y, r + 0.03):
                return False
        return True

    def sample(self, obj: SceneObject, index: int, away_from: np.ndarray | None = None) -> Pose | None:
        """Place object `index` (optionally at least MIN_MOVE_M from `away_from`); None if it does not fit."""
        areas = np.array([4 * p.half_size[0] * p.half_size[1] for p in self.furniture])
        p_support = np.concatenate([[0.4], 0.6 * areas / areas.sum()])
        for _ in range(400):
            support = int(self.rng.choice(len(p_support), p=p_support)) - 1
            if support >= 0:
                piece = self.furniture[support]
                lx = self.rng.uniform(-piece.half_size[0], piece.half_size[0])
                ly = self.rng.uniform(-piece.half_size[1], piece.half_size[1])
                c, s = math.cos(piece.yaw), math.sin(piece.yaw)
                x, y, z = piece.x + c * lx - s * ly, piece.y + s * lx + c * ly, piece.height
            else:
                x = self.rng.uniform(-self.inner_half[0], self.inner_half[0])
                y = self.rng.uniform(-self.inner_half[1], self.inner_half[1])
                z = 0.0
            if away_from is not None and np.linalg.norm(np.array([x, y, z]) - away_from) < MIN_MOVE_M:
                continue
            if self.fits(obj, float(x), float(y), support):
                self.occupied[index] = (float(x), float(y), obj.radius, support)
                return Pose(float(x), float(y), float(z), float(self.rng.uniform(-math.pi, math.pi)), support)
        return None

    def keep(self, obj: SceneObject, index: int, pose: Pose) -> None:
        self.occupied[index] = (pose.x, pose.y, obj.radius, pose.support)


class ObjectFactory:
    """Draws objects: singles never share a mesh; near-duplicate groups share mesh, size and colour."""

    def __init__(self, rng: np.random.Generator, colours: ColourSource):
        self.rng = rng
        self.colours = colours
        self.named = named_assets()
        self.random_left = [int(i) for i in rng.permutation(RANDOM_URDF_COUNT)]
        self.count = 0

    def next_asset(self, near_duplicate: bool = False) -> Asset:
        usable = [a for a in self.named if a.near_duplicate_ok or not near_duplicate]
        if usable and self.rng.uniform() < 0.55:
            asset = usable[int(self.rng.integers(len(usable)))]
            self.named.remove(asset)
            return asset
        while True:  # pybullet_data ships a mesh of NaN vertices (random_urdfs/168): never an object
            asset = random_urdf_asset(self.random_left.pop())
            if np.isfinite(read_mesh(asset.mesh)[0]).all():
                return asset

    def make(self, asset: Asset, placement: MeshPlacement, colour: tuple[float, float, float],
             detail: DetailPart | None, tags: tuple[str, ...]) -> SceneObject:
        extent = placement.vertices.max(axis=0) - placement.vertices.min(axis=0)
        if float(extent.min()) < THIN_M:
            tags = (*tags, "thin")
        self.count += 1
        return SceneObject(f"{asset.key}_{self.count:02d}", asset, placement, colour, detail, tags)

    def single(self) -> SceneObject:
        asset = self.next_asset()
        _, colour = self.colours.draw()
        return self.make(asset, place_mesh(asset, float(self.rng.uniform(*asset.size_range))), colour, None, ())

    def detail_part(self, placement: MeshPlacement, half_extents: tuple[float, float, float],
                    colour: tuple[float, float, float]) -> DetailPart:
        """A small box resting on the object's highest point, pulled a little towards its centre."""
        top = placement.vertices[int(np.argmax(placement.vertices[:, 2]))]
        centre = (0.7 * float(top[0]), 0.7 * float(top[1]), float(top[2]) + half_extents[2])
        return DetailPart(half_extents, centre, colour)

    def group(self, size: int, kind: str) -> list[SceneObject]:
        """Copies of one product (mesh and colour); tags "near_duplicate" and "near_duplicate_<kind>".

        part: the same size, each copy but the first carries a small part, all parts in one colour and each
        of another shape, so only the part's geometry tells two copies apart. scale: no part, each copy
        SCALE_STEP larger than the next (nested bowls, two sizes of one can), so only the size does."""
        if kind not in NEAR_DUPLICATE_KINDS:
            raise ValueError(f"near-duplicate kind {kind!r}; known: {', '.join(NEAR_DUPLICATE_KINDS)}")
        if not 2 <= size <= len(DETAIL_SHAPES_M) + 1:
            raise ValueError(f"near-duplicate group of {size}: 2 to {len(DETAIL_SHAPES_M) + 1} copies")
        asset = self.next_asset(near_duplicate=True)
        colour_name, colour = self.colours.draw()
        tags = ("near_duplicate", f"near_duplicate_{kind}")
        if kind == "scale":
            smallest = float(self.rng.uniform(*asset.size_range))
            steps = np.cumprod([1.0, *self.rng.uniform(*SCALE_STEP, size - 1)])
            return [self.make(asset, place_mesh(asset, smallest * float(step)), colour, None, tags)
                    for step in steps]
        _, part_colour = self.colours.draw((colour_name,))
        base_size = float(self.rng.uniform(*asset.size_range))
        placement = place_mesh(asset, base_size)
        shapes = [DETAIL_SHAPES_M[int(i)] for i in self.rng.permutation(len(DETAIL_SHAPES_M))[: size - 1]]
        parts = [None, *(self.detail_part(placement, shape, part_colour) for shape in shapes)]
        return [self.make(asset, placement, colour, part, tags) for part in parts]


def make_objects(factory: ObjectFactory, count: int, near_duplicates: bool,
                 kind_rng: np.random.Generator) -> list[SceneObject]:
    """`count` objects; with near_duplicates, 1-3 groups of 2-4 copies among them (at most half of all), each
    group's kind ("part" or "scale", equally likely) drawn from kind_rng."""
    rng = factory.rng
    objects: list[SceneObject] = []
    if near_duplicates:
        for _ in range(int(rng.integers(1, 4))):
            size = int(rng.integers(2, 5))
            if len(objects) + size > count // 2:
                break
            objects.extend(factory.group(size, NEAR_DUPLICATE_KINDS[int(kind_rng.integers(2))]))
    while len(objects) < count:
        objects.append(factory.single())
    return objects


def generate_scene(rng: np.random.Generator, num_objects: int | None = None, move_fraction: float = 0.5,
                   add: int = 0, remove: int = 0, palette: bool = True,
                   near_duplicates: bool = True, cover: int = 0) -> Scene:
    """Room, furniture, reference objects, the new trial's changes (moved, added, removed) and `cover` objects
    hidden under a cover in one of the trials (see draw_covers).

    Room, object choice, colours, layout, near-duplicate kinds and covers draw from separate streams of `rng`, so
    the palette option changes colours only and the covers change nothing else.
    """
    if not 0.0 <= move_fraction <= 1.0:
        raise ValueError(f"move fraction {move_fraction} outside [0, 1]")
    room_rng, object_rng, colour_rng, rng, kind_rng, cover_rng = rng.spawn(6)
    count = int(object_rng.integers(15, 31)) if num_objects is None else int(num_objects)
    if count < 1 or remove > count or add < 0 or remove < 0 or cover < 0:
        raise ValueError(f"cannot remove {remove} / add {add} / cover {cover} with {count} objects")
    inner_half = (float(room_rng.uniform(1.5, 1.8)), float(room_rng.uniform(1.2, 1.5)))
    room_half = (inner_half[0] + 1.5, inner_half[1] + 1.5)
    floor_name = ["wood", "light_grey", "dark_grey"][int(room_rng.integers(3))]
    floor_colour = jitter_colour(room_rng, PALETTE[floor_name])
    wall_colours = [jitter_colour(room_rng, (0.85, 0.84, 0.8)) for _ in range(4)]
    furniture = make_furniture(room_rng, inner_half)
    factory = ObjectFactory(object_rng, ColourSource(colour_rng, palette))
    candidates = make_objects(factory, count, near_duplicates, kind_rng)

    reference = Placer(rng, inner_half, furniture)
    objects: list[SceneObject] = []
    reference_poses: dict[int, Pose] = {}
    for candidate in rng.permutation(len(candidates)):  # objects that find no free spot are left out
        pose = reference.sample(candidates[candidate], len(objects))
        if pose is not None:
            reference_poses[len(objects)] = pose
            objects.append(candidates[candidate])
    if remove > len(objects):
        raise ValueError(f"cannot remove {remove}: only {len(objects)} objects fit the scene")
    removed = {int(i) for i in rng.choice(len(objects), size=remove, replace=False)}
    common = [i for i in range(len(objects)) if i not in removed]
    moved = {int(i) for i in rng.choice(common, size=round(move_fraction * len(common)), replace=False)}

    new = Placer(rng, inner_half, furniture)
    new_poses: dict[int, Pose] = {}
    for index in common:
        if index not in moved:
            new.keep(objects[index], index, reference_poses[index])
            new_poses[index] = reference_poses[index]
    for index in sorted(moved):
        pose = new.sample(objects[index], index, away_from=reference_poses[index].position)
        if pose is None:  # no free spot far enough away: the object stays and does not count as moved
            pose = reference_poses[index]
            new.keep(objects[index], index, pose)
        new_poses[index] = pose
    moved = {i for i in moved if new_poses[i] != reference_poses[i]}
    added: set[int] = set()
    for _ in range(add):
        candidate = factory.single()
        pose = new.sample(candidate, len(objects))
        if pose is not None:
            new_poses[len(objects)] = pose
            added.add(len(objects))
            objects.append(candidate)
    poses = {"reference": reference_poses, "new": new_poses}
    covers = draw_covers(cover_rng, objects, poses, common, moved, cover)
    return Scene(room_half, inner_half, floor_colour, wall_colours, furniture, objects, poses, moved, added,
                 removed, covers)
