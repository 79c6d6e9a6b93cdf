"""`association`: byenc/votes -> running vote tallies -> assignment of the chosen method -> byenc/associations
(latched JSON, msg_schemas/associations.schema.json) and byenc/association_markers; final on byenc/finalize or
when no votes came for idle_timeout_s. Every votes message is journaled (byenc_ros.journal) before it is counted:
a node killed mid-trial resumes its tallies, and the encoder's transient-local votes history gives it the votes
sent while it was down (duplicates, by stamp, are counted once); byenc/reset starts afresh."""

from __future__ import annotations

import json
import os
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import String
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from byenc_ros.association import AssociationState, ScoreMatrix
from byenc_ros.bag_io import WORLD_FRAME
from byenc_ros.bank import BankError
from byenc_ros.conversions import ConversionError
from byenc_ros.journal import VotesJournal, model_key
from byenc_ros.live import FrameCounts, LatestOnlyWorker
from byenc_ros.methods import (
    DEFAULT_METHOD,
    DEFAULT_WEIGHT,
    METHODS,
    method_assignment,
    method_provider,
    parse_method,
    provider_scores,
)
from byenc_ros.nodes.common import (
    QOS_DEPTH_RANGE,
    WARNING_PERIOD_PARAMETER,
    ParameterSpec,
    ParameterTable,
    ProblemLog,
    StartupError,
    declare_parameters,
    latched_qos,
    spin_nodes,
)
from byenc_ros.novelty import NoveltyThreshold, calibrate_novelty
from byenc_ros.open_world import (
    DEFAULT_MOVED_THRESHOLD_M,
    PairRegistrations,
    describe_changes,
    novel_ids,
    verified_assignment,
)
from byenc_ros.ros_messages import association_markers
from byenc_ros.scene_model import BANK_NAME, ReferenceScene
from byenc_ros.scores import ScoreProviderError
from byenc_ros.visibility import PlaceCheckConfig, PlaceEvidence, hidden_in_reference
from byenc_ros.wire import (
    ASSOCIATIONS_TOPIC,
    FINALIZE_SERVICE,
    FRAME_COUNTS_TOPIC,
    INSTANCE_MERGES_TOPIC,
    INSTANCES_TOPIC,
    MARKERS_TOPIC,
    PLACE_CHECKS_TOPIC,
    RESET_SERVICE,
    VOTES_HISTORY,
    VOTES_TOPIC,
    PayloadError,
    Votes,
    associations_payload,
    clouds_from_instances,
    parse_frame_counts,
    parse_instance_merges,
    parse_place_checks,
    parse_votes,
    unpack_cloud,
)

FINAL_SCORING_WAIT_S = 10.0  # the final assignment waits this long at most for an instance map being scored

