"""`mapper`: the five contract topics -> synchronised frames -> instance map; publishes each frame's partial
observations on /byenc/observations and, at a low rate, the fused instance map on /byenc/instances."""

from __future__ import annotations

import sys
from functools import partial
from typing import Any

from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, Image, PointCloud2

from byenc_ros.bag_io import CAMERA_FRAME, WORLD_FRAME, TrialTopics
from byenc_ros.conversions import ConversionError, frame_from_messages, stamp_to_ns
from byenc_ros.live import frame_problems, instances_cloud, observation_cloud
from byenc_ros.mapping import InstanceMap, MapConfig
from byenc_ros.nodes.common import (
    WARNING_PERIOD_PARAMETER,
    ParameterTable,
    ProblemLog,
    declare_parameters,
    latched_qos,
    reliable_qos,
    sensor_qos,
    spin_nodes,
)
from byenc_ros.ros_messages import cloud_message
from byenc_ros.sync import FRAME_KEYS, FrameSynchronizer

MESSAGE_TYPES = {"color": Image, "depth": Image, "instances": Image, "camera_info": CameraInfo,
                 "pose": PoseStamped}
_TOPICS, _MAP = TrialTopics(), MapConfig()
PARAMETERS: ParameterTable = {
    **{f"{key}_topic": (topic, f"input {MESSAGE_TYPES[key].__name__} topic ({key})")
       for key, topic in _TOPICS.by_key().items()},
    "observations_topic": ("/byenc/observations", "output: per-frame partial observations (camera frame)"),
    "instance_map_topic": ("/byenc/instances", "output: fused instance clouds (world frame), latched"),
    "input_qos_depth": (10, "history depth of the sensor-data QoS input subscriptions"),
    "output_qos_depth": (50, "history depth of the reliable /byenc/observations publisher"),
    "sync_slop_s": (0.02, "approximate-time sync: largest stamp difference within one frame [s]"),
    "sync_queue_size": (30, "messages per input topic kept while waiting for the frame's other topics"),
    "min_points": (_MAP.min_points, "valid depth points a mask needs to become an observation"),
    "depth_min_m": (_MAP.depth_min_m, "nearest depth used [m]"),
    "depth_max_m": (_MAP.depth_max_m, "farthest depth used [m]"),
    "voxel_size_m": (_MAP.voxel_size_m, "voxel size of the fused instance clouds [m]"),
    "instance_map_period_s": (1.0, "seconds between /byenc/instances updates (only when the map changed)"),
    "world_frame": (WORLD_FRAME, "frame id of /byenc/instances (the frame of the camera poses)"),
    "camera_frame": (CAMERA_FRAME, "frame id of /byenc/observations when the colour image has none"),
    **WARNING_PERIOD_PARAMETER,
}


class MapperNode(Node):
    """Synchronises the contract topics and feeds the instance map; converts, never decides."""

    def __init__(self, **kwargs: Any):
        super().__init__("mapper", **kwargs)
        self.params = p = declare_parameters(self, PARAMETERS)
        self.problems = ProblemLog(self, p.warning_period_s)
        self.synchronizer = FrameSynchronizer(FRAME_KEYS, int(round(p.sync_slop_s * 1e9)), p.sync_queue_size)
        self.instance_map = InstanceMap(MapConfig(min_points=p.min_points, depth_min_m=p.depth_min_m,
                                                  depth_max_m=p.depth_max_m, voxel_size_m=p.voxel_size_m,
                                                  keep_observations=False))
        self.topics = {key: getattr(p, f"{key}_topic") for key in FRAME_KEYS}
        self.received = dict.fromkeys(FRAME_KEYS, 0)
        self._last_stamp_ns: int | None = None
        self._map_changed = False
        for key, topic in self.topics.items():
            self.create_subscription(MESSAGE_TYPES[key], topic, partial(self._on_message, key),
                                     sensor_qos(p.input_qos_depth))
        self.observations_publisher = self.create_publisher(PointCloud2, p.observations_topic,
                                                            reliable_qos(p.output_qos_depth))
        self.instances_publisher = self.create_publisher(PointCloud2, p.instance_map_topic, latched_qos())
        self.create_timer(p.instance_map_period_s, self._publish_instance_map)
        self.get_logger().info(f"mapping {', '.join(self.topics.values())} -> {p.observations_topic}, "
                               f"{p.instance_map_topic}")

    def _on_message(self, key: str, message: Any) -> None:
        self.received[key] += 1
        result = self.synchronizer.push(key, stamp_to_ns(message.header.stamp), message)
        for problem in result.problems:
            silent = [self.topics[k] for k, n in self.received.items() if n == 0]
            self.problems.warn(problem + (f"; nothing received yet on {', '.join(silent)}" if silent else ""))
        for matched in result.matched:
            self._process(matched)

    def _process(self, matched: dict[str, Any]) -> None:
        stamp_ns = stamp_to_ns(matched["color"].header.stamp)
        try:
            frame = frame_from_messages(*(matched[key] for key in FRAME_KEYS))
        except ConversionError as error:
            self.problems.warn(f"frame {stamp_ns}: {error}, skipped")
            return
        for problem in frame_problems(frame):
            self.problems.warn(f"frame {stamp_ns}: {problem}")
        observations = self.instance_map.integrate(frame)
        self._last_stamp_ns = stamp_ns
        self._map_changed = self._map_changed or bool(observations)
        frame_id = matched["color"].header.frame_id or self.params.camera_frame
        self.observations_publisher.publish(
            cloud_message(*observation_cloud(observations, frame.T_world_cam), stamp_ns, frame_id))

    def _publish_instance_map(self) -> None:
        if not self._map_changed:
            return
        self._map_changed = False
        self.instances_publisher.publish(cloud_message(*instances_cloud(self.instance_map.instance_clouds()),
                                                       self._last_stamp_ns, self.params.world_frame))


def main(args: list[str] | None = None) -> int:
    return spin_nodes([MapperNode], args)


if __name__ == "__main__":
    sys.exit(main())
