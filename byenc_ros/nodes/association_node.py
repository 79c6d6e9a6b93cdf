"""`association`: /byenc/votes -> running vote tallies -> Hungarian assignment -> /byenc/associations (latched
JSON, msg_schemas/associations.schema.json) and /byenc/association_markers; final on /byenc/finalize or when
no votes came for idle_timeout_s."""

from __future__ import annotations

import json
import sys
import threading
import time
from typing import Any

import numpy as np
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import String
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from byenc_ros.association import AssociationState, ScoreMatrix
from byenc_ros.bag_io import WORLD_FRAME
from byenc_ros.bank import BankError
from byenc_ros.checkpoint import CheckpointError
from byenc_ros.conversions import ConversionError, unpack_cloud
from byenc_ros.evaluation import DEFAULT_METHOD, usable_clouds
from byenc_ros.live import clouds_from_instances
from byenc_ros.nodes.common import (
    WARNING_PERIOD_PARAMETER,
    ParameterTable,
    ProblemLog,
    StartupError,
    declare_parameters,
    latched_qos,
    reliable_qos,
    spin_nodes,
)
from byenc_ros.ros_messages import association_markers
from byenc_ros.scene_model import SceneModel
from byenc_ros.schemas import PayloadError, parse_votes
from byenc_ros.scores import PROVIDERS, ScoreProviderError, make_score_provider

PARAMETERS: ParameterTable = {
    "model_dir": ("", "trained scene model directory written by `trainer` (reference ids, centroids, clouds)"),
    "method": (DEFAULT_METHOD, "bye (Hungarian on vote shares) or bye+<provider>: A = A_BYE + weight * A_other "
                               f"with A_other from the fused instance clouds; providers: {', '.join(PROVIDERS)}"),
    "weight": (1.0, "w in A = A_BYE + w * A_other"),
    "clip_weights": ("", "open_clip weights on disk, for method bye+clip"),
    "votes_topic": ("/byenc/votes", "input: per-frame votes (JSON)"),
    "instance_map_topic": ("/byenc/instances", "input: fused instance clouds of the new trial (world frame)"),
    "associations_topic": ("/byenc/associations", "output: associations payload (JSON), reliable + transient local"),
    "markers_topic": ("/byenc/association_markers", "output: MarkerArray, a label per new object and a line "
                                                     "to its reference object's old position"),
    "finalize_service": ("/byenc/finalize", "std_srvs/Trigger service that publishes the final assignment"),
    "publish_rate_hz": (20.0, "most running (final: false) updates per second; sent when votes or the instance "
                              "map changed"),
    "idle_timeout_s": (5.0, "publish the final assignment after this long without votes [s]"),
    "world_frame": (WORLD_FRAME, "frame id of the markers"),
    "qos_depth": (50, "history depth of the reliable votes subscription"),
    **WARNING_PERIOD_PARAMETER,
}