PARAMETERS: ParameterTable = {
    "model_dir": ParameterSpec("", "trained scene model directory written by `trainer` (reference ids, centroids, "
                                   "clouds)"),
    "method": ParameterSpec(DEFAULT_METHOD, "bye (Hungarian on vote shares), bye-majority (majority vote), "
                                            "bye+<provider> (A = A_BYE + weight * A_other with A_other from the fused "
                                            "instance clouds) or <provider> alone", choices=METHODS),
    "weight": ParameterSpec(DEFAULT_WEIGHT, "w in A = A_BYE + w * A_other (1 = the paper's plain sum)",
                            (0.0, 1000.0)),
    "clip_weights": ParameterSpec("", "open_clip weights on disk, for the clip methods"),
    "votes_topic": ParameterSpec(VOTES_TOPIC, "input: per-frame votes (JSON)"),
    "instance_map_topic": ParameterSpec(INSTANCES_TOPIC, "input: fused instance clouds of the new trial (world "
                                                         "frame)"),
    "associations_topic": ParameterSpec(ASSOCIATIONS_TOPIC, "output: associations payload (JSON), reliable + "
                                                            "transient local"),
    "markers_topic": ParameterSpec(MARKERS_TOPIC, "output: MarkerArray, a label per new object and a line to its "
                                                  "reference object's old position"),
    "finalize_service": ParameterSpec(FINALIZE_SERVICE, "std_srvs/Trigger service that publishes the final "
                                                        "assignment"),
    "publish_rate_hz": ParameterSpec(50.0, "most running (final: false) updates per second; sent when votes or the "
                                           "instance map changed", (0.1, 1000.0)),
    "idle_timeout_s": ParameterSpec(5.0, "publish the final assignment after this long without votes [s]",
                                    (0.1, 86400.0)),
    "novelty": ParameterSpec(True, "open world: new instances that are none of the reference objects (novelty score "
                                   "above the threshold calibrated on the reference bank; in the final message also "
                                   "a cloud that does not fit its match's) take no reference id"),
    "moved_threshold_m": ParameterSpec(DEFAULT_MOVED_THRESHOLD_M, "a matched object whose registered motion carries "
                                                                  "its centroid farther than this is moved [m]",
                                       (0.0, 100.0)),
    "place_checks_topic": ParameterSpec(PLACE_CHECKS_TOPIC, "input: the mapper's checks of the reference objects' "
                                                            "old places (removed vs unseen)"),
    "instance_merges_topic": ParameterSpec(INSTANCE_MERGES_TOPIC, "input: a per_frame mapper's merged and kept "
                                                                  "instances"),
    "frame_counts_topic": ParameterSpec(FRAME_COUNTS_TOPIC, "input: the mapper's frame counts (frames_dropped = "
                                                            "frames seen or missing - frames voted on)"),
    "world_frame": ParameterSpec(WORLD_FRAME, "frame id of the markers"),
    "qos_depth": ParameterSpec(VOTES_HISTORY, "history depth of the reliable, transient-local votes subscription "
                                              "(at least the encoder's votes_history: a restarted node gets that "
                                              "many at once)", QOS_DEPTH_RANGE),
    "state_dir": ParameterSpec("", "directory of the votes journal (<node name>.votes.jsonl); empty: "
                                   "$ROS_HOME/byenc_ros (~/.ros/byenc_ros)"),
    "resume": ParameterSpec(True, "resume the tallies from an open journal of the same model and trial; false: "
                                  "start afresh (the old journal is kept as *.old)"),
    "resume_gap_s": ParameterSpec(60.0, "a resumed journal continues only when the first votes received lie in "
                                        "its trial and at most this long after its last ones [s]", (0.0, 86400.0)),
    "reset_service": ParameterSpec(RESET_SERVICE, "std_srvs/Trigger service that drops the tallies and the "
                                                  "journal (a new trial)"),
    **WARNING_PERIOD_PARAMETER,
}


