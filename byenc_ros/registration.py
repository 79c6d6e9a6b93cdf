"""Rigid motion of one object between the trials: its reference instance cloud registered onto its new one.

Objects are moved upright (world z up) with any yaw, and each trial sees them from its own trajectory, so
both clouds are partial. Fused clouds of far or small objects carry a halo of depth noise (sigma grows with
depth squared) and mask-border points: for finding the motion, a point with fewer neighbours within 1.5 voxels
than `density_share` of the cloud's median count is dropped (at least half the points stay: the surface is where
the frames agree); fitness, reverse fitness and rmse of the found motion are measured on all points. Coarse:
align the centroids and try `yaw_steps` yaws about world z; fine: point-to-plane ICP from each of the best few
yaws (a fit that runs off, fitting worse than where it started, keeps its coarse start: scene 8301, a mug's 98-point
reference cloud let the ICP slide 13 cm down), and the chosen fit polished by ICP at half the voxel and
distance (kept when no worse). The ICP is constrained to a yaw and a shift (4 DoF, `upright`, the default): on
partial 1 cm clouds a free 6-DoF fit tilts the object by a few degrees and turns it by more (dev scenes
5102-5106 / 5201-5205: median rotation error 5.6 deg with 6 DoF, 3.2 with 4). Fitness is measured from the new
cloud (the share of its points with a reference point within `max_distance_m`), so a partial new view of a
complete reference is not penalised; `reverse_fitness` is the same share of the reference's points, for telling
a small object from part of a larger one. Each fit scores its fitness, less its inlier rmse as a share of
`max_distance_m`, less `colour_weight` times the mean colour difference of matched points (colours divided by
each cloud's mean, so exposure changes cancel): a box whose shape fits four yaws but whose faces differ in
colour fits one. A truly symmetric object still fits several yaws equally well: of the fits within `tie_score`
of the best, the smallest rotation is kept (an unmoved cylinder reports no rotation, not an arbitrary one).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from byenc_ros.conversions import rotation_to_quaternion

MAX_DISTANCE_M = 0.02  # default inlier distance of a registration: fitness and rmse are measured within it
# the sizes `size_gain` tries: the reference cloud scaled by 0.75 ... 1 ... 1/0.75 in 11 steps of about 6 %
SIZE_SCALES = tuple(0.75 ** (k / 5) for k in range(-5, 6))


@dataclass(frozen=True)
class RigidMotion:
    """transform: (4, 4) world-frame motion taking the reference cloud onto the new one; fitness: share of the
    new cloud's points with a moved reference point within the registration's max distance; reverse_fitness:
    the same share of the moved reference cloud's points (low when the reference object is larger or of
    another shape); rmse of the new points' inlier distances [m]."""

    transform: np.ndarray
    fitness: float
    rmse: float
    reverse_fitness: float

    @property
    def overlap(self) -> float:
        """The smaller of the two fitnesses: how well the two clouds cover each other."""
        return min(self.fitness, self.reverse_fitness)

    @property
    def translation(self) -> np.ndarray:
        return self.transform[:3, 3]

    @property
    def rotation_deg(self) -> float:
        """Angle of the rotation part [deg]."""
        return _rotation_deg(self.transform[:3, :3])

    def moved_distance(self, point: np.ndarray) -> float:
        """How far the motion carries a point (e.g. the reference centroid) [m]."""
        return float(np.linalg.norm(self.transform[:3, :3] @ point + self.transform[:3, 3] - point))

    def to_payload(self) -> dict:
        """{"translation": [x, y, z], "rotation_xyzw": [x, y, z, w], "fitness", "rmse"} for the payload."""
        return {"translation": [float(v) for v in self.translation],
                "rotation_xyzw": list(rotation_to_quaternion(self.transform[:3, :3])),
                "fitness": float(self.fitness), "reverse_fitness": float(self.reverse_fitness),
                "rmse": float(self.rmse)}


def _point_cloud(points: np.ndarray, voxel_size_m: float) -> o3d.geometry.PointCloud:
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points[:, :3], np.float64)))
    return cloud.voxel_down_sample(voxel_size_m) if voxel_size_m > 0 else cloud


def _estimate_normals(cloud: o3d.geometry.PointCloud, voxel_size_m: float) -> None:
    """Normals of a voxel cloud (for point-to-plane ICP) from its neighbours within 3 voxels."""
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3.0 * voxel_size_m, max_nn=20))


def denoised(cloud: np.ndarray, radius_m: float, density_share: float) -> np.ndarray:
    """The rows of an (N, >=3) cloud with at least density_share of the median neighbour count within radius_m."""
    counts = cKDTree(cloud[:, :3]).query_ball_point(cloud[:, :3], radius_m, return_length=True)
    return cloud[counts >= density_share * np.median(counts)]


