"""`mapper`: colour, depth and mask images (raw or compressed), CameraInfo and the camera pose (PoseStamped, or
nav_msgs/Odometry of the base plus the camera extrinsic) -> synchronised frames -> instance map; publishes each
frame's partial observations on byenc/observations and, at a low rate, the fused instance map on byenc/instances."""

from __future__ import annotations

import json
import sys
from functools import partial
from pathlib import Path
from typing import Any

import rclpy
from rclpy.node import Node
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import String

from byenc_ros.bag_io import CAMERA_FRAME, WORLD_FRAME, TrialTopics
from byenc_ros.conversions import ConversionError, stamp_to_ns
from byenc_ros.frame_assembly import IMAGE_KEYS, MESSAGE_TYPES, FrameAssembler, PoseSourceConfig, image_topic_type
from byenc_ros.frames import Frame
from byenc_ros.live import FrameCounts, FrameLedger, frame_problems
from byenc_ros.mapping import INSTANCES_NAME, MAP_DIR, InstanceMap, MapConfig, load_instance_clouds
from byenc_ros.mask_tracking import INSTANCE_ID_MODES
from byenc_ros.nodes.common import (
    QOS_DEPTH_RANGE,
    WARNING_PERIOD_PARAMETER,
    ParameterSpec,
    ParameterTable,
    ProblemLog,
    StartupError,
    declare_parameters,
    latched_qos,
    reliable_qos,
    sensor_qos,
    spin_nodes,
)
from byenc_ros.ros_messages import cloud_message, message_class
from byenc_ros.visibility import PlaceChecker, place_config
from byenc_ros.wire import (
    FRAME_COUNTS_TOPIC,
    INSTANCE_MERGES_TOPIC,
    INSTANCES_TOPIC,
    OBSERVATIONS_TOPIC,
    PLACE_CHECKS_TOPIC,
    frame_counts_payload,
    instance_merges_payload,
    instances_cloud,
    observation_cloud,
    place_checks_payload,
)