class AssociationNode(Node):
    """Holds the running AssociationState; publishes its assignment as the associations payload."""

    def __init__(self, **kwargs: Any):
        super().__init__("association", **kwargs)
        self.params = p = declare_parameters(self, PARAMETERS)
        if not p.model_dir:
            raise StartupError("association: parameter model_dir is not set (a directory written by `trainer`)")
        self.method = parse_method(p.method)
        try:
            self.provider = method_provider(self.method, p.clip_weights or None)
        except ScoreProviderError as error:
            raise StartupError(f"association: {error}") from error
        try:
            reference = ReferenceScene.load(p.model_dir)
        except (BankError, OSError, ValueError) as error:
            raise StartupError(f"association: cannot load model_dir {p.model_dir}: {error}") from error
        self.reference_clouds = reference.clouds
        self.reference_views = reference.views
        self.reference_centroids = reference.bank.centroids
        self.bank = reference.bank
        self.novelty: NoveltyThreshold | None = None  # calibrated with the k of the first votes
        self._novelty_calibrated = False
        self.evidence = PlaceEvidence()
        self.state = AssociationState(reference.bank.reference_ids)
        self._known_references = set(self.state.reference_ids)
        self.problems = ProblemLog(self, p.warning_period_s)
        self.frames = 0
        self._voted_stamps: set[int] = set()  # ns of the votes counted: a message received twice counts once
        self._started_ns = time.time_ns()
        self._resumed = False  # whether the tallies go on from a journal (then older votes are welcome)
        self.other: ScoreMatrix | None = None
        self.new_clouds: dict[int, np.ndarray] = {}
        self.new_centroids: dict[int, np.ndarray] = {}
        self._stamp = (0, 0)
        self._last_votes_s: float | None = None
        self._changed = False
        self._final = False
        self._published_s = -float("inf")
        self.associations_publisher = self.create_publisher(String, p.associations_topic, latched_qos())
        self.markers_publisher = self.create_publisher(MarkerArray, p.markers_topic, latched_qos())
        self.journal = VotesJournal(self._journal_path(p.state_dir), model_key(Path(p.model_dir) / BANK_NAME))
        self._resumed_trial: tuple[int, int] | None = None  # (first, last) stamp ns of a resumed journal
        try:
            if p.resume:
                self._resume()
            else:
                self.journal.set_aside()
        except OSError as error:
            self.get_logger().warning(f"votes journal {self.journal.path}: {error}; starting afresh")
        self.create_subscription(String, p.votes_topic, self._on_votes, latched_qos(p.qos_depth))
        # Scoring a new instance map (A_other) takes 30-60 ms; on a thread of its own it does not hold up the votes
        # (an executor thread per callback group did: rclpy's MultiThreadedExecutor spins while a group is busy,
        # and frame -> tally latency reached 0.5-1.1 s at p95). _lock guards what it hands over.
        self._lock = threading.Lock()
        self._instances_worker: LatestOnlyWorker[PointCloud2] = LatestOnlyWorker(
            self._score_instances, lambda error: self.get_logger().error(f"scoring an instance map failed: {error!r}"),
            "instance_map")
        self.create_subscription(PointCloud2, p.instance_map_topic, self._instances_worker.submit, latched_qos())
        self.create_subscription(String, p.place_checks_topic, self._on_place_checks, latched_qos())
        self.instance_merges: tuple[dict[int, int], set[int]] | None = None  # from a per_frame mapper
        self.create_subscription(String, p.instance_merges_topic, self._on_instance_merges, latched_qos())
        self.frame_counts: FrameCounts | None = None  # the mapper's: frames_dropped is unknown without them
        self.create_subscription(String, p.frame_counts_topic, self._on_frame_counts, latched_qos())
        self.create_service(Trigger, p.finalize_service, self._on_finalize)
        self.create_service(Trigger, p.reset_service, self._on_reset)
        self.create_timer(1.0 / p.publish_rate_hz, self._on_timer)
        self.get_logger().info(f"{self.resolve_topic_name(p.votes_topic)} -> "
                               f"{self.resolve_topic_name(p.associations_topic)} ({p.method}); "
                               f"{len(self._known_references)} reference objects")

    def _parsed(self, parse: Callable[[str], Any], message: String, what: str) -> Any | None:
        """parse(message.data), or None after a throttled warning "<what> rejected: <why>"."""
        try:
            return parse(message.data)
        except PayloadError as error:
            self.problems.warn(f"{what} rejected: {error}")
            return None

    def _journal_path(self, state_dir: str) -> Path:
        directory = (Path(state_dir) if state_dir else
                     Path(os.environ.get("ROS_HOME", "~/.ros")).expanduser() / "byenc_ros")
        return directory / f"{self.get_fully_qualified_name().strip('/').replace('/', '.')}.votes.jsonl"

    def _resume(self) -> None:
        """Count the votes of an open journal of this model again, as they came."""
        contents = self.journal.resume()
        if contents is None:
            return
        for text in contents.votes:
            try:
                self._count(parse_votes(text))
            except (PayloadError, ValueError) as error:  # only what was accepted is journaled: another version?
                self.get_logger().warning(f"{self.journal.path}: unreadable votes ({error}): starting afresh")
                self._reset()
                return
        self._resumed_trial = (contents.trial_ns, max(self._voted_stamps, default=contents.trial_ns))
        self._resumed = True
        self.get_logger().info(f"resumed {self.frames} frames of votes from {self.journal.path}")

    def _reset(self) -> None:
        """Drop the tallies and the journal (kept as *.old)."""
        self.journal.set_aside()
        self.state = AssociationState(self.state.reference_ids)
        self.frames, self._voted_stamps, self._resumed_trial, self._resumed = 0, set(), None, False
        self._stamp, self._last_votes_s, self._final, self._changed = (0, 0), None, False, True

    def _on_votes(self, message: String, info: dict[str, Any]) -> None:
        votes = self._parsed(parse_votes, message, "votes message")
        if votes is None:
            return
        unknown = sorted({i for o in votes.observations for i in o.reference_ids} - self._known_references)
        if unknown:
            self.problems.warn(f"votes {votes.stamp_sec}.{votes.stamp_nanosec:09d} name reference ids {unknown} "
                               "that the model does not have (encoder and association use other models?), skipped")
            return
        stamp_ns = votes.stamp_ns
        if self._resumed_trial is not None:  # the first votes after a resume say whether the trial goes on
            first_ns, last_ns = self._resumed_trial
            self._resumed_trial = None
            if not first_ns <= stamp_ns <= last_ns + self.params.resume_gap_s * 1e9:
                self.get_logger().warning(f"votes at {stamp_ns / 1e9:.3f} s do not continue the journaled trial "
                                          f"({first_ns / 1e9:.3f}-{last_ns / 1e9:.3f} s): starting afresh")
                self._reset()
        if stamp_ns in self._voted_stamps:  # sent again (the encoder's votes history after a restart)
            return
        if not self._resumed and info["source_timestamp"] < self._started_ns:
            return  # the encoder's history of a run before this node started, with no journal to go on from
        try:
            self.journal.append(message.data, stamp_ns)
        except OSError as error:  # a full disk or a read-only state_dir: count anyway, say so
            self.problems.warn(f"votes journal {self.journal.path}: {error}; counting without it (a restart loses "
                               "these votes)")
        self._count(votes)
        self._last_votes_s = time.monotonic()
        if time.monotonic() - self._published_s >= 1.0 / self.params.publish_rate_hz:
            self.publish(final=False)  # at most publish_rate_hz; otherwise the timer sends it

    def _count(self, votes: Votes) -> None:
        """Add one frame's votes to the tallies."""
        if self.params.novelty and not self._novelty_calibrated:
            self.novelty, self._novelty_calibrated = calibrate_novelty(self.bank, votes.k), True
            if self.novelty is None:
                self.get_logger().warning("the memory bank is too small to calibrate novelty: closed world")
        for observation in votes.observations:
            self.state.add_votes(observation.new_id, observation.reference_ids, observation.distances)
        self.frames += 1
        self._voted_stamps.add(votes.stamp_ns)
        self._stamp = (votes.stamp_sec, votes.stamp_nanosec)
        self._changed = True
        self._final = False

    def _score_instances(self, message: PointCloud2) -> None:
        """The new trial's instance clouds, centroids and A_other (on the instance map worker's thread)."""
        try:
            clouds = clouds_from_instances(*unpack_cloud(message))
        except ConversionError as error:
            self.problems.warn(f"instance map rejected: {error}")
            return
        centroids = {i: cloud[:, :3].mean(axis=0) for i, cloud in clouds.items()}
        other = None if self.provider is None else provider_scores(self.provider, clouds, self.reference_clouds)
        with self._lock:
            self.new_clouds, self.new_centroids, self.other, self._changed = clouds, centroids, other, True

    def _on_place_checks(self, message: String) -> None:
        evidence = self._parsed(parse_place_checks, message, "place checks")
        if evidence is not None:
            with self._lock:
                self.evidence = evidence

    def _on_instance_merges(self, message: String) -> None:
        merges = self._parsed(parse_instance_merges, message, "instance merges")
        if merges is not None:
            with self._lock:
                self.instance_merges, self._changed = merges, True

    def _on_frame_counts(self, message: String) -> None:
        counts = self._parsed(parse_frame_counts, message, "frame counts")
        if counts is not None:
            with self._lock:
                self.frame_counts, self._changed = counts, True

    def _on_timer(self) -> None:
        idle = self._last_votes_s is not None and time.monotonic() - self._last_votes_s >= self.params.idle_timeout_s
        if idle and not self._final:
            self.get_logger().info(f"no votes for {self.params.idle_timeout_s:.1f} s: publishing the final assignment")
            self.publish(final=True)
        elif self._changed:  # new votes clear final; a later instance map alone keeps it
            self.publish(final=self._final)

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        frames = self.frames
        self._reset()
        response.success = True
        response.message = f"dropped the tallies of {frames} frames"
        return response

    def _on_finalize(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        payload = self.publish(final=True)
        matched = sum(item["reference_id"] is not None for item in payload["objects"])
        response.success = True
        response.message = (f"final assignment of {len(payload['objects'])} new objects ({matched} matched) "
                            f"from {self.frames} frames")
        return response

    def publish(self, final: bool) -> dict:
        """Publish the current assignment (and markers); returns the payload. The final one also says what
        moved (registering each matched pair), which unmatched reference objects were removed and which new
        instances the reference trial could not see (`hidden_in_reference`, over the model's reference views); it
        waits for an instance map still being scored."""
        if final and not self._instances_worker.wait_idle(FINAL_SCORING_WAIT_S):
            self.get_logger().warning("the last instance map is still being scored: final assignment without it")
        verified = final and self.params.novelty
        with self._lock:
            new_clouds = self.new_clouds
        hidden_in_reference_ids = (hidden_in_reference(self.reference_views, new_clouds)
                                   if verified and self.reference_views is not None else frozenset())
        with self._lock:
            state = self.state if self.instance_merges is None else self.state.tracked(*self.instance_merges)
            novel = novel_ids(state, self.novelty)
            registrations = PairRegistrations(new_clouds, self.reference_clouds)
            assignment = (verified_assignment(self.method, state, self.other, self.params.weight, novel,
                                              registrations, hidden=self.evidence.hidden_in_place(PlaceCheckConfig()),
                                              hidden_in_reference=hidden_in_reference_ids)
                          if verified
                          else method_assignment(self.method, state, self.other, self.params.weight, novel))
            changes = (describe_changes(state, assignment, registrations, self.evidence,
                                        self.params.moved_threshold_m, hidden_in_reference=hidden_in_reference_ids)
                       if final else None)
            dropped = None if self.frame_counts is None else max(self.frame_counts.expected - self.frames, 0)
            payload = associations_payload(state, *self._stamp, final=final, method=self.method.name,
                                           assignment=assignment, frames=self.frames, changes=changes,
                                           frames_dropped=dropped)
            markers = association_markers(payload, self.new_centroids, self.reference_centroids,
                                          self.reference_clouds, self.params.world_frame)
            self._changed = False
        self.associations_publisher.publish(String(data=json.dumps(payload)))
        self.markers_publisher.publish(markers)
        if final and not self._final:
            self.journal.mark_final()
        self._final = self._final or final
        self._published_s = time.monotonic()
        return payload

    def destroy_node(self) -> None:
        self._instances_worker.close()
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    return spin_nodes([AssociationNode], args)


if __name__ == "__main__":
    sys.exit(main())
