"""ROS message <-> numpy conversions for Image, CameraInfo, PoseStamped and PointCloud2.

Pure functions, no rclpy import: they read any object with the ROS field names, so they serve
rclpy messages in the nodes and rosbags messages in the offline tools alike. Builders return
plain field dictionaries that each side turns into its own message class.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from byenc_ros.frames import Frame


class ConversionError(ValueError):
    """A message that cannot be converted; the text says why."""


@dataclass(frozen=True)
class ImageEncoding:
    """Element type and channel count of a sensor_msgs/Image encoding."""

    dtype: np.dtype
    channels: int


IMAGE_ENCODINGS: dict[str, ImageEncoding] = {
    "rgb8": ImageEncoding(np.dtype(np.uint8), 3),
    "bgr8": ImageEncoding(np.dtype(np.uint8), 3),
    "rgba8": ImageEncoding(np.dtype(np.uint8), 4),
    "bgra8": ImageEncoding(np.dtype(np.uint8), 4),
    "mono8": ImageEncoding(np.dtype(np.uint8), 1),
    "8UC1": ImageEncoding(np.dtype(np.uint8), 1),
    "mono16": ImageEncoding(np.dtype(np.uint16), 1),
    "16UC1": ImageEncoding(np.dtype(np.uint16), 1),
    "32SC1": ImageEncoding(np.dtype(np.int32), 1),
    "32FC1": ImageEncoding(np.dtype(np.float32), 1),
}
COLOR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8")
DEPTH_ENCODINGS = ("16UC1", "32FC1")
INSTANCE_ENCODINGS = ("16UC1", "32SC1", "mono16", "8UC1", "mono8")

QUATERNION_NORM_TOLERANCE = 1e-2


def stamp_to_ns(stamp: Any) -> int:
    """builtin_interfaces/Time -> integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(stamp_ns: int) -> tuple[int, int]:
    """Integer nanoseconds -> (sec, nanosec)."""
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return sec, nanosec


def as_uint8(data: Any) -> np.ndarray:
    """A flat uint8 view of a message's data field (numpy array, array.array, bytes or list)."""
    if isinstance(data, np.ndarray):
        return data.reshape(-1).view(np.uint8)
    if isinstance(data, list):
        return np.asarray(data, dtype=np.uint8)
    return np.frombuffer(data, dtype=np.uint8)


def image_to_array(msg: Any) -> np.ndarray:
    """sensor_msgs/Image -> (H, W) or (H, W, C) array in native byte order, honouring step and endianness."""
    encoding = IMAGE_ENCODINGS.get(msg.encoding)
    if encoding is None:
        raise ConversionError(f"unsupported image encoding '{msg.encoding}'")
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    row_bytes = width * encoding.channels * encoding.dtype.itemsize
    if height == 0 or width == 0:
        raise ConversionError("empty image (0 height or width)")
    if step < row_bytes:
        raise ConversionError(f"image step {step} is smaller than a row ({row_bytes} bytes)")
    raw = as_uint8(msg.data)
    if raw.size < step * (height - 1) + row_bytes:
        raise ConversionError(f"image data has {raw.size} bytes, expected {step * height}")
    dtype = encoding.dtype.newbyteorder(">" if msg.is_bigendian else "<")
    itemsize = dtype.itemsize
    # numpy views need aligned strides; copy rows out when step padding breaks alignment.
    rows = np.lib.stride_tricks.as_strided(raw, shape=(height, row_bytes), strides=(step, 1))
    values = np.ascontiguousarray(rows).view(dtype).reshape(height, width, encoding.channels)
    if itemsize > 1:
        values = values.astype(encoding.dtype.newbyteorder("="), copy=False)
    return values[:, :, 0] if encoding.channels == 1 else values


def rgb_from_image(msg: Any) -> np.ndarray:
    """Colour image -> (H, W, 3) uint8 RGB."""
    if msg.encoding not in COLOR_ENCODINGS:
        raise ConversionError(f"colour image has encoding '{msg.encoding}', expected one of {COLOR_ENCODINGS}")
    pixels = image_to_array(msg)
    if msg.encoding.startswith("bgr"):
        pixels = pixels[:, :, 2::-1]
    return np.ascontiguousarray(pixels[:, :, :3])


