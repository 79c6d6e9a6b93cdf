"""A small pure-numpy TF buffer: camera poses composed from /tf, /tf_static and nav_msgs/Odometry.

tf2_ros is not available here, so this stands in for it in the offline bag reader and the live mapper
alike. No rclpy import: the functions read any object with the ROS field names (rosbags and rclpy
messages). As in tf2, each child frame has one parent (edges are keyed by child), a leading '/' in a
frame id is dropped, dynamic edges are interpolated between bracketing samples (translation linear,
rotation slerp) and never extrapolated, and a static edge holds one transform valid at all times.
"""

from __future__ import annotations

import bisect
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from byenc_ros.conversions import (
    ConversionError,
    pose_to_matrix,
    pose_values_to_matrix,
    quaternion_to_rotation,
    rotation_to_quaternion,
    stamp_to_ns,
)

STATIC_LATEST_NS = 2**63 - 1
"""What `TransformBuffer.latest_ns` returns for a path with no dynamic edge (valid at every stamp)."""

RIGID_TOLERANCE = 1e-6


class TransformError(ConversionError):
    """A transform that cannot be stored or looked up; the text names the frames and times (s)."""


class ChainError(TransformError):
    """An unknown frame, or frames with no path between them."""


class ExtrapolationError(TransformError):
    """A stamp outside the buffered samples of an edge (parent -> child) on the path.

    stamp_ns > latest_ns: the data has not arrived yet; stamp_ns < earliest_ns: it is too old (or was
    dropped from the cache)."""

    def __init__(self, message: str, parent: str, child: str, stamp_ns: int, earliest_ns: int,
                 latest_ns: int) -> None:
        super().__init__(message)
        self.parent = parent
        self.child = child
        self.stamp_ns = stamp_ns
        self.earliest_ns = earliest_ns
        self.latest_ns = latest_ns


