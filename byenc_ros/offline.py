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
from byenc_ros.methods import DEFAULT_WEIGHT, method_assignment, method_provider, parse_method, provider_scores
from byenc_ros.novelty import NoveltyThreshold
from byenc_ros.open_world import (
    DEFAULT_MOVED_THRESHOLD_M,
    ChangeReport,
    PairRegistrations,
    describe_changes,
    novel_ids,
    verified_assignment,
)
from byenc_ros.scene_model import SceneModel
from byenc_ros.visibility import PlaceChecker, hidden_in_reference, place_config
from byenc_ros.wire import associations_payload, observations_as_sent


@dataclass
class TrialAssociation:
    """Vote tallies of a new trial, its instance map, what it showed of the reference objects' old places, and
    which of its instances stand where the reference trial saw something no mask claimed."""

    state: AssociationState
    instance_map: InstanceMap
    places: PlaceChecker
    frames: int = 0
    last_stamp_ns: int = 0
    frames_dropped: int = 0  # of the trial, never voted on (a bag's frames its reader skipped)
    hidden_in_reference: frozenset[int] = frozenset()  # byenc_ros.visibility.hidden_in_reference


def associate_trial(
    model: SceneModel, frames: Iterable[Frame], k: int = DEFAULT_K, map_config: MapConfig = MapConfig()
) -> TrialAssociation:
    """Vote every observation of the new trial, frame by frame (the points as the live encoder gets them,
    wire.observations_as_sent), check the reference objects' old places, and at the end the new instances' places
    in the model's reference views (none without them)."""
    result = TrialAssociation(AssociationState(model.bank.reference_ids),
                              InstanceMap(replace(map_config, keep_observations=False)),
                              PlaceChecker(model.reference_clouds, place_config(map_config)))
    for frame in frames:
        result.places.update(frame)
        new_ids, points = observations_as_sent(result.instance_map.integrate(frame), frame.T_world_cam)
        neighbour_ids, distances = model.neighbours(points, k)
        for new_id, ids, dists in zip(new_ids, neighbour_ids, distances, strict=True):
            result.state.add_votes(new_id, ids, dists)
        result.frames += 1
        result.last_stamp_ns = frame.stamp_ns
    if result.instance_map.tracker is not None:  # per-frame ids: merged instances, and ghosts that are no objects
        result.state = result.state.tracked(result.instance_map.merged_ids, result.instance_map.instance_ids)
    if model.reference_views is not None:
        result.hidden_in_reference = hidden_in_reference(model.reference_views, result.instance_map.instance_clouds(),
                                                         result.places.config)
    return result


def assign(
    method: str,
    trial: TrialAssociation,
    reference_clouds: dict[int, np.ndarray],
    weight: float = DEFAULT_WEIGHT,
    clip_checkpoint: str | os.PathLike[str] | None = None,
    novelty: NoveltyThreshold | None = None,
    registrations: PairRegistrations | None = None,
) -> Assignment:
    """Final assignment of one method (see byenc_ros.methods) for a trial. Open world: with a novelty threshold,
    new instances that are none of the reference objects take no reference id; with registrations, neither do
    those whose cloud does not fit their match's (open_world.verified_assignment)."""
    parsed = parse_method(method)
    provider = method_provider(parsed, clip_checkpoint)
    other = None if provider is None else provider_scores(provider, trial.instance_map.instance_clouds(),
                                                          reference_clouds)
    novel = novel_ids(trial.state, novelty)
    if registrations is None:
        return method_assignment(parsed, trial.state, other, weight, novel)
    return verified_assignment(parsed, trial.state, other, weight, novel, registrations,
                               hidden=trial.places.evidence.hidden_in_place(trial.places.config),
                               hidden_in_reference=trial.hidden_in_reference)


def trial_registrations(trial: TrialAssociation, reference_clouds: dict[int, np.ndarray]) -> PairRegistrations:
    """Registrations of the trial's instance clouds with the reference ones, made once per pair on demand."""
    return PairRegistrations(trial.instance_map.instance_clouds(), reference_clouds)


def trial_changes(trial: TrialAssociation, assignment: Assignment, registrations: PairRegistrations,
                  moved_threshold_m: float = DEFAULT_MOVED_THRESHOLD_M) -> ChangeReport:
    """The open-world report (moved / added / removed / unseen) of a trial's assignment."""
    return describe_changes(trial.state, assignment, registrations, trial.places.evidence, moved_threshold_m,
                            trial.places.config, trial.hidden_in_reference)


def trial_payload(trial: TrialAssociation, method: str, assignment: Assignment, changes: ChangeReport | None = None,
                  final: bool = True) -> dict:
    """The associations payload (msg_schemas/associations.schema.json) of a trial's assignment."""
    return associations_payload(trial.state, *ns_to_stamp(trial.last_stamp_ns), final=final, method=method,
                                assignment=assignment, frames=trial.frames, changes=changes,
                                frames_dropped=trial.frames_dropped)
