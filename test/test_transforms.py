"""The pure-numpy TF buffer on real rosbags TFMessage / TransformStamped / Odometry messages."""

from __future__ import annotations

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from byenc_ros.conversions import ConversionError, ns_to_stamp
from byenc_ros.transforms import (
    STATIC_LATEST_NS,
    ChainError,
    ExtrapolationError,
    TransformBuffer,
    TransformError,
    odometry_to_matrix,
    slerp,
    transform_to_matrix,
)

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
T = TYPESTORE.types
S = 1_000_000_000
T0 = 10 * S
STEP = S // 10  # 10 Hz
OPTICAL_R = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # camera_link <- optical
OPTICAL_Q = (-0.5, 0.5, -0.5, 0.5)


def axis_angle(axis: tuple[float, float, float], angle: float) -> np.ndarray:
    """Rodrigues rotation matrix (independent of the quaternion code under test)."""
    k = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * K @ K


def axis_quaternion(axis: tuple[float, float, float], angle: float) -> tuple[float, float, float, float]:
    k = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis) * np.sin(angle / 2)
    return float(k[0]), float(k[1]), float(k[2]), float(np.cos(angle / 2))


def rigid(R: np.ndarray, translation: tuple[float, float, float]) -> np.ndarray:
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, translation
    return M


def yaw_of(M: np.ndarray) -> float:
    return float(np.arctan2(M[1, 0], M[0, 0]))


def stamped(parent: str, child: str, stamp_ns: int, translation: tuple[float, float, float],
            quaternion: tuple[float, float, float, float]) -> object:
    sec, nanosec = ns_to_stamp(stamp_ns)
    x, y, z = translation
    qx, qy, qz, qw = quaternion
    return T["geometry_msgs/msg/TransformStamped"](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec),
                                        frame_id=parent),
        child_frame_id=child,
        transform=T["geometry_msgs/msg/Transform"](translation=T["geometry_msgs/msg/Vector3"](x=x, y=y, z=z),
                                                   rotation=T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw)))


def tf_message(*transforms: object) -> object:
    return T["tf2_msgs/msg/TFMessage"](transforms=list(transforms))


def odom_state(k: int) -> tuple[float, tuple[float, float, float]]:
    """Robot in odom at sample k: yaw 0.1 k rad, position (0.2 k, 0.05 k, 0)."""
    return 0.1 * k, (0.2 * k, 0.05 * k, 0.0)


def drift_state(k: int) -> tuple[float, tuple[float, float, float]]:
    """odom in map at sample k: yaw 0.002 k rad, position (0.01 k, -0.003 k, 0)."""
    return 0.002 * k, (0.01 * k, -0.003 * k, 0.0)


BASE_CAMERA = rigid(axis_angle((0, 1, 0), 0.2), (0.1, 0.0, 0.3))


def robot_buffer(samples: int = 24, order: list[int] | None = None) -> TransformBuffer:
    """map -> odom -> base_link dynamic at 10 Hz from 10 s, then camera_link and its optical frame static."""
    buffer = TransformBuffer()
    for k in order if order is not None else range(samples):
        yaw_d, t_d = drift_state(k)
        yaw_o, t_o = odom_state(k)
        buffer.add_message(tf_message(stamped("map", "odom", T0 + k * STEP, t_d, axis_quaternion((0, 0, 1), yaw_d)),
                                      stamped("odom", "base_link", T0 + k * STEP, t_o,
                                              axis_quaternion((0, 0, 1), yaw_o))), static=False)
    assert buffer.add_message(tf_message(
        stamped("base_link", "camera_link", 0, (0.1, 0.0, 0.3), axis_quaternion((0, 1, 0), 0.2)),
        stamped("camera_link", "camera_color_optical_frame", 0, (0.0, 0.0, 0.0), OPTICAL_Q)), static=True) == 2
    return buffer