LIVE_POSE_SOURCES = ("pose", "odometry")  # tf needs tf2_msgs, which is not installable here
_TOPICS, _MAP = TrialTopics(), MapConfig()
_TOPIC_DESCRIPTIONS = {
    **{key: f"input {key} image topic: sensor_msgs/Image, or CompressedImage when the name ends in /compressed "
            "(depth: /compressedDepth), as image_transport names them" for key in IMAGE_KEYS},
    "camera_info": "input CameraInfo topic", "pose": "input PoseStamped topic of the camera optical frame "
                                                     "(pose_source pose)",
    "odometry": "input nav_msgs/Odometry topic of the robot base in world_frame (pose_source odometry)",
}
PARAMETERS: ParameterTable = {
    # relative names: /camera/... in the root namespace, /<ns>/camera/... under `-r __ns:=/<ns>`
    **{f"{key}_topic": ParameterSpec(topic.lstrip("/"), _TOPIC_DESCRIPTIONS[key])
       for key, topic in _TOPICS.by_key((*IMAGE_KEYS, "camera_info", "pose", "odometry")).items()},
    "pose_source": ParameterSpec("pose", "camera poses from a PoseStamped of the optical frame (pose) or from "
                                         "Odometry of the base plus camera_in_base (odometry)",
                                 choices=LIVE_POSE_SOURCES),
    "camera_in_base": ParameterSpec([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
                                    "pose_source odometry: x y z qx qy qz qw of the camera optical frame in the "
                                    "odometry's child frame (the base)"),
    "pose_wait_s": ParameterSpec(1.0, "pose_source odometry: how long a frame waits for odometry past its stamp "
                                      "before it is dropped [s]", (0.0, 60.0)),
    "observations_topic": ParameterSpec(OBSERVATIONS_TOPIC, "output: per-frame partial observations (camera frame)"),
    "instance_map_topic": ParameterSpec(INSTANCES_TOPIC, "output: fused instance clouds (world frame), latched"),
    "input_qos_depth": ParameterSpec(10, "history depth of the sensor-data QoS input subscriptions",
                                     QOS_DEPTH_RANGE),
    "output_qos_depth": ParameterSpec(50, "history depth of the reliable observations publisher", QOS_DEPTH_RANGE),
    "sync_slop_s": ParameterSpec(0.02, "approximate-time sync: largest stamp difference within one frame [s]",
                                 (0.0, 1.0)),
    "sync_queue_size": ParameterSpec(30, "messages per input topic kept while waiting for the frame's other "
                                         "topics", (1, 10000)),
    "min_points": ParameterSpec(_MAP.min_points, "valid depth points a mask needs to become an observation",
                                (1, 1_000_000)),
    "depth_min_m": ParameterSpec(_MAP.depth_min_m, "nearest depth used [m]", (0.0, 100.0)),
    "depth_max_m": ParameterSpec(_MAP.depth_max_m, "farthest depth used [m]", (0.0, 100.0)),
    "voxel_size_m": ParameterSpec(_MAP.voxel_size_m, "voxel size of the fused instance clouds [m]", (0.001, 1.0)),
    "instance_ids": ParameterSpec(_MAP.instance_ids, "consistent: a mask id is one object through the trial; "
                                                     "per_frame: a per-frame segmenter's labels, associated in 3D",
                                  choices=INSTANCE_ID_MODES),
    "instance_map_period_s": ParameterSpec(1.0, "seconds between instance map updates (only when the map "
                                                "changed)", (0.01, 3600.0)),
    "world_frame": ParameterSpec(WORLD_FRAME, "frame id of the instance map (the frame of the camera poses)"),
    "model_dir": ParameterSpec("", "trained scene model directory: with it, every frame also checks the reference "
                                   "objects' old places (free / occupied, for removed vs unseen); empty: no checks"),
    "place_checks_topic": ParameterSpec(PLACE_CHECKS_TOPIC, "output: place checks so far (JSON), latched, with "
                                                            "the instance map"),
    "camera_frame": ParameterSpec(CAMERA_FRAME, "frame id of the observations when the colour image has none"),
    "instance_merges_topic": ParameterSpec(INSTANCE_MERGES_TOPIC, "output (instance_ids per_frame): merged and kept "
                                                                  "instances (JSON), latched, with the instance map"),
    "frame_counts_topic": ParameterSpec(FRAME_COUNTS_TOPIC, "output: frames seen, mapped and missing from the input's "
                                                            "stamp sequence (JSON), latched, with the instance map"),
    **WARNING_PERIOD_PARAMETER,
}


class MapperNode(Node):
    """Synchronises the contract topics and feeds the instance map; converts, never decides."""

    def __init__(self, **kwargs: Any):
        super().__init__("mapper", **kwargs)
        self.params = p = declare_parameters(self, PARAMETERS)
        self.problems = ProblemLog(self, p.warning_period_s)
        try:
            poses = PoseSourceConfig(p.pose_source, p.world_frame, max_wait_s=p.pose_wait_s,
                                     camera_in_base=tuple(p.camera_in_base) if p.pose_source == "odometry" else ())
        except ValueError as error:
            raise StartupError(f"mapper: parameter camera_in_base: {error}") from error
        self.assembler = FrameAssembler(poses, int(round(p.sync_slop_s * 1e9)), p.sync_queue_size)
        self.instance_map = InstanceMap(MapConfig(min_points=p.min_points, depth_min_m=p.depth_min_m,
                                                  depth_max_m=p.depth_max_m, voxel_size_m=p.voxel_size_m,
                                                  instance_ids=p.instance_ids, keep_observations=False))
        # odometry live: the extrinsic is camera_in_base (/tf_static needs tf2_msgs, not installable here)
        keys = poses.synchronised_keys + (("odometry",) if p.pose_source == "odometry" else ())
        self.topics = {key: getattr(p, f"{key}_topic") for key in keys}
        self.received = dict.fromkeys(self.topics, 0)
        self.ledger = FrameLedger(self.assembler.synchronizer.slop_ns)
        self._counts_published: FrameCounts | None = None
        self._last_stamp_ns: int | None = None
        self._map_changed = False
        self.places: PlaceChecker | None = None
        self._place_frames_published = 0
        if p.model_dir:
            try:
                clouds, _ = load_instance_clouds(Path(p.model_dir) / MAP_DIR / INSTANCES_NAME)
            except (OSError, ValueError) as error:
                raise StartupError(f"mapper: cannot load model_dir {p.model_dir}: {error}") from error
            self.places = PlaceChecker(clouds, place_config(self.instance_map.config))
        self.place_checks_publisher = self.create_publisher(String, p.place_checks_topic, latched_qos())
        for key, topic in self.topics.items():
            type_name = image_topic_type(topic) if key in IMAGE_KEYS else MESSAGE_TYPES[key][0]
            self.create_subscription(message_class(type_name), topic, partial(self._on_message, key),
                                     sensor_qos(p.input_qos_depth))
        self.observations_publisher = self.create_publisher(PointCloud2, p.observations_topic,
                                                            reliable_qos(p.output_qos_depth))
        self.instances_publisher = self.create_publisher(PointCloud2, p.instance_map_topic, latched_qos())
        self.merges_publisher = (self.create_publisher(String, p.instance_merges_topic, latched_qos())
                                 if self.instance_map.tracker is not None else None)
        self.frame_counts_publisher = self.create_publisher(String, p.frame_counts_topic, latched_qos())
        self.create_timer(p.instance_map_period_s, self._publish_instance_map)
        self.get_logger().info(f"mapping {', '.join(self.topics.values())} -> {p.observations_topic}, "
                               f"{p.instance_map_topic}")

    def _on_message(self, key: str, message: Any) -> None:
        self.received[key] += 1
        if key in self.assembler.poses.synchronised_keys:  # a frame's message (not odometry)
            self.ledger.see(stamp_to_ns(message.header.stamp))
        try:
            result = self.assembler.push(key, message)
        except ConversionError as error:  # a transform that cannot be stored (NaN, non-unit quaternion, loop)
            self.problems.warn(f"{self.topics[key]}: {error}, ignored")
            return
        for _, problem in result.problems:
            silent = [self.topics[k] for k, n in self.received.items() if n == 0]
            self.problems.warn(problem + (f"; nothing received yet on {', '.join(silent)}" if silent else ""))
        for frame in result.frames:
            self._process(frame)

    def _process(self, frame: Frame) -> None:
        for problem in frame_problems(frame):
            self.problems.warn(f"frame {frame.stamp_ns}: {problem}")
        if self.places is not None:
            self.places.update(frame)
        observations = self.instance_map.integrate(frame)
        self.ledger.mapped += 1
        self._last_stamp_ns = frame.stamp_ns
        self._map_changed = self._map_changed or bool(observations)
        self.observations_publisher.publish(cloud_message(*observation_cloud(observations, frame.T_world_cam),
                                                          frame.stamp_ns, frame.frame_id or self.params.camera_frame))

    def destroy_node(self) -> None:
        """Say what was mapped before going away (the first thing to look at when frames seem to be missing).
        Not through the node's logger: after Ctrl-C its context is gone and /rosout cannot take it."""
        received = ", ".join(f"{key} {count}" for key, count in self.received.items())
        dropped = self.assembler.synchronizer.dropped
        counts, span = self.ledger.counts(), self.ledger.span_ns
        seen = (f"{counts.seen} frames seen ({span[0] / 1e9:.3f}-{span[1] / 1e9:.3f} s), {counts.missing} missing "
                "between them, " if span else "")
        rclpy.logging.get_logger("byenc_ros").info(
            f"{self.get_fully_qualified_name()}: {seen}{counts.mapped} frames mapped, {dropped} messages dropped by "
            f"the synchroniser, {self.assembler.dropped} frames without a camera pose; messages received: {received}")
        super().destroy_node()

    def _publish_instance_map(self) -> None:
        counts = self.ledger.counts()
        if counts != self._counts_published:
            self._counts_published = counts
            self.frame_counts_publisher.publish(String(data=json.dumps(frame_counts_payload(
                counts, self._last_stamp_ns or 0))))
        if self.places is not None and self.places.frames != self._place_frames_published:
            self._place_frames_published = self.places.frames
            payload = place_checks_payload(self.places.evidence, self.places.frames, self._last_stamp_ns or 0)
            self.place_checks_publisher.publish(String(data=json.dumps(payload)))
        if not self._map_changed:
            return
        self._map_changed = False
        if self.merges_publisher is not None:  # before the map, so the association never lacks a map's merges
            payload = instance_merges_payload(self.instance_map.merged_ids, self.instance_map.instance_ids,
                                              self._last_stamp_ns or 0)
            self.merges_publisher.publish(String(data=json.dumps(payload)))
        self.instances_publisher.publish(cloud_message(*instances_cloud(self.instance_map.instance_clouds()),
                                                       self._last_stamp_ns, self.params.world_frame))


def main(args: list[str] | None = None) -> int:
    return spin_nodes([MapperNode], args)


if __name__ == "__main__":
    sys.exit(main())
