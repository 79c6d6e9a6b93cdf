"""Messages in, Frames out: what the offline bag reader and the live mapper both run on their input messages.

Image topics (colour, depth, instance masks) arrive as sensor_msgs/Image or sensor_msgs/CompressedImage
(decoded as the message's type says: byenc_ros.compressed), CameraInfo beside them. The camera pose of a frame
comes from one of three sources (`PoseSourceConfig.source`):

- "pose": a geometry_msgs/PoseStamped of the camera optical frame, synchronised with the images like a sixth
  topic (the contract of the simulated bags);
- "tf": /tf and /tf_static (tf2_msgs/TFMessage), looked up world_frame -> camera frame at the colour image's
  stamp, interpolated between transforms (byenc_ros.transforms);
- "odometry": nav_msgs/Odometry of the robot base in the world frame plus the camera's extrinsic in the base
  (`camera_in_base`, or from /tf_static), interpolated the same way.

With tf or odometry a frame whose transforms have not arrived yet waits (transforms lag images on a robot); it is
dropped with a warning when the newest image is `max_wait_s` past it, when its stamp is older than the buffered
transforms, and, at the end of a bag, when nothing covers it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from byenc_ros.compressed import depth_from_compressed, instances_from_compressed, rgb_from_compressed
from byenc_ros.conversions import (
    ConversionError,
    depth_from_image,
    instances_from_image,
    intrinsics_from_camera_info,
    pose_to_matrix,
    pose_values_to_matrix,
    rgb_from_image,
    stamp_to_ns,
)
from byenc_ros.frames import Frame
from byenc_ros.sync import FRAME_KEYS, FrameSynchronizer
from byenc_ros.transforms import ExtrapolationError, TransformBuffer, TransformError, odometry_to_matrix

POSE_SOURCES = ("pose", "tf", "odometry")
IMAGE_KEYS = ("color", "depth", "instances")
TRANSFORM_KEYS = ("tf", "tf_static", "odometry")  # streams that feed the transform buffer, not the synchroniser
IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_TYPE = "sensor_msgs/msg/CompressedImage"
MESSAGE_TYPES: dict[str, tuple[str, ...]] = {
    "color": (IMAGE_TYPE, COMPRESSED_TYPE),
    "depth": (IMAGE_TYPE, COMPRESSED_TYPE),
    "instances": (IMAGE_TYPE, COMPRESSED_TYPE),
    "camera_info": ("sensor_msgs/msg/CameraInfo",),
    "pose": ("geometry_msgs/msg/PoseStamped",),
    "tf": ("tf2_msgs/msg/TFMessage",),
    "tf_static": ("tf2_msgs/msg/TFMessage",),
    "odometry": ("nav_msgs/msg/Odometry",),
}


def image_topic_type(topic: str) -> str:
    """The message type of an image topic by image_transport's naming: a topic ending in /compressed or
    /compressedDepth carries CompressedImage, any other Image (what the live mapper subscribes with)."""
    return COMPRESSED_TYPE if topic.rstrip("/").rsplit("/", 1)[-1] in ("compressed", "compressedDepth") else IMAGE_TYPE


@dataclass(frozen=True)
class PoseSourceConfig:
    """Where camera poses come from (see the module docstring). camera_frame: the frame looked up ("" = the
    colour image's header.frame_id); camera_in_base: x y z qx qy qz qw of the camera frame in the odometry's
    child frame (odometry; empty: /tf_static must hold it)."""

    source: str = "pose"
    world_frame: str = "map"
    camera_frame: str = ""
    camera_in_base: tuple[float, ...] = ()
    max_wait_s: float = 1.0
    cache_time_s: float = 30.0

    def __post_init__(self) -> None:
        if self.source not in POSE_SOURCES:
            raise ValueError(f"pose source '{self.source}' is not one of {', '.join(POSE_SOURCES)}")
        if self.camera_in_base:
            pose_values_to_matrix(self.camera_in_base, "camera_in_base")  # 7 finite numbers, a unit quaternion

    @property
    def synchronised_keys(self) -> tuple[str, ...]:
        """The streams matched by stamp: the images and CameraInfo, and PoseStamped with the pose source."""
        return FRAME_KEYS if self.source == "pose" else tuple(k for k in FRAME_KEYS if k != "pose")

    @property
    def transform_keys(self) -> tuple[str, ...]:
        """The streams that feed the transform buffer."""
        return {"pose": (), "tf": ("tf", "tf_static"), "odometry": ("odometry", "tf_static")}[self.source]

    @property
    def keys(self) -> tuple[str, ...]:
        return self.synchronised_keys + self.transform_keys


def frame_from_messages(color: Any, depth: Any, instances: Any, camera_info: Any, T_world_cam: np.ndarray) -> Frame:
    """One frame's image messages (Image or CompressedImage each), CameraInfo and camera pose -> Frame; raises
    ConversionError naming the problem."""
    rgb = rgb_from_compressed(color) if hasattr(color, "format") else rgb_from_image(color)
    depth_m = depth_from_compressed(depth) if hasattr(depth, "format") else depth_from_image(depth)
    ids = instances_from_compressed(instances) if hasattr(instances, "format") else instances_from_image(instances)
    if rgb.shape[:2] != depth_m.shape or ids.shape != depth_m.shape:
        raise ConversionError(
            f"image sizes differ: colour {rgb.shape[1]}x{rgb.shape[0]}, depth {depth_m.shape[1]}x"
            f"{depth_m.shape[0]}, instances {ids.shape[1]}x{ids.shape[0]}"
        )
    K = intrinsics_from_camera_info(camera_info)
    if int(camera_info.width) and int(camera_info.height) and (
        int(camera_info.width), int(camera_info.height)) != (depth_m.shape[1], depth_m.shape[0]):
        raise ConversionError(
            f"camera_info is {camera_info.width}x{camera_info.height}, images are "
            f"{depth_m.shape[1]}x{depth_m.shape[0]}"
        )
    return Frame(stamp_ns=stamp_to_ns(color.header.stamp), rgb=rgb, depth_m=depth_m, instances=ids, K=K,
                 T_world_cam=np.asarray(T_world_cam, np.float64), frame_id=color.header.frame_id)


@dataclass
class AssemblyResult:
    """Frames completed by one push, and (reason, detail) of every message set given up on."""

    frames: list[Frame] = field(default_factory=list)
    problems: list[tuple[str, str]] = field(default_factory=list)


class FrameAssembler:
    """Synchronises a trial's messages, gives each set its camera pose and converts it into a Frame."""

    def __init__(self, poses: PoseSourceConfig = PoseSourceConfig(), slop_ns: int = 20_000_000,
                 queue_size: int = 30):
        self.poses = poses
        self.synchronizer = FrameSynchronizer(poses.synchronised_keys, slop_ns, queue_size)
        self.transforms = TransformBuffer(poses.cache_time_s)
        self._camera_in_base = (pose_values_to_matrix(poses.camera_in_base, "camera_in_base")
                                if poses.camera_in_base else None)
        self._base_frame: str | None = None
        self._waiting: list[dict[str, Any]] = []
        self.dropped = 0

    def push(self, key: str, message: Any) -> AssemblyResult:
        """Add one message of a stream in `poses.keys`."""
        result = AssemblyResult()
        if key in TRANSFORM_KEYS:
            self._add_transform(key, message)
        else:
            synced = self.synchronizer.push(key, stamp_to_ns(message.header.stamp), message)
            result.problems.extend(("unsynchronised", problem) for problem in synced.problems)
            self._waiting.extend(synced.matched)
        self._release(result, final=False)
        return result

    def finish(self) -> AssemblyResult:
        """End of the input: frames still waiting for transforms are converted if they can be, else dropped."""
        result = AssemblyResult()
        self._release(result, final=True)
        return result

    @property
    def waiting(self) -> int:
        """Message sets complete but for their camera pose."""
        return len(self._waiting)

    def _add_transform(self, key: str, message: Any) -> None:
        if key == "odometry":
            parent, child, stamp_ns, T = odometry_to_matrix(message)
            self.transforms.add(parent, child, stamp_ns, T)
            self._base_frame = child
        else:
            self.transforms.add_message(message, static=key == "tf_static")

    def _camera_pose(self, matched: Mapping[str, Any]) -> np.ndarray:
        if self.poses.source == "pose":
            return pose_to_matrix(matched["pose"].pose)
        colour = matched["color"]
        camera = self.poses.camera_frame or colour.header.frame_id
        if not camera:
            raise ConversionError("the colour image has no frame_id and no camera frame is set")
        if self._camera_in_base is not None and self._base_frame is not None and camera not in self.transforms.frames():
            self.transforms.add(self._base_frame, camera, 0, self._camera_in_base, static=True)
        return self.transforms.lookup(self.poses.world_frame, camera, stamp_to_ns(colour.header.stamp))

    def _release(self, result: AssemblyResult, final: bool) -> None:
        """Convert the waiting sets, in stamp order, as far as their poses are known."""
        newest_ns = stamp_to_ns(self._waiting[-1]["color"].header.stamp) if self._waiting else 0
        while self._waiting:
            matched = self._waiting[0]
            stamp_ns = stamp_to_ns(matched["color"].header.stamp)
            try:
                T = self._camera_pose(matched)
            except TransformError as error:
                too_old = isinstance(error, ExtrapolationError) and error.stamp_ns < error.earliest_ns
                if not (final or too_old or newest_ns - stamp_ns > self.poses.max_wait_s * 1e9):
                    return  # its transforms may still come
                self._waiting.pop(0)
                self.dropped += 1
                result.problems.append(("no camera pose", f"frame {stamp_ns}: {error}"))
                continue
            except ConversionError as error:
                self._waiting.pop(0)
                result.problems.append((str(error), f"frame {stamp_ns}: {error}"))
                continue
            self._waiting.pop(0)
            try:
                result.frames.append(frame_from_messages(*(matched[key] for key in IMAGE_KEYS),
                                                         matched["camera_info"], T))
            except ConversionError as error:
                result.problems.append((str(error), f"frame {stamp_ns}: {error}"))
