"""Image / CameraInfo / pose / PointCloud2 conversions on rosbags message objects (no rclpy)."""

from __future__ import annotations

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from byenc_ros.conversions import (
    IMAGE_ENCODINGS,
    ConversionError,
    depth_from_image,
    image_fields,
    image_to_array,
    instances_from_image,
    intrinsics_from_camera_info,
    matrix_to_pose_fields,
    pose_to_matrix,
    quaternion_to_rotation,
    rgb_from_image,
)
from byenc_ros.frame_assembly import frame_from_messages
from byenc_ros.wire import CLOUD_FIELDS, CLOUD_POINT_STEP, pack_cloud, unpack_cloud

TYPES = get_typestore(Stores.ROS2_JAZZY).types
Header = TYPES["std_msgs/msg/Header"]
Time = TYPES["builtin_interfaces/msg/Time"]


def header() -> object:
    return Header(stamp=Time(sec=5, nanosec=7), frame_id="cam")


def image(array: np.ndarray, encoding: str, padding: int = 0, big_endian: bool = False) -> object:
    """An Image message with optional row padding and byte order."""
    fields = image_fields(array, encoding)
    rows = fields["data"].reshape(fields["height"], fields["step"])
    if big_endian:
        itemsize = IMAGE_ENCODINGS[encoding].dtype.itemsize
        rows = rows.reshape(fields["height"], -1, itemsize)[:, :, ::-1].reshape(fields["height"], -1)
    padded = np.zeros((fields["height"], fields["step"] + padding), np.uint8)
    padded[:, : fields["step"]] = rows
    fields.update(step=fields["step"] + padding, data=padded.reshape(-1), is_bigendian=int(big_endian))
    return TYPES["sensor_msgs/msg/Image"](header=header(), **fields)


def sample(encoding: str, rng: np.random.Generator) -> np.ndarray:
    spec = IMAGE_ENCODINGS[encoding]
    shape = (5, 7, spec.channels) if spec.channels > 1 else (5, 7)
    if spec.dtype.kind == "f":
        return rng.uniform(0.2, 9.0, shape).astype(spec.dtype)
    info = np.iinfo(spec.dtype)
    return rng.integers(info.min, info.max, shape, dtype=spec.dtype, endpoint=True)


@pytest.mark.parametrize("encoding", sorted(IMAGE_ENCODINGS))
@pytest.mark.parametrize("padding", [0, 3])
@pytest.mark.parametrize("big_endian", [False, True])
def test_every_encoding_round_trips_with_padding_and_byte_order(encoding: str, padding: int, big_endian: bool):
    array = sample(encoding, np.random.default_rng(1))
    decoded = image_to_array(image(array, encoding, padding, big_endian))
    assert decoded.dtype == IMAGE_ENCODINGS[encoding].dtype
    np.testing.assert_array_equal(decoded, array)


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8"])
def test_colour_encodings_give_rgb(encoding: str):
    rgb = np.random.default_rng(2).integers(0, 256, (4, 6, 3), dtype=np.uint8)
    channels = rgb[:, :, ::-1] if encoding.startswith("bgr") else rgb
    if encoding.endswith("a8"):
        channels = np.dstack([channels, np.full(rgb.shape[:2], 255, np.uint8)])
    np.testing.assert_array_equal(rgb_from_image(image(channels, encoding, padding=2)), rgb)


def test_depth_encodings_give_metres_and_zero_for_invalid():
    millimetres = np.array([[0, 1500], [65535, 250]], np.uint16)
    np.testing.assert_allclose(depth_from_image(image(millimetres, "16UC1")), [[0, 1.5], [65.535, 0.25]], rtol=1e-6)
    metres = np.array([[np.nan, 1.25], [np.inf, -1.0]], np.float32)
    np.testing.assert_array_equal(depth_from_image(image(metres, "32FC1", big_endian=True)), [[0, 1.25], [0, 0]])


def test_signed_instance_ids_below_one_mean_none():
    ids = np.array([[-3, 0], [4, 70000]], np.int32)
    np.testing.assert_array_equal(instances_from_image(image(ids, "32SC1")), [[0, 0], [4, 70000]])


@pytest.mark.parametrize(
    ("maker", "encoding", "message"),
    [
        (rgb_from_image, "16UC1", "colour image has encoding"),
        (depth_from_image, "rgb8", "depth image has encoding"),
        (instances_from_image, "32FC1", "instance image has encoding"),
    ],
)
def test_wrong_encoding_for_a_role_is_named(maker, encoding: str, message: str):
    array = sample(encoding, np.random.default_rng(3))
    with pytest.raises(ConversionError, match=message):
        maker(image(array, encoding))


