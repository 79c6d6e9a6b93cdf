"""Offline association of a new trial against a scene model (what `evaluate` runs on a bag).

The per-frame loop is what the live nodes do message by message: integrate the frame into the new
map, embed its observations as one batch, vote with the k nearest bank entries.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass, replace

import numpy as np

from byenc_ros.association import Assignment, AssociationState
from byenc_ros.bank import DEFAULT_K
from byenc_ros.conversions import ns_to_stamp
from byenc_ros.frames import Frame
from byenc_ros.mapping import InstanceMap, MapConfig
from byenc_ros.methods import method_assignment, method_provider, parse_method, provider_scores
from byenc_ros.scene_model import SceneModel
from byenc_ros.wire import associations_payload


@dataclass
class TrialAssociation:
    """Vote tallies of a new trial and its instance map."""

    state: AssociationState
    instance_map: InstanceMap
    frames: int = 0
    last_stamp_ns: int = 0


def associate_trial(
    model: SceneModel, frames: Iterable[Frame], k: int = DEFAULT_K, map_config: MapConfig = MapConfig()
) -> TrialAssociation:
    """Vote every observation of the new trial, frame by frame."""
    result = TrialAssociation(AssociationState(model.bank.reference_ids),
                              InstanceMap(replace(map_config, keep_observations=False)))
    for frame in frames:
        observations = result.instance_map.integrate(frame)
        neighbour_ids, _ = model.neighbours([o.points for o in observations], k)
        for observation, ids in zip(observations, neighbour_ids, strict=True):
            result.state.add_votes(observation.instance_id, ids)
        result.frames += 1
        result.last_stamp_ns = frame.stamp_ns
    return result


def assign(
    method: str,
    trial: TrialAssociation,
    reference_clouds: dict[int, np.ndarray],
    weight: float = 1.0,
    clip_checkpoint: str | os.PathLike[str] | None = None,
) -> Assignment:
    """Final assignment of one method (see byenc_ros.methods) for a trial."""
    parsed = parse_method(method)
    provider = method_provider(parsed, clip_checkpoint)
    other = None if provider is None else provider_scores(provider, trial.instance_map.instance_clouds(),
                                                          reference_clouds)
    return method_assignment(parsed, trial.state, other, weight)


def trial_payload(trial: TrialAssociation, method: str, assignment: Assignment, final: bool = True) -> dict:
    """The associations payload (msg_schemas/associations.schema.json) of a trial's assignment."""
    return associations_payload(trial.state, *ns_to_stamp(trial.last_stamp_ns), final=final, method=method,
                                assignment=assignment, frames=trial.frames)
