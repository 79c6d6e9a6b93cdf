"""Everything the nodes send each other, in one module that every sender and receiver reads.

- topic names (relative: they resolve in the node's namespace, so `-r __ns:=/robot1` moves them all);
- the PointCloud2 layout of /byenc/observations (camera frame, one cloud per frame) and
  /byenc/instances (world frame): fields x, y, z, packed rgb, instance_id (uint32);
- the JSON payloads of /byenc/votes and /byenc/associations (msg_schemas/*.schema.json).

Pure (no rclpy); the nodes, `evaluate`, `listen` and the tests use the same functions.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

import jsonschema
import numpy as np

from byenc_ros.association import Assignment, AssociationState
from byenc_ros.conversions import ns_to_stamp, point_fields, read_point_fields
from byenc_ros.frames import Observation
from byenc_ros.live import FrameCounts
from byenc_ros.resources import resource_path
from byenc_ros.visibility import PlaceEvidence

if TYPE_CHECKING:  # the open-world report; imported only for its type (it pulls in the score providers)
    from byenc_ros.open_world import ChangeReport

OBSERVATIONS_TOPIC = "byenc/observations"
INSTANCES_TOPIC = "byenc/instances"
VOTES_TOPIC = "byenc/votes"
ASSOCIATIONS_TOPIC = "byenc/associations"
MARKERS_TOPIC = "byenc/association_markers"
FINALIZE_SERVICE = "byenc/finalize"
RESET_SERVICE = "byenc/reset"
VOTES_HISTORY = 300  # votes messages the encoder keeps for a late or restarted association node (30 s at 10 Hz)
PLACE_CHECKS_TOPIC = "byenc/place_checks"
INSTANCE_MERGES_TOPIC = "byenc/instance_merges"
FRAME_COUNTS_TOPIC = "byenc/frame_counts"

CLOUD_DTYPE = np.dtype({"names": ["x", "y", "z", "rgb", "instance_id"],
                        "formats": ["<f4", "<f4", "<f4", "<f4", "<u4"],
                        "offsets": [0, 4, 8, 12, 16], "itemsize": 20})
CLOUD_FIELDS = point_fields(CLOUD_DTYPE)  # (name, offset, datatype, count)
CLOUD_POINT_STEP = CLOUD_DTYPE.itemsize

SCHEMA_NAMES = ("associations", "votes", "place_checks", "instance_merges", "frame_counts")
VOTES_SCHEMA = "byenc_ros/votes/1"
ASSOCIATIONS_SCHEMA = "byenc_ros/associations/1"
PLACE_CHECKS_SCHEMA = "byenc_ros/place_checks/1"
INSTANCE_MERGES_SCHEMA = "byenc_ros/instance_merges/1"
FRAME_COUNTS_SCHEMA = "byenc_ros/frame_counts/1"


def rgb_bytes(rgb: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 or [0, 1] float RGB -> (N, 3) uint8, as a PointCloud2's packed rgb carries it."""
    colour = np.asarray(rgb)
    return colour if colour.dtype == np.uint8 else np.clip(np.rint(colour * 255.0), 0, 255).astype(np.uint8)


def pack_cloud(xyz: np.ndarray, rgb: np.ndarray, instance_ids: np.ndarray) -> np.ndarray:
    """(N,3) xyz, (N,3) uint8 or [0,1] float rgb, (N,) ids -> flat uint8 PointCloud2 data (CLOUD_FIELDS)."""
    colour = rgb_bytes(rgb).astype(np.uint32)
    points = np.empty(len(xyz), dtype=CLOUD_DTYPE)
    points["x"], points["y"], points["z"] = (np.asarray(xyz, dtype=np.float32)[:, i] for i in range(3))
    points["rgb"] = ((colour[:, 0] << 16) | (colour[:, 1] << 8) | colour[:, 2]).view(np.float32)
    points["instance_id"] = np.asarray(instance_ids, dtype=np.uint32)
    return points.view(np.uint8).reshape(-1)