def expected_map_optical(yaw_d: float, t_d: tuple, yaw_o: float, t_o: tuple) -> np.ndarray:
    return (rigid(axis_angle((0, 0, 1), yaw_d), t_d) @ rigid(axis_angle((0, 0, 1), yaw_o), t_o) @ BASE_CAMERA
            @ rigid(OPTICAL_R, (0.0, 0.0, 0.0)))


def test_chain_composes_static_and_dynamic_edges_to_the_known_product() -> None:
    buffer = robot_buffer()
    assert buffer.frames() == ["base_link", "camera_color_optical_frame", "camera_link", "map", "odom"]
    got = buffer.lookup("map", "camera_color_optical_frame", T0 + 3 * STEP)
    np.testing.assert_allclose(got, expected_map_optical(*drift_state(3), *odom_state(3)), atol=1e-12)
    # the optical z axis (viewing direction) is camera_link's x axis; its origin sits 0.1 m ahead, 0.3 m up
    optical = buffer.lookup("base_link", "camera_color_optical_frame", T0)
    np.testing.assert_allclose(optical @ [0, 0, 0, 1], [0.1, 0.0, 0.3, 1.0], atol=1e-12)
    np.testing.assert_allclose(optical[:3, :3] @ [0, 0, 1], BASE_CAMERA[:3, :3] @ [1, 0, 0], atol=1e-12)


def test_chain_between_samples_uses_each_edge_interpolated() -> None:
    buffer = robot_buffer()
    stamp = T0 + 7 * STEP + STEP // 2
    (yd0, td0), (yd1, td1) = drift_state(7), drift_state(8)
    (yo0, to0), (yo1, to1) = odom_state(7), odom_state(8)
    mid = expected_map_optical((yd0 + yd1) / 2, tuple(np.add(td0, td1) / 2), (yo0 + yo1) / 2,
                               tuple(np.add(to0, to1) / 2))
    np.testing.assert_allclose(buffer.lookup("map", "camera_color_optical_frame", stamp), mid, atol=1e-12)


@pytest.mark.parametrize("negate_second", [False, True])
def test_interpolation_of_a_turning_robot_follows_the_constant_yaw_rate(negate_second: bool) -> None:
    """Yaw 0.3 -> 2.7 rad (137 deg) over 1 s at 1.5 m/s: mid-time pose is the mean, a quarter is a quarter."""
    yaw0, yaw1 = 0.3, 2.7
    p0, p1 = (1.0, 2.0, 0.5), (1.0 + 1.5 * np.cos(1.5), 2.0 + 1.5 * np.sin(1.5), 0.5)
    q1 = axis_quaternion((0, 0, 1), yaw1)
    if negate_second:
        q1 = tuple(-c for c in q1)
    buffer = TransformBuffer()
    buffer.add_message(tf_message(stamped("odom", "base_link", 5 * S, p0, axis_quaternion((0, 0, 1), yaw0))), False)
    buffer.add_message(tf_message(stamped("odom", "base_link", 6 * S, p1, q1)), False)
    for fraction in (0.5, 0.25, 0.9):
        got = buffer.lookup("odom", "base_link", 5 * S + int(fraction * S))
        np.testing.assert_allclose(got[:3, 3], (1 - fraction) * np.array(p0) + fraction * np.array(p1), atol=1e-12)
        assert yaw_of(got) == pytest.approx(yaw0 + fraction * (yaw1 - yaw0), abs=1e-9)
        np.testing.assert_allclose(got[:3, :3], axis_angle((0, 0, 1), yaw0 + fraction * (yaw1 - yaw0)), atol=1e-9)
    np.testing.assert_allclose(buffer.lookup("odom", "base_link", 6 * S)[:3, :3], axis_angle((0, 0, 1), yaw1),
                               atol=1e-12)