def _seconds(*stamps_ns: int) -> list[str]:
    """Nanoseconds as seconds with 3 decimals, or more where 3 would show different stamps alike."""
    for digits in range(3, 10):
        unit = 10 ** (9 - digits)
        texts = []
        for ns in stamps_ns:
            sec, fraction = divmod((abs(ns) + unit // 2) // unit, 10**digits)
            texts.append(f"{'-' if ns < 0 else ''}{sec}.{fraction:0{digits}d}")
        if len(set(texts)) == len(set(stamps_ns)):
            break
    return texts


def _frame_id(frame: str) -> str:
    """A frame id without tf2's ignored leading '/'; rejects an empty id."""
    stripped = str(frame).lstrip("/")
    if not stripped:
        raise TransformError(f"empty frame id {frame!r}")
    return stripped


def slerp(q0: np.ndarray, q1: np.ndarray, fraction: float) -> np.ndarray:
    """Spherical interpolation of (x, y, z, w) quaternions along the shorter arc (q and -q alike)."""
    a = np.asarray(q0, dtype=np.float64) / np.linalg.norm(q0)
    b = np.asarray(q1, dtype=np.float64) / np.linalg.norm(q1)
    dot = float(np.dot(a, b))
    if dot < 0.0:
        b, dot = -b, -dot
    if dot > 0.9995:  # nearly equal: the linear blend is exact to float precision and avoids sin(0)
        q = a + fraction * (b - a)
        return q / np.linalg.norm(q)
    theta = np.arccos(dot)
    q = (np.sin((1.0 - fraction) * theta) * a + np.sin(fraction * theta) * b) / np.sin(theta)
    return q / np.linalg.norm(q)


def interpolate(T0: np.ndarray, T1: np.ndarray, fraction: float) -> np.ndarray:
    """The rigid motion `fraction` of the way from T0 to T1: translation linear, rotation slerp."""
    T = np.eye(4)
    T[:3, :3] = quaternion_to_rotation(*slerp(rotation_to_quaternion(T0[:3, :3]),
                                              rotation_to_quaternion(T1[:3, :3]), fraction))
    T[:3, 3] = (1.0 - fraction) * T0[:3, 3] + fraction * T1[:3, 3]
    return T


def transform_to_matrix(transform: Any) -> np.ndarray:
    """geometry_msgs/Transform -> (4, 4) float64; rejects NaN/inf and clearly non-unit quaternions."""
    t, q = transform.translation, transform.rotation
    return pose_values_to_matrix([t.x, t.y, t.z, q.x, q.y, q.z, q.w], "transform")


def odometry_to_matrix(odometry: Any) -> tuple[str, str, int, np.ndarray]:
    """nav_msgs/Odometry -> (parent frame, child frame, stamp_ns, T_parent_child), ready for
    `TransformBuffer.add(*...)`; frame ids lose a leading '/'."""
    return (_frame_id(odometry.header.frame_id), _frame_id(odometry.child_frame_id),
            stamp_to_ns(odometry.header.stamp), pose_to_matrix(odometry.pose.pose))


@dataclass
class _Edge:
    """The transforms parent -> child: static, matrices holds the one matrix; dynamic, stamps and matrices
    hold the samples in step, sorted by stamp."""

    parent: str
    static: bool
    stamps: list[int] = field(default_factory=list)
    matrices: list[np.ndarray] = field(default_factory=list)


class TransformBuffer:
    """Timed transforms between frames, looked up along the frame tree; safe to share between threads.

    Re-parenting follows tf2's "newest parent wins" (in arrival order): a transform whose parent (or
    static flag) differs from the child's current edge replaces that edge and its samples. A sample at a
    stamp already held replaces it. Dynamic samples older than the edge's newest minus cache_time_s are
    dropped."""

    def __init__(self, cache_time_s: float = 30.0) -> None:
        if not cache_time_s > 0.0:
            raise ValueError(f"cache_time_s must be positive, got {cache_time_s}")
        self.cache_ns = int(round(cache_time_s * 1e9))
        self._edges: dict[str, _Edge] = {}
        self._lock = threading.RLock()

    def add(self, parent: str, child: str, stamp_ns: int, T_parent_child: np.ndarray, static: bool = False) -> None:
        """Store T_parent_child (maps child points into parent) at stamp_ns; a static one holds at all times."""
        parent, child = _frame_id(parent), _frame_id(child)
        if parent == child:
            raise TransformError(f"transform from '{parent}' to itself")
        T = np.array(T_parent_child, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise TransformError(f"'{parent}' -> '{child}': transform must be a finite 4x4 matrix")
        R = T[:3, :3]
        if (np.abs(R.T @ R - np.eye(3)).max() > RIGID_TOLERANCE or np.linalg.det(R) < 0.0
                or np.abs(T[3] - [0.0, 0.0, 0.0, 1.0]).max() > RIGID_TOLERANCE):
            raise TransformError(f"'{parent}' -> '{child}': transform is not a rigid motion")
        with self._lock:
            ancestors = self._chain(parent)
            if child in ancestors:
                loop = " -> ".join(reversed(ancestors[: ancestors.index(child) + 1]))
                raise TransformError(f"'{parent}' -> '{child}' would close a loop ({loop} -> {child})")
            edge = self._edges.get(child)
            if edge is None or edge.parent != parent or edge.static != static:
                edge = self._edges[child] = _Edge(parent, static)
            if static:
                edge.matrices = [T]
                return
            index = bisect.bisect_left(edge.stamps, int(stamp_ns))
            if index < len(edge.stamps) and edge.stamps[index] == int(stamp_ns):
                edge.matrices[index] = T
            else:
                edge.stamps.insert(index, int(stamp_ns))
                edge.matrices.insert(index, T)
            keep = bisect.bisect_left(edge.stamps, edge.stamps[-1] - self.cache_ns)
            del edge.stamps[:keep], edge.matrices[:keep]

    def add_message(self, message: Any, static: bool) -> int:
        """tf2_msgs/TFMessage -> number of transforms added. Every transform is converted before any is
        added, so a malformed one (NaN, non-unit quaternion) adds none."""
        entries = [(t.header.frame_id, t.child_frame_id, stamp_to_ns(t.header.stamp), transform_to_matrix(t.transform))
                   for t in message.transforms]
        for parent, child, stamp_ns, T in entries:
            self.add(parent, child, stamp_ns, T, static)
        return len(entries)

    def frames(self) -> list[str]:
        """Every known frame id, sorted."""
        with self._lock:
            return sorted(set(self._edges) | {edge.parent for edge in self._edges.values()})

    def lookup(self, target: str, source: str, stamp_ns: int) -> np.ndarray:
        """T_target_source at stamp_ns (maps points in source into target), composed through the common
        ancestor; raises ChainError (unknown frame, no path) or ExtrapolationError (stamp outside an edge).
        target == source gives the identity, known frame or not."""
        target, source = _frame_id(target), _frame_id(source)
        if target == source:
            return np.eye(4)
        with self._lock:
            up_source, up_target = self._path(target, source)
            return np.linalg.inv(self._compose(up_target, stamp_ns, target, source)) @ self._compose(
                up_source, stamp_ns, target, source)

    def latest_ns(self, target: str, source: str) -> int | None:
        """Newest stamp at which lookup(target, source, .) can succeed: the smallest newest stamp of the
        dynamic edges on the path; STATIC_LATEST_NS for an all-static path (or target == source); None
        without a path. (A lookup there can still fail if another edge's samples all lie later.)"""
        target, source = _frame_id(target), _frame_id(source)
        if target == source:
            return STATIC_LATEST_NS
        with self._lock:
            try:
                up_source, up_target = self._path(target, source)
            except ChainError:
                return None
            newest = [self._edges[child].stamps[-1] for child in up_source + up_target
                      if not self._edges[child].static]
            return min(newest, default=STATIC_LATEST_NS)

    def _chain(self, frame: str) -> list[str]:
        """frame, its parent, ... up to its tree's root."""
        chain = [frame]
        while chain[-1] in self._edges:
            chain.append(self._edges[chain[-1]].parent)
        return chain

    def _tree(self, root: str) -> list[str]:
        """Every frame under root (root included), breadth first, siblings sorted."""
        order = [root]
        for frame in order:
            order.extend(sorted(child for child, edge in self._edges.items() if edge.parent == frame))
        return order

    def _path(self, target: str, source: str) -> tuple[list[str], list[str]]:
        """The children of the edges from source up to the common ancestor, and from target up to it."""
        known = set(self.frames())
        unknown = [frame for frame in dict.fromkeys((target, source)) if frame not in known]
        if unknown:
            names = " and ".join(f"'{frame}'" for frame in unknown)
            raise ChainError(f"no transform from '{target}' to '{source}': unknown frame {names} "
                             f"(known frames: [{', '.join(sorted(known))}])")
        chain_source, chain_target = self._chain(source), self._chain(target)
        if chain_source[-1] != chain_target[-1]:
            raise ChainError(
                f"no transform from '{target}' to '{source}': the frames form separate trees "
                f"({target}: [{', '.join(self._tree(chain_target[-1]))}]; "
                f"{source}: [{', '.join(self._tree(chain_source[-1]))}])")
        on_target = set(chain_target)
        common = next(frame for frame in chain_source if frame in on_target)
        return chain_source[: chain_source.index(common)], chain_target[: chain_target.index(common)]

    def _compose(self, children: list[str], stamp_ns: int, target: str, source: str) -> np.ndarray:
        """The product of the edges above children (listed bottom-up): T_ancestor_children[0]."""
        T = np.eye(4)
        for child in children:
            T = self._edge_at(child, int(stamp_ns), target, source) @ T
        return T

    def _edge_at(self, child: str, stamp_ns: int, target: str, source: str) -> np.ndarray:
        """T_parent_child at stamp_ns: the static matrix, an exact sample or the blend of the two around it."""
        edge = self._edges[child]
        if edge.static:
            return edge.matrices[0]
        first, last = edge.stamps[0], edge.stamps[-1]
        if not first <= stamp_ns <= last:
            direction, gap = ("past", first - stamp_ns) if stamp_ns < first else ("future", stamp_ns - last)
            stamp_s, first_s, last_s = _seconds(stamp_ns, first, last)
            gap_s = _seconds(gap, 0)[0]  # with enough digits to read as non-zero
            raise ExtrapolationError(
                f"'{target}' -> '{source}' at {stamp_s} s is outside the buffered time range "
                f"[{first_s}, {last_s}] s of '{edge.parent}' -> '{child}' (extrapolation into the {direction} "
                f"by {gap_s} s)", edge.parent, child, stamp_ns, first, last)
        index = bisect.bisect_left(edge.stamps, stamp_ns)
        if edge.stamps[index] == stamp_ns:
            return edge.matrices[index]
        t0, t1 = edge.stamps[index - 1], edge.stamps[index]
        return interpolate(edge.matrices[index - 1], edge.matrices[index], (stamp_ns - t0) / (t1 - t0))