def unpack_cloud(msg: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """PointCloud2 with x, y, z, rgb, instance_id -> (N,3) float32 xyz, (N,3) uint8 rgb, (N,) int64 ids."""
    columns = read_point_fields(msg, {"x": None, "y": None, "z": None, "rgb": np.dtype(np.uint32),
                                      "instance_id": None})
    xyz = np.stack([columns[axis].astype(np.float32) for axis in "xyz"], axis=1)
    packed = columns["rgb"]
    rgb = np.stack([(packed >> 16) & 255, (packed >> 8) & 255, packed & 255], axis=1).astype(np.uint8)
    return xyz, rgb, columns["instance_id"].astype(np.int64)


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


def observations_as_sent(observations: Sequence[Observation], T_world_cam: np.ndarray
                         ) -> tuple[list[int], list[np.ndarray]]:
    """A frame's observations as the encoder gets them from byenc/observations (camera-frame float32 XYZ,
    8-bit colour, re-centred, sorted by id): offline, the same points are embedded as live (to the bit, not
    only to float32 rounding of the camera-frame offset: a near-tie in the kNN flipped one vote otherwise)."""
    xyz, rgb, instance_ids = observation_cloud(observations, T_world_cam)
    return observations_from_cloud(xyz, rgb_bytes(rgb), instance_ids.astype(np.int64))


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


class PayloadError(ValueError):
    """A payload that is not valid JSON or does not follow its schema."""


def schema_path(name: str) -> Path:
    """Path of the JSON Schema file `name` ("associations" or "votes")."""
    if name not in SCHEMA_NAMES:
        raise ValueError(f"unknown schema {name!r}; known: {list(SCHEMA_NAMES)}")
    return resource_path("msg_schemas", f"{name}.schema.json")


@cache
def load_schema(name: str) -> dict[str, Any]:
    """The parsed JSON Schema `name`."""
    return json.loads(schema_path(name).read_text(encoding="utf-8"))


@cache
def _validator(name: str) -> jsonschema.Draft202012Validator:
    return jsonschema.Draft202012Validator(load_schema(name))


def validate(payload: Any, name: str) -> None:
    """Raise PayloadError naming the offending field if payload does not follow schema `name`."""
    error = jsonschema.exceptions.best_match(_validator(name).iter_errors(payload))
    if error is not None:
        where = "/".join(str(part) for part in error.absolute_path) or "(root)"
        raise PayloadError(f"invalid {name} payload at {where}: {error.message}")


@dataclass(frozen=True)
class ObservationVotes:
    """Retrieval result of one partial observation: its new id, neighbour reference ids and distances."""

    new_id: int
    reference_ids: tuple[int, ...]
    distances: tuple[float, ...]
    num_points: int


@dataclass(frozen=True)
class Votes:
    """A parsed /byenc/votes message."""

    stamp_sec: int
    stamp_nanosec: int
    k: int
    observations: tuple[ObservationVotes, ...]

    @property
    def stamp_ns(self) -> int:
        return self.stamp_sec * 1_000_000_000 + self.stamp_nanosec


def votes_payload(
    stamp_sec: int,
    stamp_nanosec: int,
    k: int,
    new_ids: Sequence[int] | np.ndarray,
    neighbour_ids: np.ndarray,
    distances: np.ndarray,
    num_points: Sequence[int] | np.ndarray,
) -> dict[str, Any]:
    """The votes payload of one frame: k asked for; per observation b, new_ids[b], the (B, k') neighbour
    reference ids and distances returned by MemoryBank.query (k' <= k), and num_points[b].

    Checked with numpy rather than the schema (cheap enough for every frame); parse_votes accepts it."""
    new_ids, num_points = np.asarray(new_ids), np.asarray(num_points)
    neighbour_ids, distances = np.asarray(neighbour_ids), np.asarray(distances)
    if neighbour_ids.ndim != 2 or neighbour_ids.shape != distances.shape:
        raise ValueError(f"neighbour ids {neighbour_ids.shape} and distances {distances.shape} must be equal (B, k)")
    if new_ids.shape != (neighbour_ids.shape[0],) or num_points.shape != new_ids.shape:
        raise ValueError("new_ids, num_points and neighbour rows must have the same length")
    if k < 1 or neighbour_ids.shape[1] > k or (new_ids.size and neighbour_ids.shape[1] == 0):
        raise ValueError(f"need 1..k={k} neighbours per observation, got {neighbour_ids.shape[1]}")
    if (new_ids < 1).any() or (neighbour_ids < 1).any() or (num_points < 1).any():
        raise ValueError("instance ids and point counts must be >= 1")
    if not (np.isfinite(distances) & (distances >= 0)).all():
        raise ValueError("distances must be finite and >= 0")
    if stamp_sec < 0 or not 0 <= stamp_nanosec < 1_000_000_000:
        raise ValueError(f"invalid stamp {stamp_sec}.{stamp_nanosec:09d}")
    return {
        "schema": VOTES_SCHEMA,
        "stamp": {"sec": int(stamp_sec), "nanosec": int(stamp_nanosec)},
        "k": int(k),
        "observations": [
            {"new_id": new_id, "reference_ids": ids, "distances": dists, "num_points": points}
            for new_id, ids, dists, points in zip(
                new_ids.tolist(),
                neighbour_ids.tolist(),
                distances.astype(float).tolist(),
                num_points.tolist(),
                strict=True,
            )
        ],
    }


def _check_votes(payload: Any) -> None:
    validate(payload, "votes")
    for index, observation in enumerate(payload["observations"]):
        if len(observation["reference_ids"]) != len(observation["distances"]):
            raise PayloadError(f"invalid votes payload at observations/{index}: reference_ids and distances differ")
        if len(observation["reference_ids"]) > payload["k"]:
            raise PayloadError(f"invalid votes payload at observations/{index}: more than k={payload['k']} neighbours")


def _reject_constant(name: str) -> None:
    raise PayloadError(f"invalid payload: {name} is not allowed (JSON has no NaN or Infinity)")


def _load_json(text: str | bytes, name: str) -> Any:
    """JSON text of the named payload -> Python values; PayloadError when it is not JSON (NaN included)."""
    try:
        return json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        raise PayloadError(f"{name} payload is not valid JSON: {exc}") from exc
    except UnicodeDecodeError as exc:
        raise PayloadError(f"{name} payload is not UTF-8 text: {exc}") from exc


def parse_votes(text: str | bytes) -> Votes:
    """Parse and validate a /byenc/votes JSON string; PayloadError (a ValueError) says what is wrong."""
    payload = _load_json(text, "votes")
    _check_votes(payload)
    return Votes(
        stamp_sec=int(payload["stamp"]["sec"]),
        stamp_nanosec=int(payload["stamp"]["nanosec"]),
        k=int(payload["k"]),
        observations=tuple(
            ObservationVotes(
                new_id=int(o["new_id"]),
                reference_ids=tuple(int(i) for i in o["reference_ids"]),
                distances=tuple(float(d) for d in o["distances"]),
                num_points=int(o["num_points"]),
            )
            for o in payload["observations"]
        ),
    )


def associations_payload(
    state: AssociationState,
    stamp_sec: int,
    stamp_nanosec: int,
    *,
    final: bool,
    method: str,
    assignment: Assignment | None = None,
    frames: int | None = None,
    changes: ChangeReport | None = None,
    frames_dropped: int | None = None,
) -> dict[str, Any]:
    """The associations payload (msg_schemas/associations.schema.json) of an assignment of `state`
    (default: state.assign()). Extra fields: per object "probabilities" (non-zero vote shares); "frames"
    (frames voted on) and "frames_dropped" (frames of the trial that got no votes) when given; with the
    open-world report of the assignment, per object its status, positions and rigid motion, and the removed /
    unseen reference ids."""
    if not (isinstance(stamp_sec, int | np.integer) and isinstance(stamp_nanosec, int | np.integer)):
        raise ValueError(f"stamp must be integers, got {stamp_sec!r}, {stamp_nanosec!r}")
    if stamp_sec < 0 or not 0 <= stamp_nanosec < 1_000_000_000:
        raise ValueError(f"invalid stamp {stamp_sec}.{stamp_nanosec:09d}")
    if assignment is None:
        assignment = state.assign()
    if assignment.reference_ids != state.reference_ids:
        raise ValueError("assignment was computed for other reference ids")
    objects = []
    for new_id in assignment.new_ids:
        votes = state.tally(new_id)
        total = sum(votes.values())
        objects.append({
            "new_id": int(new_id),
            "reference_id": assignment.reference_of(new_id),
            "score": assignment.score_of(new_id),
            "majority_id": state.majority(new_id),
            "votes": {str(ref): count for ref, count in votes.items()},
            "observations": state.observations(new_id),
            "probabilities": {str(ref): count / total for ref, count in votes.items()},
            **(changes.objects[new_id].to_payload() if changes is not None else {}),
        })
    payload = {
        "schema": ASSOCIATIONS_SCHEMA,
        "stamp": {"sec": int(stamp_sec), "nanosec": int(stamp_nanosec)},
        "final": bool(final),
        "method": str(method),
        "objects": objects,
        "unmatched_reference_ids": [int(i) for i in assignment.unmatched_reference_ids],
    }
    if frames is not None:
        payload["frames"] = int(frames)
    if frames_dropped is not None:
        payload["frames_dropped"] = int(frames_dropped)
    if changes is not None:
        payload["removed_reference_ids"] = [int(i) for i in changes.removed_reference_ids]
        payload["unseen_reference_ids"] = [int(i) for i in changes.unseen_reference_ids]
    return payload


def parse_associations(text: str | bytes) -> dict[str, Any]:
    """Parse and validate a /byenc/associations JSON string; PayloadError says what is wrong."""
    payload = _load_json(text, "associations")
    validate(payload, "associations")
    return payload


def _stamp_field(stamp_ns: int) -> dict[str, int]:
    """A payload's "stamp": {"sec", "nanosec"} of integer nanoseconds."""
    sec, nanosec = ns_to_stamp(stamp_ns)
    return {"sec": sec, "nanosec": nanosec}


def place_checks_payload(evidence: PlaceEvidence, frames: int, stamp_ns: int) -> dict[str, Any]:
    """The place checks payload (msg_schemas/place_checks.schema.json) of the evidence so far."""
    return {"schema": PLACE_CHECKS_SCHEMA, "stamp": _stamp_field(stamp_ns), "frames": int(frames),
            **evidence.to_payload()}


def parse_place_checks(text: str | bytes) -> PlaceEvidence:
    """Parse and validate a byenc/place_checks JSON string; PayloadError says what is wrong."""
    payload = _load_json(text, "place checks")
    validate(payload, "place_checks")
    return PlaceEvidence.from_payload(payload)


def instance_merges_payload(merges: dict[int, int], instances: list[int], stamp_ns: int) -> dict[str, Any]:
    """The instance merges payload (msg_schemas/instance_merges.schema.json) of a per-frame map."""
    return {"schema": INSTANCE_MERGES_SCHEMA, "stamp": _stamp_field(stamp_ns),
            "merges": {str(old): int(new) for old, new in sorted(merges.items())},
            "instances": sorted(int(i) for i in instances)}


def parse_instance_merges(text: str | bytes) -> tuple[dict[int, int], set[int]]:
    """Parse and validate a byenc/instance_merges JSON string -> ({old id: surviving id}, kept instance ids);
    PayloadError says what is wrong."""
    payload = _load_json(text, "instance merges")
    validate(payload, "instance_merges")
    return {int(old): int(new) for old, new in payload["merges"].items()}, set(payload["instances"])


def frame_counts_payload(counts: FrameCounts, stamp_ns: int) -> dict[str, Any]:
    """The frame counts payload (msg_schemas/frame_counts.schema.json) of the mapper's input so far."""
    return {"schema": FRAME_COUNTS_SCHEMA, "stamp": _stamp_field(stamp_ns), "frames_seen": counts.seen,
            "frames_mapped": counts.mapped, "frames_missing": counts.missing}


def parse_frame_counts(text: str | bytes) -> FrameCounts:
    """Parse and validate a byenc/frame_counts JSON string; PayloadError says what is wrong."""
    payload = _load_json(text, "frame counts")
    validate(payload, "frame_counts")
    return FrameCounts(payload["frames_seen"], payload["frames_mapped"], payload["frames_missing"])
