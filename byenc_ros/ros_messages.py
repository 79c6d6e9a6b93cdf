"""rclpy message builders: numpy arrays -> sensor_msgs / geometry_msgs / visualization_msgs messages.

The only rclpy-specific conversion module; the messages' fields come from the pure `conversions`
descriptions (MessageFields) and the `wire` cloud layout. Byte payloads go in through array.array('B')
(numpy assignment is slow in rclpy).
"""

from __future__ import annotations

import array
import importlib
from collections.abc import Mapping
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from byenc_ros.conversions import MessageFields, frame_message_fields, header_fields
from byenc_ros.frames import Frame
from byenc_ros.wire import CLOUD_FIELDS, CLOUD_POINT_STEP, pack_cloud

LABEL_COLOUR = ColorRGBA(r=1.0, g=1.0, b=1.0, a=1.0)
UNCHANGED_COLOUR = ColorRGBA(r=0.6, g=0.6, b=0.6, a=1.0)
ADDED_COLOUR = ColorRGBA(r=0.2, g=0.6, b=1.0, a=1.0)
MOVED_COLOUR = ColorRGBA(r=1.0, g=0.6, b=0.1, a=0.9)
LINK_COLOUR = ColorRGBA(r=0.2, g=0.9, b=0.3, a=0.9)
REMOVED_COLOUR = ColorRGBA(r=1.0, g=0.2, b=0.2, a=0.35)


def message_class(type_name: str) -> type:
    """'sensor_msgs/msg/Image' -> the rclpy message class."""
    package, kind, name = type_name.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)


def byte_array(data: np.ndarray) -> array.array:
    """A contiguous numpy array's bytes as array.array('B'), the fast input of rclpy uint8[] fields."""
    buffer = array.array("B")
    buffer.frombytes(np.ascontiguousarray(data).reshape(-1).view(np.uint8))
    return buffer


def ros_message(spec: MessageFields) -> Any:
    """MessageFields -> the rclpy message (bytes through array.array('B'), other arrays as lists)."""
    values = {}
    for name, value in spec.fields.items():
        if isinstance(value, MessageFields):
            value = ros_message(value)
        elif isinstance(value, list):
            value = [ros_message(item) if isinstance(item, MessageFields) else item for item in value]
        elif isinstance(value, np.ndarray):
            value = byte_array(value) if value.dtype == np.uint8 else value.tolist()
        values[name] = value
    return message_class(spec.type_name)(**values)


def frame_messages(frame: Frame, camera_frame: str, world_frame: str) -> dict[str, Any]:
    """Frame -> the five contract messages (synchroniser key -> message), as a camera driver sends them."""
    return {key: ros_message(spec) for key, spec in frame_message_fields(frame, camera_frame, world_frame).items()}


def cloud_message(xyz: np.ndarray, rgb: np.ndarray, instance_ids: np.ndarray, stamp_ns: int,
                  frame_id: str) -> PointCloud2:
    """Unordered PointCloud2 with fields x, y, z, rgb (packed) and instance_id (uint32)."""
    count = len(xyz)
    message = PointCloud2(
        header=ros_message(header_fields(stamp_ns, frame_id)), height=1, width=count, is_bigendian=False,
        point_step=CLOUD_POINT_STEP, row_step=CLOUD_POINT_STEP * count, is_dense=True,
        fields=[PointField(name=name, offset=offset, datatype=datatype, count=n)
                for name, offset, datatype, n in CLOUD_FIELDS],
    )
    message.data = byte_array(pack_cloud(xyz, rgb, instance_ids))
    return message


def association_markers(payload: Mapping[str, Any], new_centroids: Mapping[int, np.ndarray],
                        reference_centroids: Mapping[int, np.ndarray], reference_clouds: Mapping[int, np.ndarray],
                        frame_id: str, label_height_m: float = 0.08) -> MarkerArray:
    """What the associations payload says, drawn in the world frame:

    - a text label per new object ('new -> reference (score)'): grey when unchanged, white when moved or not
      yet decided, blue when added (no reference id);
    - moved objects: an arrow from the reference object's old place to the new one; before the final message
      (no status yet) a line links each matched object to its reference object's old place;
    - removed reference objects: a translucent ghost box of their old extent at their old place.

    The first marker deletes the previous set, so objects that lost their match lose their arrow.
    """
    stamp = Time(sec=payload["stamp"]["sec"], nanosec=payload["stamp"]["nanosec"])

    def marker(ns: str, marker_id: int, kind: int, colour: ColorRGBA) -> Marker:
        made = Marker(header=Header(stamp=stamp, frame_id=frame_id), ns=ns, id=marker_id, type=kind,
                      action=Marker.ADD, color=colour)
        made.pose.orientation.w = 1.0
        return made

    def point(xyz: np.ndarray) -> Point:
        return Point(**dict(zip("xyz", map(float, xyz), strict=True)))

    markers = [Marker(header=Header(stamp=stamp, frame_id=frame_id), action=Marker.DELETEALL)]
    for item in payload["objects"]:
        new_id, reference_id, status = item["new_id"], item["reference_id"], item.get("status")
        if new_id not in new_centroids:
            continue
        here = point(new_centroids[new_id])
        colour = (ADDED_COLOUR if reference_id is None else UNCHANGED_COLOUR if status == "unchanged"
                  else LABEL_COLOUR)
        label = marker("labels", new_id, Marker.TEXT_VIEW_FACING, colour)
        label.pose.position = Point(x=here.x, y=here.y, z=here.z + label_height_m)
        label.scale.z = label_height_m
        target = reference_id if reference_id is not None else "new" if status == "added" else "?"
        label.text = f"{new_id} -> {target} ({item['score']:.2f})"
        markers.append(label)
        if reference_id not in reference_centroids or status == "unchanged":
            continue
        there = point(reference_centroids[reference_id])
        if status == "moved":
            arrow = marker("moves", new_id, Marker.ARROW, MOVED_COLOUR)
            arrow.points = [there, here]
            arrow.scale.x, arrow.scale.y, arrow.scale.z = 0.015, 0.04, 0.06  # shaft and head diameters, head length
            markers.append(arrow)
        elif status is None:
            link = marker("links", new_id, Marker.LINE_LIST, LINK_COLOUR)
            link.points = [here, there]
            link.scale.x = 0.01
            markers.append(link)
    for reference_id in payload.get("removed_reference_ids", []):
        cloud = reference_clouds.get(reference_id)
        if cloud is None or not len(cloud):
            continue
        low, high = cloud[:, :3].min(axis=0), cloud[:, :3].max(axis=0)
        ghost = marker("removed", reference_id, Marker.CUBE, REMOVED_COLOUR)
        ghost.pose.position = point((low + high) / 2.0)
        ghost.scale.x, ghost.scale.y, ghost.scale.z = (float(v) for v in np.maximum(high - low, 0.01))
        markers.append(ghost)
    return MarkerArray(markers=markers)