def depth_from_image(msg: Any) -> np.ndarray:
    """Depth image (16UC1 mm or 32FC1 m) -> (H, W) float32 metres with 0 where invalid."""
    if msg.encoding not in DEPTH_ENCODINGS:
        raise ConversionError(f"depth image has encoding '{msg.encoding}', expected one of {DEPTH_ENCODINGS}")
    values = image_to_array(msg)
    if msg.encoding == "16UC1":
        return values.astype(np.float32) * np.float32(0.001)
    depth = values.astype(np.float32, copy=True)
    depth[~np.isfinite(depth) | (depth < 0.0)] = 0.0
    return depth


def instances_from_image(msg: Any) -> np.ndarray:
    """Instance-id image -> (H, W) int32, 0 where no instance (negative ids count as none)."""
    if msg.encoding not in INSTANCE_ENCODINGS:
        raise ConversionError(
            f"instance image has encoding '{msg.encoding}', expected one of {INSTANCE_ENCODINGS}"
        )
    ids = image_to_array(msg).astype(np.int32)
    ids[ids < 0] = 0
    return ids


def intrinsics_from_camera_info(msg: Any) -> np.ndarray:
    """sensor_msgs/CameraInfo -> (3, 3) float64 K; rejects an all-zero or non-finite K."""
    K = np.asarray(msg.k, dtype=np.float64).reshape(3, 3)
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0.0 or K[1, 1] <= 0.0:
        raise ConversionError("camera_info K is zero or invalid (fx, fy must be positive)")
    return K


