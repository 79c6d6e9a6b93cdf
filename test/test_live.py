"""The live nodes' pure helpers and rclpy message builders: throttling, frame checks, cloud layouts, markers,
and the parameter file that lists every node parameter."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest
import yaml
from conftest import plane_frame
from visualization_msgs.msg import Marker

from byenc_ros.conversions import (
    depth_from_image,
    image_message_fields,
    instances_from_image,
    pose_to_matrix,
    rgb_from_image,
    stamp_to_ns,
)
from byenc_ros.frame_assembly import frame_from_messages
from byenc_ros.live import (
    FrameCounts,
    FrameLedger,
    LatestOnlyWorker,
    WarningThrottle,
    frame_period,
    frame_problems,
    problem_kind,
)
from byenc_ros.mapping import InstanceMap, MapConfig
from byenc_ros.nodes import association_node, encoder_node, mapper_node
from byenc_ros.resources import resource_path
from byenc_ros.ros_messages import association_markers, cloud_message, frame_messages, message_class, ros_message
from byenc_ros.wire import (
    clouds_from_instances,
    frame_counts_payload,
    instances_cloud,
    observation_cloud,
    observations_from_cloud,
    parse_frame_counts,
    unpack_cloud,
)


def test_throttle_holds_back_repeats_of_a_kind_and_counts_them():
    throttle = WarningThrottle(period_s=5.0)
    assert throttle.admit("frame 100: pose quaternion is not unit length (norm 2.0000)", 0.0) == 0
    assert throttle.admit("frame 200: pose quaternion is not unit length (norm 1.5000)", 1.0) is None
    assert throttle.admit("frame 300: image sizes differ: colour 64x48, depth 32x24", 1.5) == 0
    assert throttle.admit("frame 400: pose quaternion is not unit length (norm 3.0000)", 2.0) is None
    assert throttle.admit("frame 500: pose quaternion is not unit length (norm 2.0000)", 5.5) == 2
    assert problem_kind("frame 12: norm 1.25e-3 at -4") == "frame #: norm # at #"


@pytest.mark.parametrize("lost", [{5, 6, 7, 20, 33},
                                  # most lost, and a quarter of the steps not single ones (the case of a 100x replay)
                                  set(range(50)) - {0, 1, 4, 5, 9, 12, 16, 17, 21, 25, 30, 34, 39, 43, 49},
                                  # no two consecutive frames arrived (steps of 2, 3 and 5 periods)
                                  set(range(50)) - {0, 2, 5, 7, 10, 13, 15, 20, 23, 25, 28, 33, 35, 38, 43, 46, 49}],
                         ids=["a few lost", "most lost", "no two consecutive"])
def test_the_frame_ledger_counts_frames_seen_once_and_the_gaps_where_nothing_arrived(lost: set[int]):
    ledger = FrameLedger(slop_ns=20_000_000)
    period = 100_000_000
    rng = np.random.default_rng(4)
    for frame in range(50):  # nothing of the lost frames arrived
        if frame in lost:
            continue
        for _ in range(5):  # five topics, stamps jittered within the slop
            ledger.see(1_000_000_000 + frame * period + int(rng.integers(-5_000_000, 5_000_000)))
        ledger.mapped += frame % 10 != 0  # some frames were seen but not mapped
    counts = ledger.counts()
    seen = 50 - len(lost)
    mapped = sum(frame % 10 != 0 for frame in range(50) if frame not in lost)
    assert counts == FrameCounts(seen=seen, mapped=mapped, missing=len(lost)) and counts.expected == 50
    assert parse_frame_counts(json.dumps(frame_counts_payload(counts, 1_000_000_000))) == counts


def test_the_frame_period_is_found_from_steps_of_several_periods_and_long_gaps():
    period = 33_333_333  # 30 Hz, stamps jittered by up to 2 ms
    jitter = np.random.default_rng(5).integers(-2_000_000, 2_000_000, 6)
    steps = np.array([2, 3, 2, 5, 37, 121]) * period + jitter
    assert frame_period(steps) == pytest.approx(period, rel=0.002)
    assert frame_period(np.array([4, 6, 8]) * period) == pytest.approx(2 * period)  # only even steps: twice it
    irregular = np.array([1.0, 1.1, 1.37, 1.81, 2.55]) * period  # no common period: the single steps' median
    assert frame_period(irregular) == pytest.approx(1.1 * period)
    late = np.array([*[1.0] * 30, 7.4]) * period  # one frame stamped late after a gap: a step off the grid
    assert frame_period(late) == pytest.approx(period)  # fits half the period too, but not at the cost of a divisor


def test_frame_problems_name_empty_masks_and_unusable_depth():
    frame = plane_frame(0)
    assert frame_problems(frame) == []
    frame.depth_m[frame.instances > 0] = np.nan
    assert "depth is invalid (NaN, inf or 0)" in frame_problems(frame)[0]
    frame.instances[:] = 0
    assert "instance mask is empty" in frame_problems(frame)[0]


def test_observation_cloud_round_trip_gives_the_observations_back():
    frame = plane_frame(3)
    observations = InstanceMap(MapConfig(keep_observations=False)).integrate(frame)
    message = cloud_message(*observation_cloud(observations, frame.T_world_cam), frame.stamp_ns, "camera")
    assert message.header.frame_id == "camera" and stamp_to_ns(message.header.stamp) == frame.stamp_ns
    assert {f.name for f in message.fields} == {"x", "y", "z", "rgb", "instance_id"}
    xyz, rgb, ids = unpack_cloud(message)
    # camera-frame points: the wall is 2 m in front of the camera
    np.testing.assert_allclose(xyz[:, 2], 2.0, atol=1e-5)
    new_ids, points = observations_from_cloud(xyz, rgb, ids)
    assert new_ids == [o.instance_id for o in observations] == [7, 300]
    for observation, received in zip(observations, points, strict=True):
        assert received.dtype == np.float32
        np.testing.assert_allclose(received[:, :3], observation.points[:, :3], atol=2e-6)
        np.testing.assert_array_equal(received[:, 3:], observation.points[:, 3:])
    assert observations_from_cloud(*unpack_cloud(cloud_message(*observation_cloud([], np.eye(4)), 0, "c"))) == ([], [])


def test_instance_map_cloud_round_trip():
    instance_map = InstanceMap(MapConfig(keep_observations=False))
    for index in range(3):
        instance_map.integrate(plane_frame(index))
    clouds = instance_map.instance_clouds()
    received = clouds_from_instances(*unpack_cloud(cloud_message(*instances_cloud(clouds), 0, "map")))
    assert sorted(received) == sorted(clouds) == [7, 300]
    for instance_id, cloud in clouds.items():
        np.testing.assert_array_equal(received[instance_id][:, :3], cloud[:, :3])
        np.testing.assert_allclose(received[instance_id][:, 3:], cloud[:, 3:], atol=0.5 / 255 + 1e-7)


def test_frame_messages_convert_back_to_the_frame():
    frame = plane_frame(2)
    messages = frame_messages(frame, "camera", "map")
    converted = frame_from_messages(messages["color"], messages["depth"], messages["instances"],
                                    messages["camera_info"], pose_to_matrix(messages["pose"].pose))
    np.testing.assert_array_equal(converted.rgb, frame.rgb)
    np.testing.assert_allclose(converted.depth_m, frame.depth_m, atol=5e-4)
    np.testing.assert_array_equal(converted.instances, frame.instances)
    np.testing.assert_allclose(converted.T_world_cam, frame.T_world_cam, atol=1e-9)
    np.testing.assert_array_equal(converted.K, frame.K)
    assert messages["pose"].header.frame_id == "map" and messages["color"].header.frame_id == "camera"


@pytest.mark.parametrize("encoding, pixels", [
    ("bgr8", np.arange(24, dtype=np.uint8).reshape(2, 4, 3)),
    ("32FC1", np.array([[1.5, np.nan], [0.0, 2.0]], np.float32)),
    ("32SC1", np.array([[5, -1], [0, 70000]], np.int32)),
])
def test_image_message_round_trips_each_kind(encoding: str, pixels: np.ndarray):
    message = ros_message(image_message_fields(pixels, encoding, 7, "camera"))
    if encoding == "bgr8":
        np.testing.assert_array_equal(rgb_from_image(message), pixels[:, :, ::-1])
    elif encoding == "32FC1":
        np.testing.assert_array_equal(depth_from_image(message), np.nan_to_num(pixels, nan=0.0))
    else:
        np.testing.assert_array_equal(instances_from_image(message), np.maximum(pixels, 0))


def test_markers_label_each_new_object_and_link_it_to_its_reference():
    payload = {"stamp": {"sec": 3, "nanosec": 5}, "objects": [
        {"new_id": 4, "reference_id": 9, "score": 0.75},
        {"new_id": 5, "reference_id": None, "score": 0.0},
        {"new_id": 6, "reference_id": 9, "score": 0.5},  # no centroid yet: nothing to draw
    ]}
    markers = association_markers(payload, {4: np.array([1.0, 2.0, 0.5]), 5: np.zeros(3)},
                                  {9: np.array([-1.0, 0.0, 0.3])}, {}, "map").markers
    assert markers[0].action == Marker.DELETEALL
    labels = {m.id: m for m in markers if m.ns == "labels"}
    links = {m.id: m for m in markers if m.ns == "links"}
    assert sorted(labels) == [4, 5] and sorted(links) == [4]
    assert labels[4].text.startswith("4 -> 9") and labels[5].text.startswith("5 -> ?")
    assert [(p.x, p.y, p.z) for p in links[4].points] == [(1.0, 2.0, 0.5), (-1.0, 0.0, 0.3)]
    assert all(m.header.frame_id == "map" for m in markers)


def test_final_markers_show_moves_as_arrows_added_in_colour_and_removed_as_ghost_boxes():
    payload = {"stamp": {"sec": 3, "nanosec": 5}, "removed_reference_ids": [8], "objects": [
        {"new_id": 4, "reference_id": 9, "score": 0.75, "status": "moved"},
        {"new_id": 5, "reference_id": None, "score": 0.0, "status": "added"},
        {"new_id": 6, "reference_id": 7, "score": 0.9, "status": "unchanged"},
    ]}
    ghost = np.array([[0.0, 0.0, 0.0, 0.5, 0.5, 0.5], [0.2, 0.1, 0.3, 0.5, 0.5, 0.5]])
    markers = association_markers(payload, {4: np.array([1.0, 2.0, 0.5]), 5: np.zeros(3), 6: np.ones(3)},
                                  {9: np.array([-1.0, 0.0, 0.3]), 7: np.ones(3), 8: np.zeros(3)}, {8: ghost},
                                  "map").markers
    by_ns = {}
    for m in markers[1:]:
        by_ns.setdefault(m.ns, {})[m.id] = m
    assert sorted(by_ns) == ["labels", "moves", "removed"] and sorted(by_ns["moves"]) == [4]
    arrow = by_ns["moves"][4]
    assert arrow.type == Marker.ARROW and [(p.x, p.y, p.z) for p in arrow.points] == [(-1.0, 0.0, 0.3), (1.0, 2.0, 0.5)]
    labels = by_ns["labels"]
    assert labels[5].text.startswith("5 -> new") and labels[5].color != labels[4].color != labels[6].color
    box = by_ns["removed"][8]
    assert box.type == Marker.CUBE and box.color.a < 1.0
    assert (box.pose.position.x, box.pose.position.y, box.pose.position.z) == pytest.approx((0.1, 0.05, 0.15))
    assert (box.scale.x, box.scale.y, box.scale.z) == pytest.approx((0.2, 0.1, 0.3))


def test_message_class_resolves_bag_type_names():
    assert message_class("sensor_msgs/msg/Image").__name__ == "Image"
    assert message_class("geometry_msgs/msg/PoseStamped").__name__ == "PoseStamped"


def test_params_file_lists_every_node_parameter_with_its_default():
    config = yaml.safe_load(resource_path("config", "byenc.yaml").read_text())
    for name, table in (("mapper", mapper_node.PARAMETERS), ("encoder", encoder_node.PARAMETERS),
                        ("association", association_node.PARAMETERS)):
        values = config[f"/**/{name}"]["ros__parameters"]
        assert set(values) == set(table), name
        for parameter, spec in table.items():
            assert values[parameter] == spec.default and type(values[parameter]) is type(spec.default), parameter
            assert spec.description
            assert spec.checked(values[parameter]) == spec.default  # within its range / choices


def test_the_latest_only_worker_runs_the_newest_waiting_item_and_survives_an_error():
    release, started = threading.Event(), threading.Event()
    done: list[int] = []
    errors: list[Exception] = []

    def work(item: int) -> None:
        if item == 1:
            started.set()
            release.wait(5.0)  # item 1 runs while 2, 3 and 4 are submitted
        if item == 4:
            raise RuntimeError("bad map")
        done.append(item)

    worker: LatestOnlyWorker[int] = LatestOnlyWorker(work, errors.append, "test")
    try:
        worker.submit(1)
        assert started.wait(5.0)
        for item in (2, 3):
            worker.submit(item)
        assert not worker.wait_idle(0.05)  # 1 still runs
        release.set()
        assert worker.wait_idle(5.0)
        assert done == [1, 3]  # 2 was replaced by 3 while it waited
        worker.submit(4)
        assert worker.wait_idle(5.0)
        worker.submit(5)
        assert worker.wait_idle(5.0)
        assert done == [1, 3, 5] and [str(e) for e in errors] == ["bad map"]
    finally:
        worker.close()
    worker.submit(6)  # after close: never runs
    assert not worker.wait_idle(0.2) and done == [1, 3, 5]

