"""rclpy message builders: numpy arrays -> sensor_msgs / geometry_msgs / visualization_msgs messages.

The only rclpy-specific conversion module; the field layouts come from the pure `conversions`
builders. Byte payloads go in through array.array('B') (numpy assignment is slow in rclpy).
"""

from __future__ import annotations

import array
import importlib
from collections.abc import Mapping
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, PoseStamped
from sensor_msgs.msg import CameraInfo, Image, PointCloud2, PointField
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from byenc_ros.conversions import (
    CLOUD_FIELDS,
    CLOUD_POINT_STEP,
    camera_info_fields,
    depth_to_millimetres,
    image_fields,
    matrix_to_pose_fields,
    ns_to_stamp,
    pack_cloud,
)
from byenc_ros.frames import Frame

LABEL_COLOUR = ColorRGBA(r=1.0, g=1.0, b=1.0, a=1.0)
UNMATCHED_COLOUR = ColorRGBA(r=1.0, g=0.3, b=0.2, a=1.0)
LINK_COLOUR = ColorRGBA(r=0.2, g=0.9, b=0.3, a=0.9)


def message_class(type_name: str) -> type:
    """'sensor_msgs/msg/Image' -> the rclpy message class."""
    package, kind, name = type_name.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)


def byte_array(data: np.ndarray) -> array.array:
    """A contiguous numpy array's bytes as array.array('B'), the fast input of rclpy uint8[] fields."""
    buffer = array.array("B")
    buffer.frombytes(np.ascontiguousarray(data).reshape(-1).view(np.uint8))
    return buffer


def header(stamp_ns: int, frame_id: str) -> Header:
    sec, nanosec = ns_to_stamp(stamp_ns)
    return Header(stamp=Time(sec=sec, nanosec=nanosec), frame_id=frame_id)


def image_message(pixels: np.ndarray, encoding: str, stamp_ns: int, frame_id: str) -> Image:
    fields = image_fields(pixels, encoding)
    data = fields.pop("data")
    message = Image(header=header(stamp_ns, frame_id), **fields)
    message.data = byte_array(data)
    return message


def camera_info_message(K: np.ndarray, width: int, height: int, stamp_ns: int, frame_id: str) -> CameraInfo:
    fields = camera_info_fields(K, width, height)
    return CameraInfo(header=header(stamp_ns, frame_id), **{**fields, "d": fields["d"].tolist()})


def pose_message(T_world_cam: np.ndarray, stamp_ns: int, frame_id: str) -> PoseStamped:
    (x, y, z), (qx, qy, qz, qw) = matrix_to_pose_fields(T_world_cam)
    message = PoseStamped(header=header(stamp_ns, frame_id))
    message.pose.position.x, message.pose.position.y, message.pose.position.z = x, y, z
    message.pose.orientation.x, message.pose.orientation.y = qx, qy
    message.pose.orientation.z, message.pose.orientation.w = qz, qw
    return message


def frame_messages(frame: Frame, camera_frame: str, world_frame: str) -> dict[str, Any]:
    """Frame -> the five contract messages (synchroniser key -> message), as a camera driver sends them."""
    return {
        "color": image_message(frame.rgb, "rgb8", frame.stamp_ns, camera_frame),
        "depth": image_message(depth_to_millimetres(frame.depth_m), "16UC1", frame.stamp_ns, camera_frame),
        "instances": image_message(frame.instances.astype(np.uint16), "16UC1", frame.stamp_ns, camera_frame),
        "camera_info": camera_info_message(frame.K, frame.width, frame.height, frame.stamp_ns, camera_frame),
        "pose": pose_message(frame.T_world_cam, frame.stamp_ns, world_frame),
    }


def cloud_message(xyz: np.ndarray, rgb: np.ndarray, instance_ids: np.ndarray, stamp_ns: int,
                  frame_id: str) -> PointCloud2:
    """Unordered PointCloud2 with fields x, y, z, rgb (packed) and instance_id (uint32)."""
    count = len(xyz)
    message = PointCloud2(
        header=header(stamp_ns, frame_id), height=1, width=count, is_bigendian=False,
        point_step=CLOUD_POINT_STEP, row_step=CLOUD_POINT_STEP * count, is_dense=True,
        fields=[PointField(name=name, offset=offset, datatype=datatype, count=n)
                for name, offset, datatype, n in CLOUD_FIELDS],
    )
    message.data = byte_array(pack_cloud(xyz, rgb, instance_ids))
    return message


def association_markers(payload: Mapping[str, Any], new_centroids: Mapping[int, np.ndarray],
                        reference_centroids: Mapping[int, np.ndarray], frame_id: str,
                        label_height_m: float = 0.08) -> MarkerArray:
    """A text label per new object ('new -> reference') and a line to its reference object's old position.

    The first marker deletes the previous set, so objects that lost their match lose their line.
    """
    stamp = Time(sec=payload["stamp"]["sec"], nanosec=payload["stamp"]["nanosec"])
    markers = [Marker(header=Header(stamp=stamp, frame_id=frame_id), action=Marker.DELETEALL)]
    for item in payload["objects"]:
        new_id, reference_id = item["new_id"], item["reference_id"]
        if new_id not in new_centroids:
            continue
        here = Point(**dict(zip("xyz", map(float, new_centroids[new_id]), strict=True)))
        label = Marker(header=Header(stamp=stamp, frame_id=frame_id), ns="labels", id=new_id,
                       type=Marker.TEXT_VIEW_FACING, action=Marker.ADD,
                       color=LABEL_COLOUR if reference_id is not None else UNMATCHED_COLOUR)
        label.pose.position = Point(x=here.x, y=here.y, z=here.z + label_height_m)
        label.pose.orientation.w = 1.0
        label.scale.z = label_height_m
        label.text = f"{new_id} -> {reference_id if reference_id is not None else '?'} ({item['score']:.2f})"
        markers.append(label)
        if reference_id in reference_centroids:
            there = Point(**dict(zip("xyz", map(float, reference_centroids[reference_id]), strict=True)))
            link = Marker(header=Header(stamp=stamp, frame_id=frame_id), ns="links", id=new_id,
                          type=Marker.LINE_LIST, action=Marker.ADD, color=LINK_COLOUR, points=[here, there])
            link.pose.orientation.w = 1.0
            link.scale.x = 0.01
            markers.append(link)
    return MarkerArray(markers=markers)