def quaternion_to_rotation(x: float, y: float, z: float, w: float) -> np.ndarray:
    """Unit quaternion (x, y, z, w) -> (3, 3) rotation matrix."""
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_to_quaternion(R: np.ndarray) -> tuple[float, float, float, float]:
    """(3, 3) rotation matrix -> unit quaternion (x, y, z, w)."""
    trace = float(np.trace(R))
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        w, x, y, z = 0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        w, x, y, z = (R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        w, x, y, z = (R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        w, x, y, z = (R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s
    return float(x), float(y), float(z), float(w)


def pose_values_to_matrix(values: Any, what: str = "pose") -> np.ndarray:
    """(x, y, z, qx, qy, qz, qw) -> (4, 4) float64; rejects NaN and clearly non-unit quaternions."""
    values = np.asarray(values, dtype=np.float64)
    if values.shape != (7,):
        raise ConversionError(f"{what} needs 7 numbers (x y z qx qy qz qw), got {values.size}")
    if not np.all(np.isfinite(values)):
        raise ConversionError(f"{what} contains NaN or inf")
    norm = float(np.linalg.norm(values[3:]))
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise ConversionError(f"{what} quaternion is not unit length (norm {norm:.4f})")
    T = np.eye(4)
    T[:3, :3] = quaternion_to_rotation(*(values[3:] / norm))
    T[:3, 3] = values[:3]
    return T


def pose_to_matrix(pose: Any) -> np.ndarray:
    """geometry_msgs/Pose -> (4, 4) float64; rejects NaN and clearly non-unit quaternions."""
    p, q = pose.position, pose.orientation
    return pose_values_to_matrix([p.x, p.y, p.z, q.x, q.y, q.z, q.w])


def matrix_to_pose_fields(T: np.ndarray) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
    """(4, 4) pose -> ((x, y, z), (qx, qy, qz, qw))."""
    position = (float(T[0, 3]), float(T[1, 3]), float(T[2, 3]))
    return position, rotation_to_quaternion(T[:3, :3])


def image_fields(array: np.ndarray, encoding: str) -> dict[str, Any]:
    """numpy image -> Image fields (height, width, encoding, is_bigendian, step, data as flat uint8)."""
    spec = IMAGE_ENCODINGS.get(encoding)
    if spec is None:
        raise ConversionError(f"unsupported image encoding '{encoding}'")
    pixels = np.ascontiguousarray(array, dtype=spec.dtype.newbyteorder("<"))
    if pixels.ndim == 2:
        pixels = pixels[:, :, None]
    if pixels.shape[2] != spec.channels:
        raise ConversionError(f"{encoding} needs {spec.channels} channels, array has {pixels.shape[2]}")
    height, width = pixels.shape[:2]
    return {
        "height": height,
        "width": width,
        "encoding": encoding,
        "is_bigendian": 0,
        "step": width * spec.channels * spec.dtype.itemsize,
        "data": pixels.reshape(-1).view(np.uint8),
    }


def depth_to_millimetres(depth_m: np.ndarray) -> np.ndarray:
    """float metres (0/NaN invalid) -> uint16 millimetres (0 invalid), clipped to 65.535 m."""
    depth = np.nan_to_num(depth_m, nan=0.0, posinf=0.0, neginf=0.0)
    return np.clip(np.rint(depth * 1000.0), 0, 65535).astype(np.uint16)


def camera_info_fields(K: np.ndarray, width: int, height: int) -> dict[str, Any]:
    """Pinhole, rectified CameraInfo fields but header and roi (nested messages)."""
    P = np.zeros((3, 4))
    P[:3, :3] = K
    return {
        "height": int(height),
        "width": int(width),
        "distortion_model": "plumb_bob",
        "d": np.zeros(5),
        "k": np.asarray(K, dtype=np.float64).reshape(-1),
        "r": np.eye(3).reshape(-1),
        "p": P.reshape(-1),
        "binning_x": 0,
        "binning_y": 0,
    }


@dataclass(frozen=True)
class MessageFields:
    """A message as its type name and every field's value (nested messages are MessageFields too; arrays
    are numpy): one description that the rosbags (bag_io) and rclpy (ros_messages) builders both turn
    into their own message classes."""

    type_name: str
    fields: dict[str, Any]


def header_fields(stamp_ns: int, frame_id: str) -> MessageFields:
    sec, nanosec = ns_to_stamp(stamp_ns)
    return MessageFields("std_msgs/msg/Header", {
        "stamp": MessageFields("builtin_interfaces/msg/Time", {"sec": sec, "nanosec": nanosec}),
        "frame_id": frame_id,
    })


def image_message_fields(pixels: np.ndarray, encoding: str, stamp_ns: int, frame_id: str) -> MessageFields:
    return MessageFields("sensor_msgs/msg/Image",
                         {"header": header_fields(stamp_ns, frame_id), **image_fields(pixels, encoding)})


def camera_info_message_fields(K: np.ndarray, width: int, height: int, stamp_ns: int,
                               frame_id: str) -> MessageFields:
    roi = MessageFields("sensor_msgs/msg/RegionOfInterest",
                        {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False})
    return MessageFields("sensor_msgs/msg/CameraInfo", {"header": header_fields(stamp_ns, frame_id),
                                                        **camera_info_fields(K, width, height), "roi": roi})


def _pose_fields(T: np.ndarray) -> MessageFields:
    (x, y, z), (qx, qy, qz, qw) = matrix_to_pose_fields(T)
    return MessageFields("geometry_msgs/msg/Pose", {
        "position": MessageFields("geometry_msgs/msg/Point", {"x": x, "y": y, "z": z}),
        "orientation": MessageFields("geometry_msgs/msg/Quaternion", {"x": qx, "y": qy, "z": qz, "w": qw}),
    })


def _vector3(x: float, y: float, z: float) -> MessageFields:
    return MessageFields("geometry_msgs/msg/Vector3", {"x": x, "y": y, "z": z})


def pose_message_fields(T: np.ndarray, stamp_ns: int, frame_id: str) -> MessageFields:
    return MessageFields("geometry_msgs/msg/PoseStamped",
                         {"header": header_fields(stamp_ns, frame_id), "pose": _pose_fields(T)})


def tf_message_fields(transforms: list[tuple[np.ndarray, int, str, str]]) -> MessageFields:
    """[(T_parent_child, stamp_ns, parent, child), ...] -> tf2_msgs/TFMessage fields."""
    stamped = []
    for T, stamp_ns, parent, child in transforms:
        (x, y, z), (qx, qy, qz, qw) = matrix_to_pose_fields(T)
        transform = MessageFields("geometry_msgs/msg/Transform", {
            "translation": _vector3(x, y, z),
            "rotation": MessageFields("geometry_msgs/msg/Quaternion", {"x": qx, "y": qy, "z": qz, "w": qw})})
        stamped.append(MessageFields("geometry_msgs/msg/TransformStamped", {
            "header": header_fields(stamp_ns, parent), "child_frame_id": child, "transform": transform}))
    return MessageFields("tf2_msgs/msg/TFMessage", {"transforms": stamped})


def odometry_message_fields(T: np.ndarray, stamp_ns: int, frame_id: str, child_frame_id: str) -> MessageFields:
    """nav_msgs/Odometry fields of a pose T of child_frame_id in frame_id (zero twist, zero covariances)."""
    twist = MessageFields("geometry_msgs/msg/Twist", {"linear": _vector3(0.0, 0.0, 0.0),
                                                      "angular": _vector3(0.0, 0.0, 0.0)})
    return MessageFields("nav_msgs/msg/Odometry", {
        "header": header_fields(stamp_ns, frame_id), "child_frame_id": child_frame_id,
        "pose": MessageFields("geometry_msgs/msg/PoseWithCovariance",
                              {"pose": _pose_fields(T), "covariance": np.zeros(36)}),
        "twist": MessageFields("geometry_msgs/msg/TwistWithCovariance",
                               {"twist": twist, "covariance": np.zeros(36)}),
    })


def frame_message_fields(frame: Frame, camera_frame: str, world_frame: str) -> dict[str, MessageFields]:
    """Frame -> the five contract messages (synchroniser key -> fields), as a camera driver sends them:
    rgb8 colour, 16UC1 millimetre depth, 16UC1 instance ids, CameraInfo, PoseStamped in world_frame."""
    if frame.instances.size and int(frame.instances.max()) > 65535:
        raise ConversionError(f"frame {frame.stamp_ns}: instance id above 65535 does not fit 16UC1")
    stamp = frame.stamp_ns
    return {
        "color": image_message_fields(frame.rgb, "rgb8", stamp, camera_frame),
        "depth": image_message_fields(depth_to_millimetres(frame.depth_m), "16UC1", stamp, camera_frame),
        "instances": image_message_fields(frame.instances.astype(np.uint16), "16UC1", stamp, camera_frame),
        "camera_info": camera_info_message_fields(frame.K, frame.width, frame.height, stamp, camera_frame),
        "pose": pose_message_fields(frame.T_world_cam, stamp, world_frame),
    }


# sensor_msgs/PointField datatypes
POINTFIELD_DTYPES: dict[int, np.dtype] = {
    1: np.dtype(np.int8),
    2: np.dtype(np.uint8),
    3: np.dtype(np.int16),
    4: np.dtype(np.uint16),
    5: np.dtype(np.int32),
    6: np.dtype(np.uint32),
    7: np.dtype(np.float32),
    8: np.dtype(np.float64),
}


def point_fields(dtype: np.dtype) -> tuple[tuple[str, int, int, int], ...]:
    """(name, offset, datatype, count) of every field of a little-endian structured point dtype."""
    datatype_of = {np.dtype(t).newbyteorder("<"): code for code, t in POINTFIELD_DTYPES.items()}
    return tuple((name, int(offset), datatype_of[field.newbyteorder("<")], 1)
                 for name, (field, offset) in dtype.fields.items())


def read_point_fields(msg: Any, dtypes: dict[str, np.dtype | None]) -> dict[str, np.ndarray]:
    """PointCloud2 -> {name: (N,) array} of the named fields, honouring offsets, row padding and endianness.

    dtypes[name] reinterprets a field's bytes (e.g. packed rgb float32 as uint32); None keeps its datatype."""
    offsets = {f.name: (int(f.offset), int(f.datatype)) for f in msg.fields}
    missing = [name for name in dtypes if name not in offsets]
    if missing:
        raise ConversionError(f"point cloud lacks fields {missing}")
    height, width = int(msg.height), int(msg.width)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    raw = as_uint8(msg.data)
    if raw.size < row_step * height or row_step < point_step * width:
        raise ConversionError(f"point cloud data has {raw.size} bytes, expected {row_step * height}")
    rows = raw[: row_step * height].reshape(height, row_step)[:, : point_step * width]
    points = np.ascontiguousarray(rows).reshape(height * width, point_step)
    order = ">" if msg.is_bigendian else "<"
    columns = {}
    for name, as_dtype in dtypes.items():
        offset, datatype = offsets[name]
        if as_dtype is None and datatype not in POINTFIELD_DTYPES:
            raise ConversionError(f"point cloud field {name} has unknown datatype {datatype}")
        dtype = np.dtype(as_dtype or POINTFIELD_DTYPES[datatype]).newbyteorder(order)
        if offset + dtype.itemsize > point_step:
            raise ConversionError(f"point cloud field {name} at offset {offset} lies outside the point")
        column = np.ascontiguousarray(points[:, offset: offset + dtype.itemsize]).view(dtype).reshape(-1)
        columns[name] = column.astype(dtype.newbyteorder("="))
    return columns