def test_slerp_keeps_the_axis_takes_the_short_arc_and_hits_the_ends() -> None:
    axis = (1.0, -2.0, 0.5)
    q0, q1 = np.array(axis_quaternion(axis, 0.2)), np.array(axis_quaternion(axis, 2.2))
    for fraction in (0.0, 0.3, 0.5, 1.0):
        expected = axis_quaternion(axis, 0.2 + 2.0 * fraction)
        np.testing.assert_allclose(slerp(q0, q1, fraction), expected, atol=1e-12)
        np.testing.assert_allclose(slerp(q0, -q1, fraction), expected, atol=1e-12)
    # 170 deg and -170 deg: the short way passes through 180 deg, not through 0
    mid = slerp(np.array(axis_quaternion((0, 0, 1), np.radians(170))),
                np.array(axis_quaternion((0, 0, 1), np.radians(-170))), 0.5)
    assert abs(mid[2]) == pytest.approx(1.0, abs=1e-12)
    # nearly equal quaternions (the linear branch) still give unit, in-between results
    near = slerp(q0, np.array(axis_quaternion(axis, 0.2 + 1e-4)), 0.5)
    np.testing.assert_allclose(near, axis_quaternion(axis, 0.2 + 5e-5), atol=1e-9)


def test_lookup_in_the_inverse_direction_is_the_inverse() -> None:
    buffer = robot_buffer()
    stamp = T0 + 12 * STEP + 37_000_000
    forward = buffer.lookup("map", "camera_color_optical_frame", stamp)
    backward = buffer.lookup("camera_color_optical_frame", "map", stamp)
    np.testing.assert_allclose(backward, np.linalg.inv(forward), atol=1e-12)
    assert not np.allclose(forward, np.eye(4))
    np.testing.assert_array_equal(buffer.lookup("odom", "odom", stamp), np.eye(4))


def test_path_up_then_down_between_sibling_frames() -> None:
    buffer = robot_buffer()
    imu = rigid(axis_angle((1, 0, 0), 0.4), (-0.2, 0.05, 0.1))
    buffer.add("base_link", "imu_link", 0, imu, static=True)
    got = buffer.lookup("imu_link", "camera_color_optical_frame", T0)
    np.testing.assert_allclose(got, np.linalg.inv(imu) @ BASE_CAMERA @ rigid(OPTICAL_R, (0, 0, 0)), atol=1e-12)
    # two dynamic siblings under odom, between samples
    buffer.add("odom", "visitor", T0, rigid(np.eye(3), (5.0, 0.0, 0.0)))
    buffer.add("odom", "visitor", T0 + STEP, rigid(np.eye(3), (5.0, 1.0, 0.0)))
    stamp = T0 + STEP // 2
    yaw, position = 0.05, (0.1, 0.025, 0.0)
    expected = np.linalg.inv(rigid(axis_angle((0, 0, 1), yaw), position)) @ rigid(np.eye(3), (5.0, 0.5, 0.0))
    np.testing.assert_allclose(buffer.lookup("base_link", "visitor", stamp), expected, atol=1e-12)


def test_unknown_frame_is_a_chain_error_naming_it() -> None:
    buffer = robot_buffer()
    with pytest.raises(ChainError) as error:
        buffer.lookup("map", "lidar", T0)
    assert "'lidar'" in str(error.value) and "known frames: [base_link, camera_color_optical_frame" in str(error.value)
    assert not isinstance(error.value, ExtrapolationError)
    assert buffer.latest_ns("map", "lidar") is None


def test_separate_trees_are_a_chain_error_listing_both_trees() -> None:
    buffer = TransformBuffer()
    for k in range(3):
        buffer.add_message(tf_message(stamped("map", "odom", T0 + k * STEP, (0, 0, 0), (0, 0, 0, 1)),
                                      stamped("odom", "base_link", T0 + k * STEP, (k, 0, 0), (0, 0, 0, 1))), False)
    buffer.add_message(tf_message(stamped("camera_link", "camera_color_optical_frame", 0, (0, 0, 0), OPTICAL_Q)),
                       static=True)
    with pytest.raises(ChainError) as error:
        buffer.lookup("map", "camera_color_optical_frame", T0)
    assert str(error.value) == (
        "no transform from 'map' to 'camera_color_optical_frame': the frames form separate trees "
        "(map: [map, odom, base_link]; camera_color_optical_frame: [camera_link, camera_color_optical_frame])")
    assert isinstance(error.value, TransformError) and isinstance(error.value, ConversionError)
    assert buffer.latest_ns("map", "camera_color_optical_frame") is None