def _yaw_about(centre: np.ndarray, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = centre - T[:3, :3] @ centre
    return T


def _colours(cloud: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Colours of `points` (a subsample of cloud's XYZ) divided by the cloud's mean colour (exposure-free)."""
    rgb = np.asarray(cloud[:, 3:6], np.float64)
    tree = o3d.geometry.KDTreeFlann(_point_cloud(cloud, 0.0))
    rows = [tree.search_knn_vector_3d(p, 1)[1][0] for p in points]
    return rgb[rows] / np.maximum(rgb.mean(axis=0), 1e-3)


def _upright_icp(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud, start: np.ndarray,
                 max_distance_m: float, iterations: int) -> np.ndarray:
    """Point-to-plane ICP whose motion is a yaw about world z plus a translation (4 DoF): each step solves the
    linearised point-to-plane least squares for the turn about the matched points' centroid and the shift."""
    points, target_points = np.asarray(source.points), np.asarray(target.points)
    normals = np.asarray(target.normals)
    tree = cKDTree(target_points)
    T = start.copy()
    for _ in range(iterations):
        moved = points @ T[:3, :3].T + T[:3, 3]
        distances, rows = tree.query(moved, distance_upper_bound=max_distance_m)
        matched = np.isfinite(distances)
        if matched.sum() < 4:
            break
        p, q, n = moved[matched], target_points[rows[matched]], normals[rows[matched]]
        centre = p.mean(axis=0)
        d = p - centre
        A = np.column_stack([n[:, 1] * d[:, 0] - n[:, 0] * d[:, 1], n])
        b = -np.einsum("ij,ij->i", p - q, n)
        yaw, *shift = np.linalg.solve(A.T @ A + 1e-9 * np.eye(4), A.T @ b)
        step = _yaw_about(centre, float(yaw))
        step[:3, 3] += shift
        T = step @ T
        if abs(yaw) < 1e-6 and np.linalg.norm(shift) < 1e-7:
            break
    return T


def _icp(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud, start: np.ndarray, max_distance_m: float,
         iterations: int, upright: bool) -> np.ndarray:
    """new -> reference transform from point-to-plane ICP (target normals needed): 4 DoF when upright, else 6."""
    if upright:
        return _upright_icp(source, target, start, max_distance_m, iterations)
    return o3d.pipelines.registration.registration_icp(
        source, target, max_distance_m, start, o3d.pipelines.registration.TransformationEstimationPointToPlane(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=iterations)).transformation


def register(reference: np.ndarray, new: np.ndarray, voxel_size_m: float = 0.01, max_distance_m: float = MAX_DISTANCE_M,
             yaw_steps: int = 36, refine: int = 6, tie_score: float = 0.02, colour_weight: float = 0.5,
             iterations: int = 50, upright: bool = True, density_share: float = 0.7) -> RigidMotion:
    """Motion of an object from its reference cloud to its new cloud ((N, 3) world XYZ or (N, 6) XYZ + RGB in
    [0, 1]; with colours, a fit whose matched points also agree in colour wins among geometric near-ties).
    upright: the object stands on a support in both trials (world z up), so the motion is a yaw and a shift
    (4-DoF ICP); False: any rotation (6-DoF ICP). density_share: see the module docstring (0 keeps every point)."""
    if len(reference) < 3 or len(new) < 3:
        raise ValueError(f"registration needs >= 3 points per cloud, got {len(reference)} and {len(new)}")
    full_source, full_target = _point_cloud(new, voxel_size_m), _point_cloud(reference, voxel_size_m)
    reference, new = (denoised(cloud, 1.5 * voxel_size_m, density_share) for cloud in (reference, new))
    source, target = _point_cloud(new, voxel_size_m), _point_cloud(reference, voxel_size_m)
    for cloud in (source, target):
        _estimate_normals(cloud, voxel_size_m)
    source_centre, target_centre = np.asarray(source.get_center()), np.asarray(target.get_center())
    coloured = reference.shape[1] >= 6 and new.shape[1] >= 6
    source_colours = _colours(new, np.asarray(source.points)) if coloured else None
    target_colours = _colours(reference, np.asarray(target.points)) if coloured else None
    target_tree = o3d.geometry.KDTreeFlann(target)

    def coarse_score(T: np.ndarray) -> float:
        """Fitness, less the inlier rmse as a share of max_distance_m: near a fit, many yaws keep every point
        within max_distance_m, the right one keeps them closest."""
        result = o3d.pipelines.registration.evaluate_registration(source, target, max_distance_m, T)
        return result.fitness - result.inlier_rmse / max_distance_m

    def colour_error(T: np.ndarray) -> float:
        """Mean colour difference of the new points and their nearest reference points after T (the mean, not
        the median: a differently coloured face is a minority of the points)."""
        if source_colours is None:
            return 0.0
        moved = np.asarray(source.points) @ T[:3, :3].T + T[:3, 3]
        nearest = [target_tree.search_knn_vector_3d(p, 1)[1][0] for p in moved]
        return float(np.abs(source_colours - target_colours[nearest]).sum(axis=1).mean())

    # new -> reference candidates: yaw about the new centroid, then the centroids aligned
    shift = np.eye(4)
    shift[:3, 3] = target_centre - source_centre
    coarse = [shift @ _yaw_about(source_centre, 2.0 * math.pi * k / yaw_steps) for k in range(yaw_steps)]
    ranked = sorted(((coarse_score(T), T) for T in coarse), key=lambda scored: scored[0], reverse=True)[:refine]
    fits = []
    for start_score, start in ranked:
        T = _icp(source, target, start, max_distance_m, iterations, upright)
        geometric = coarse_score(T)
        if geometric < start_score:  # ICP ran off (too few points or poor normals to constrain it): keep the start
            T, geometric = start, start_score
        fits.append((geometric - colour_weight * colour_error(T), T))
    best = max(score for score, _ in fits)
    chosen = min((T for score, T in fits if score >= best - tie_score), key=lambda T: _rotation_deg(T[:3, :3]))
    T = _refined(new, reference, chosen, voxel_size_m / 2.0, max_distance_m / 2.0, iterations, upright)
    forward = o3d.pipelines.registration.evaluate_registration(full_source, full_target, max_distance_m, T)
    reverse = o3d.pipelines.registration.evaluate_registration(full_target, full_source, max_distance_m,
                                                               np.linalg.inv(T))
    return RigidMotion(np.linalg.inv(T), float(forward.fitness), float(forward.inlier_rmse), float(reverse.fitness))


def _rotation_deg(R: np.ndarray) -> float:
    return math.degrees(math.acos(float(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def _refined(new: np.ndarray, reference: np.ndarray, start: np.ndarray, voxel_size_m: float, max_distance_m: float,
             iterations: int, upright: bool) -> np.ndarray:
    """A new -> reference transform polished by point-to-plane ICP at a finer scale (kept when no worse)."""
    source, target = _point_cloud(new, voxel_size_m), _point_cloud(reference, voxel_size_m)
    for cloud in (source, target):
        _estimate_normals(cloud, voxel_size_m)
    before = o3d.pipelines.registration.evaluate_registration(source, target, max_distance_m, start)
    T = _icp(source, target, start, max_distance_m, iterations, upright)
    after = o3d.pipelines.registration.evaluate_registration(source, target, max_distance_m, T)
    return start if after.fitness < before.fitness else T


def size_gain(reference: np.ndarray, new: np.ndarray, motion: RigidMotion, scales: tuple[float, ...] = SIZE_SCALES,
              voxel_size_m: float = 0.01, max_distance_m: float = MAX_DISTANCE_M, rmse_weight: float = 0.5,
              iterations: int = 10, density_share: float = 0.7) -> float:
    """How much better the reference cloud fits the new one at another size than at its own: the reference cloud
    moved by `motion`, scaled by each of `scales` about its centroid and fitted by upright ICP (kept unfitted when
    the ICP runs off), scores the overlap of the two voxel clouds less rmse_weight times their inlier rmse as a
    share of max_distance_m, both clouds `denoised`; the gain is the best score less the score at scale 1 (>= 0).
    The same object fits best at its own size (gain 0), a twin of another size at 0.8-0.87 or 1.15-1.2 of it,
    however partial the clouds (only their overlap is measured)."""
    reference, new = (denoised(cloud, 1.5 * voxel_size_m, density_share) for cloud in (reference, new))
    moved = np.asarray(reference[:, :3], np.float64) @ motion.transform[:3, :3].T + motion.transform[:3, 3]
    centre = moved.mean(axis=0)
    target = _point_cloud(new, voxel_size_m)
    _estimate_normals(target, voxel_size_m)
    target_points = np.asarray(target.points)
    target_tree = cKDTree(target_points)

    def fit_score(points: np.ndarray) -> float:
        forward, _ = target_tree.query(points)
        reverse, _ = cKDTree(points).query(target_points)
        forward_inliers, reverse_inliers = forward < max_distance_m, reverse < max_distance_m
        inliers = np.concatenate([forward[forward_inliers], reverse[reverse_inliers]])
        rmse = math.sqrt(float(np.mean(inliers ** 2))) if forward_inliers.any() else max_distance_m
        overlap = min(float(np.mean(forward_inliers)), float(np.mean(reverse_inliers)))
        return overlap - rmse_weight * rmse / max_distance_m

    def score(scale: float) -> float:
        source = _point_cloud((moved - centre) * scale + centre, voxel_size_m)
        T = _upright_icp(source, target, np.eye(4), max_distance_m, iterations)
        points = np.asarray(source.points)
        return max(fit_score(points), fit_score(points @ T[:3, :3].T + T[:3, 3]))

    scores = [score(scale) for scale in scales]
    return max(scores) - scores[scales.index(1.0)]
