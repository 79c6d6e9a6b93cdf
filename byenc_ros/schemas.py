"""JSON Schemas of the String payloads (msg_schemas/*.schema.json), validation, and the votes payload.

Schemas are found in the source tree (../msg_schemas next to the package) or in an installed ament
prefix (share/byenc_ros/msg_schemas).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np

from byenc_ros.resources import resource_path

SCHEMA_NAMES = ("associations", "votes")
VOTES_SCHEMA = "byenc_ros/votes/1"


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
    raise PayloadError(f"invalid votes payload: {name} is not allowed")


def parse_votes(text: str | bytes) -> Votes:
    """Parse and validate a /byenc/votes JSON string; PayloadError (a ValueError) says what is wrong."""
    try:
        payload = json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        raise PayloadError(f"votes payload is not valid JSON: {exc}") from exc
    except UnicodeDecodeError as exc:
        raise PayloadError(f"votes payload is not UTF-8 text: {exc}") from exc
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