def test_stamps_outside_the_samples_raise_extrapolation_errors_with_the_range() -> None:
    buffer = robot_buffer()  # samples 10.0 .. 12.3 s
    with pytest.raises(ExtrapolationError) as error:
        buffer.lookup("odom", "base_link", 12_350_000_000)
    assert str(error.value) == (
        "'odom' -> 'base_link' at 12.350 s is outside the buffered time range [10.000, 12.300] s of "
        "'odom' -> 'base_link' (extrapolation into the future by 0.050 s)")
    assert (error.value.stamp_ns, error.value.earliest_ns, error.value.latest_ns) == (
        12_350_000_000, 10 * S, 12_300_000_000)
    assert error.value.stamp_ns > error.value.latest_ns
    with pytest.raises(ExtrapolationError) as error:
        buffer.lookup("camera_color_optical_frame", "map", 9_900_000_000)
    assert "'camera_color_optical_frame' -> 'map' at 9.900 s" in str(error.value)
    assert "[10.000, 12.300] s" in str(error.value) and "into the past by 0.100 s" in str(error.value)
    assert error.value.stamp_ns < error.value.earliest_ns == 10 * S
    # the first and last samples themselves are inside
    buffer.lookup("map", "camera_color_optical_frame", 10 * S)
    buffer.lookup("map", "camera_color_optical_frame", 12_300_000_000)


def test_a_single_dynamic_sample_holds_only_at_its_stamp() -> None:
    buffer = TransformBuffer()
    pose = rigid(axis_angle((0, 0, 1), 1.0), (1.0, 2.0, 3.0))
    buffer.add("odom", "base_link", 5 * S, pose)
    np.testing.assert_array_equal(buffer.lookup("odom", "base_link", 5 * S), pose)
    with pytest.raises(ExtrapolationError) as error:
        buffer.lookup("odom", "base_link", 5 * S + 1)
    assert "at 5.000000001 s" in str(error.value) and "[5.000000000, 5.000000000] s" in str(error.value)
    assert "future by 0.000000001 s" in str(error.value)


def test_cache_time_drops_samples_older_than_the_newest_minus_the_window() -> None:
    buffer = TransformBuffer(cache_time_s=1.0)
    for k in range(31):  # 0.0 .. 3.0 s
        buffer.add("odom", "base_link", k * STEP, rigid(np.eye(3), (k, 0.0, 0.0)))
    buffer.add("odom", "base_link", 5 * STEP, rigid(np.eye(3), (99.0, 0.0, 0.0)))  # late and too old: dropped
    with pytest.raises(ExtrapolationError) as error:
        buffer.lookup("odom", "base_link", 19 * STEP)
    assert (error.value.earliest_ns, error.value.latest_ns) == (2 * S, 3 * S)
    assert buffer.lookup("odom", "base_link", 2 * S)[0, 3] == pytest.approx(20.0)
    with pytest.raises(ValueError):
        TransformBuffer(cache_time_s=0.0)