def test_unknown_encoding_and_short_data_are_rejected():
    msg = image(np.zeros((3, 3), np.uint8), "mono8")
    msg.encoding = "yuv422"
    with pytest.raises(ConversionError, match="unsupported image encoding 'yuv422'"):
        image_to_array(msg)
    msg = image(np.zeros((3, 3), np.uint16), "16UC1")
    msg.data = msg.data[:-4]
    with pytest.raises(ConversionError, match="image data has"):
        image_to_array(msg)


def pose_message(T: np.ndarray, quaternion: tuple[float, float, float, float] | None = None) -> object:
    (x, y, z), q = matrix_to_pose_fields(T)
    qx, qy, qz, qw = quaternion or q
    return TYPES["geometry_msgs/msg/Pose"](
        position=TYPES["geometry_msgs/msg/Point"](x=x, y=y, z=z),
        orientation=TYPES["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
    )


def test_pose_round_trips_and_bad_quaternions_are_rejected():
    rng = np.random.default_rng(4)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        T = np.eye(4)
        T[:3, :3] = quaternion_to_rotation(*q)
        T[:3, 3] = rng.normal(size=3)
        np.testing.assert_allclose(pose_to_matrix(pose_message(T)), T, atol=1e-9)
    with pytest.raises(ConversionError, match="not unit length"):
        pose_to_matrix(pose_message(np.eye(4), (0.0, 0.0, 0.0, 2.0)))
    with pytest.raises(ConversionError, match="NaN"):
        pose_to_matrix(pose_message(np.eye(4), (0.0, 0.0, float("nan"), 1.0)))


def camera_info(k: list[float], width: int = 7, height: int = 5) -> object:
    roi = TYPES["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return TYPES["sensor_msgs/msg/CameraInfo"](
        header=header(), height=height, width=width, distortion_model="plumb_bob", d=np.zeros(5),
        k=np.asarray(k, np.float64), r=np.eye(3).ravel(), p=np.zeros(12), binning_x=0, binning_y=0, roi=roi,
    )


def test_all_zero_intrinsics_are_rejected():
    with pytest.raises(ConversionError, match="K is zero"):
        intrinsics_from_camera_info(camera_info([0.0] * 9))
    np.testing.assert_array_equal(intrinsics_from_camera_info(camera_info([5, 0, 3, 0, 6, 2, 0, 0, 1]))[1], [0, 6, 2])


def test_frame_from_messages_checks_sizes():
    rgb = np.zeros((5, 7, 3), np.uint8)
    info = camera_info([5, 0, 3, 0, 6, 2, 0, 0, 1])
    frame = frame_from_messages(image(rgb, "rgb8"), image(np.ones((5, 7), np.uint16), "16UC1"),
                                image(np.ones((5, 7), np.uint16), "16UC1"), info, np.eye(4))
    assert frame.stamp_ns == 5_000_000_007 and frame.depth_m.shape == (5, 7)
    with pytest.raises(ConversionError, match="image sizes differ"):
        frame_from_messages(image(rgb, "rgb8"), image(np.ones((4, 7), np.uint16), "16UC1"),
                            image(np.ones((5, 7), np.uint16), "16UC1"), info, np.eye(4))


def test_point_cloud_round_trip_with_row_padding_and_big_endian():
    rng = np.random.default_rng(5)
    xyz = rng.normal(size=(12, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, (12, 3), dtype=np.uint8)
    ids = rng.integers(0, 2**32 - 1, 12, dtype=np.uint32)
    data = pack_cloud(xyz, rgb, ids)
    PointField = TYPES["sensor_msgs/msg/PointField"]
    fields = [PointField(name=n, offset=o, datatype=d, count=c) for n, o, d, c in CLOUD_FIELDS]

    def cloud(payload: np.ndarray, height: int, row_step: int, big_endian: bool) -> object:
        return TYPES["sensor_msgs/msg/PointCloud2"](
            header=header(), height=height, width=12 // height, fields=fields, is_bigendian=big_endian,
            point_step=CLOUD_POINT_STEP, row_step=row_step, data=payload, is_dense=True)

    swapped = data.reshape(12, 5, 4)[:, :, ::-1].reshape(3, 4 * CLOUD_POINT_STEP)
    padded = np.hstack([swapped, np.zeros((3, 8), np.uint8)]).reshape(-1)
    for message in (cloud(data, 1, 12 * CLOUD_POINT_STEP, False), cloud(padded, 3, 4 * CLOUD_POINT_STEP + 8, True)):
        got_xyz, got_rgb, got_ids = unpack_cloud(message)
        np.testing.assert_array_equal(got_xyz, xyz)
        np.testing.assert_array_equal(got_rgb, rgb)
        np.testing.assert_array_equal(got_ids, ids)