class AssociationNode(Node):
    """Holds the running AssociationState; publishes its assignment as the associations payload."""

    def __init__(self, **kwargs: Any):
        super().__init__("association", **kwargs)
        self.params = p = declare_parameters(self, PARAMETERS)
        if not p.model_dir:
            raise StartupError("association: parameter model_dir is not set (a directory written by `trainer`)")
        self.provider = None
        if p.method != "bye":
            name = p.method.removeprefix("bye+")
            if not p.method.startswith("bye+") or name not in PROVIDERS:
                raise StartupError(f"association: method {p.method!r} is not one of bye, "
                                   f"{', '.join('bye+' + n for n in PROVIDERS)}")
            try:
                self.provider = make_score_provider(name, **({"weights": p.clip_weights} if p.clip_weights else {}))
            except ScoreProviderError as error:
                raise StartupError(f"association: {error}") from error
        try:
            model = SceneModel.load(p.model_dir, "cpu")
        except (CheckpointError, BankError, FileNotFoundError, ValueError) as error:
            raise StartupError(f"association: cannot load model_dir {p.model_dir}: {error}") from error
        self.reference_clouds = usable_clouds(model.reference_clouds)
        self.reference_centroids = model.bank.centroids
        self.state = AssociationState(model.bank.reference_ids)
        self._known_references = set(self.state.reference_ids)
        self.problems = ProblemLog(self, p.warning_period_s)
        self.frames = 0
        self.other: ScoreMatrix | None = None
        self.new_centroids: dict[int, np.ndarray] = {}
        self._stamp = (0, 0)
        self._last_votes_s: float | None = None
        self._changed = False
        self._final = False
        self._published_s = -float("inf")
        self.associations_publisher = self.create_publisher(String, p.associations_topic, latched_qos())
        self.markers_publisher = self.create_publisher(MarkerArray, p.markers_topic, latched_qos())
        self.create_subscription(String, p.votes_topic, self._on_votes, reliable_qos(p.qos_depth))
        # Scoring a new instance map (A_other) takes 50-100 ms; in its own callback group (and executor thread)
        # it does not hold up the votes. _lock guards what it hands over.
        self._lock = threading.Lock()
        self.create_subscription(PointCloud2, p.instance_map_topic, self._on_instances, latched_qos(),
                                 callback_group=MutuallyExclusiveCallbackGroup())
        self.create_service(Trigger, p.finalize_service, self._on_finalize)
        self.create_timer(1.0 / p.publish_rate_hz, self._on_timer)
        self.get_logger().info(f"{p.votes_topic} -> {p.associations_topic} ({p.method}); "
                               f"{len(self._known_references)} reference objects")

    def _on_votes(self, message: String) -> None:
        try:
            votes = parse_votes(message.data)
        except PayloadError as error:
            self.problems.warn(f"votes message rejected: {error}")
            return
        unknown = sorted({i for o in votes.observations for i in o.reference_ids} - self._known_references)
        if unknown:
            self.problems.warn(f"votes {votes.stamp_sec}.{votes.stamp_nanosec:09d} name reference ids {unknown} "
                               "that the model does not have (encoder and association use other models?), skipped")
            return
        for observation in votes.observations:
            self.state.add_votes(observation.new_id, observation.reference_ids)
        self.frames += 1
        self._stamp = (votes.stamp_sec, votes.stamp_nanosec)
        self._last_votes_s = time.monotonic()
        self._changed = True
        self._final = False
        if time.monotonic() - self._published_s >= 1.0 / self.params.publish_rate_hz:
            self.publish(final=False)  # at most publish_rate_hz; otherwise the timer sends it

    def _on_instances(self, message: PointCloud2) -> None:
        try:
            clouds = clouds_from_instances(*unpack_cloud(message))
        except ConversionError as error:
            self.problems.warn(f"instance map rejected: {error}")
            return
        centroids = {i: cloud[:, :3].mean(axis=0) for i, cloud in clouds.items()}
        other = None if self.provider is None else self.provider.score_matrix(usable_clouds(clouds),
                                                                             self.reference_clouds)
        with self._lock:
            self.new_centroids, self.other, self._changed = centroids, other, True

    def _on_timer(self) -> None:
        idle = self._last_votes_s is not None and time.monotonic() - self._last_votes_s >= self.params.idle_timeout_s
        if idle and not self._final:
            self.get_logger().info(f"no votes for {self.params.idle_timeout_s:.1f} s: publishing the final assignment")
            self.publish(final=True)
        elif self._changed:  # new votes clear final; a later instance map alone keeps it
            self.publish(final=self._final)

    def _on_finalize(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        payload = self.publish(final=True)
        matched = sum(item["reference_id"] is not None for item in payload["objects"])
        response.success = True
        response.message = (f"final assignment of {len(payload['objects'])} new objects ({matched} matched) "
                            f"from {self.frames} frames")
        return response

    def publish(self, final: bool) -> dict:
        """Publish the current assignment (and markers); returns the payload."""
        with self._lock:
            assignment = self.state.assign(self.other, weight=self.params.weight)
            payload = self.state.to_payload(*self._stamp, final=final, method=self.params.method,
                                            assignment=assignment)
            payload["frames"] = self.frames
            markers = association_markers(payload, self.new_centroids, self.reference_centroids,
                                          self.params.world_frame)
            self._changed = False
        self.associations_publisher.publish(String(data=json.dumps(payload)))
        self.markers_publisher.publish(markers)
        self._final = self._final or final
        self._published_s = time.monotonic()
        return payload


def main(args: list[str] | None = None) -> int:
    # two threads: votes and timer in one, scoring a new instance map in the other
    return spin_nodes([AssociationNode], args, lambda: MultiThreadedExecutor(num_threads=2))


if __name__ == "__main__":
    sys.exit(main())