def test_latest_ns_is_the_oldest_newest_stamp_of_the_dynamic_edges() -> None:
    buffer = robot_buffer(samples=24)  # map -> odom and odom -> base_link to 12.3 s
    buffer.add("map", "odom", 12_500_000_000, rigid(np.eye(3), (0.0, 0.0, 0.0)))
    buffer.add("odom", "base_link", 12_400_000_000, rigid(np.eye(3), (0.0, 0.0, 0.0)))
    assert buffer.latest_ns("map", "camera_color_optical_frame") == 12_400_000_000
    assert buffer.latest_ns("map", "odom") == 12_500_000_000
    assert buffer.latest_ns("base_link", "camera_color_optical_frame") == STATIC_LATEST_NS
    assert buffer.latest_ns("odom", "odom") == STATIC_LATEST_NS
    latest = buffer.latest_ns("camera_color_optical_frame", "map")
    buffer.lookup("camera_color_optical_frame", "map", latest)
    with pytest.raises(ExtrapolationError) as error:
        buffer.lookup("camera_color_optical_frame", "map", latest + 1)
    assert error.value.stamp_ns > error.value.latest_ns == latest


def test_out_of_order_adds_give_the_same_lookups_as_in_order() -> None:
    order = list(np.random.default_rng(3).permutation(24))
    shuffled, ordered = robot_buffer(order=[int(k) for k in order]), robot_buffer()
    for stamp in (T0, T0 + 5 * STEP, T0 + 5 * STEP + 12_345_678, T0 + 23 * STEP):
        np.testing.assert_array_equal(shuffled.lookup("map", "camera_color_optical_frame", stamp),
                                      ordered.lookup("map", "camera_color_optical_frame", stamp))


def test_a_sample_at_a_held_stamp_replaces_it() -> None:
    buffer = TransformBuffer()
    buffer.add("odom", "base_link", S, rigid(np.eye(3), (1.0, 0.0, 0.0)))
    buffer.add("odom", "base_link", 2 * S, rigid(np.eye(3), (2.0, 0.0, 0.0)))
    buffer.add("odom", "base_link", S, rigid(np.eye(3), (4.0, 0.0, 0.0)))
    assert buffer.lookup("odom", "base_link", S)[0, 3] == 4.0
    assert buffer.lookup("odom", "base_link", S + S // 2)[0, 3] == pytest.approx(3.0)


def test_leading_slashes_in_frame_ids_are_dropped() -> None:
    buffer = TransformBuffer()
    buffer.add_message(tf_message(stamped("/map", "/odom", S, (1.0, 0.0, 0.0), (0, 0, 0, 1))), static=False)
    buffer.add("odom", "/base_link", 0, rigid(np.eye(3), (0.0, 2.0, 0.0)), static=True)
    assert buffer.frames() == ["base_link", "map", "odom"]
    np.testing.assert_allclose(buffer.lookup("map", "/base_link", S)[:3, 3], [1.0, 2.0, 0.0])
    np.testing.assert_allclose(buffer.lookup("/map", "base_link", S)[:3, 3], [1.0, 2.0, 0.0])
    with pytest.raises(TransformError):
        buffer.add("/", "base_link", 0, np.eye(4))


def test_static_edges_hold_at_every_stamp_and_the_newest_replaces() -> None:
    buffer = TransformBuffer()
    buffer.add("base_link", "camera_link", 5 * S, rigid(np.eye(3), (0.1, 0.0, 0.0)), static=True)
    buffer.add("base_link", "camera_link", 6 * S, rigid(np.eye(3), (0.2, 0.0, 0.0)), static=True)
    for stamp in (0, 5 * S, 10**18):
        assert buffer.lookup("base_link", "camera_link", stamp)[0, 3] == 0.2


def test_reparenting_follows_the_newest_parent_and_loops_are_rejected() -> None:
    buffer = TransformBuffer()
    buffer.add("odom", "base_link", S, rigid(np.eye(3), (1.0, 0.0, 0.0)))
    buffer.add("map", "base_link", S, rigid(np.eye(3), (3.0, 0.0, 0.0)))
    assert buffer.lookup("map", "base_link", S)[0, 3] == 3.0
    with pytest.raises(ChainError):
        buffer.lookup("odom", "base_link", S)  # odom is now a lone frame with no edge
    buffer.add("base_link", "camera_link", 0, np.eye(4), static=True)
    with pytest.raises(TransformError, match=r"loop \(map -> base_link -> camera_link -> map\)"):
        buffer.add("camera_link", "map", S, np.eye(4))
    with pytest.raises(TransformError, match="to itself"):
        buffer.add("map", "map", S, np.eye(4))
    with pytest.raises(TransformError, match="not a rigid motion"):
        buffer.add("map", "scaled", S, np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(TransformError, match="finite 4x4"):
        buffer.add("map", "broken", S, np.full((4, 4), np.nan))


def test_odometry_to_matrix_feeds_the_buffer() -> None:
    yaw, position = 0.7, (3.0, -1.0, 0.2)
    sec, nanosec = ns_to_stamp(12_345_000_000)
    qx, qy, qz, qw = axis_quaternion((0, 0, 1), yaw)
    odometry = T["nav_msgs/msg/Odometry"](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec),
                                        frame_id="/odom"),
        child_frame_id="base_link",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](
            pose=T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=3.0, y=-1.0, z=0.2),
                                             orientation=T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw)),
            covariance=np.zeros(36)),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](linear=T["geometry_msgs/msg/Vector3"](x=0.5, y=0.0, z=0.0),
                                               angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.3)),
            covariance=np.zeros(36)))
    parent, child, stamp_ns, matrix = odometry_to_matrix(odometry)
    assert (parent, child, stamp_ns) == ("odom", "base_link", 12_345_000_000)
    np.testing.assert_allclose(matrix, rigid(axis_angle((0, 0, 1), yaw), position), atol=1e-12)
    buffer = TransformBuffer()
    buffer.add(*odometry_to_matrix(odometry))
    np.testing.assert_allclose(buffer.lookup("odom", "base_link", 12_345_000_000), matrix, atol=1e-15)
    odometry.pose.pose.orientation.w = 3.0
    with pytest.raises(ConversionError, match="not unit length"):
        odometry_to_matrix(odometry)


def test_a_cdr_round_tripped_tf_message_is_added() -> None:
    message = tf_message(stamped("map", "odom", T0, (1.0, 2.0, 0.0), axis_quaternion((0, 0, 1), 0.5)),
                         stamped("odom", "base_link", T0, (0.5, 0.0, 0.0), axis_quaternion((0, 0, 1), -0.2)))
    raw = TYPESTORE.serialize_cdr(message, "tf2_msgs/msg/TFMessage")
    decoded = TYPESTORE.deserialize_cdr(raw, "tf2_msgs/msg/TFMessage")
    buffer = TransformBuffer()
    assert buffer.add_message(decoded, static=False) == 2
    expected = rigid(axis_angle((0, 0, 1), 0.5), (1.0, 2.0, 0.0)) @ rigid(axis_angle((0, 0, 1), -0.2), (0.5, 0, 0))
    np.testing.assert_allclose(buffer.lookup("map", "base_link", T0), expected, atol=1e-12)


def test_malformed_transforms_are_conversion_errors_and_add_nothing() -> None:
    good = stamped("map", "odom", T0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
    bad = stamped("odom", "base_link", T0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.2))
    with pytest.raises(ConversionError, match=r"not unit length \(norm 1.2000\)"):
        transform_to_matrix(bad.transform)
    buffer = TransformBuffer()
    with pytest.raises(ConversionError):
        buffer.add_message(tf_message(good, bad), static=False)
    assert buffer.frames() == []
    with pytest.raises(ConversionError, match="NaN"):
        transform_to_matrix(stamped("a", "b", 0, (np.nan, 0.0, 0.0), (0, 0, 0, 1)).transform)
    np.testing.assert_allclose(transform_to_matrix(stamped("a", "b", 0, (1.0, 2.0, 3.0), OPTICAL_Q).transform),
                               rigid(OPTICAL_R, (1.0, 2.0, 3.0)), atol=1e-12)
