"""Issue 11 §2-§3, real robot inputs on simulated bags: camera poses from /tf + /tf_static and from odometry plus
the camera extrinsic, compressed colour / depth / masks; through build_map, trainer, evaluate and the live mapper,
each giving the map of the same scene recorded with PoseStamped and raw images."""

from __future__ import annotations

import json
import logging
import shutil
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import plane_frame
from ros_helpers import NodeProcess, Probe, environment, installed, ros_environment, stop_all
from rosbags.rosbag2 import StoragePlugin, Writer
from scipy.spatial import cKDTree
from sensor_msgs.msg import PointCloud2

from byenc_ros.bag_io import (
    CAMERA_IN_BASE,
    TYPESTORE,
    BagError,
    TrialFormat,
    TrialReader,
    TrialTopics,
    bag_message,
    bag_topics,
    frame_messages,
    write_trial,
)
from byenc_ros.cli import build_map, evaluate, trainer
from byenc_ros.conversions import stamp_to_ns, tf_message_fields
from byenc_ros.frame_assembly import FrameAssembler, PoseSourceConfig
from byenc_ros.mapping import INSTANCES_NAME, load_instance_clouds
from byenc_ros.nodes.common import latched_qos
from byenc_ros.sim.simulator import TRIALS, simulate
from byenc_ros.wire import clouds_from_instances, unpack_cloud

FRAMES = 120  # a loop of the room at 10 Hz in 12 s: poses interpolated between transforms stay within mm
TINY_TRAINING = {"arch": "pointnet", "encoder": {"point_widths": [32, 64, 128], "global_widths": [64]},
                 "num_points": 64, "batch_size": 16, "max_iterations": 20, "val_every": 10, "progress": False,
                 "device": "cpu", "num_threads": 2}
COMPRESSED = TrialTopics(color="/camera/color/image_raw/compressed", depth="/camera/depth/image_raw/compressedDepth",
                         instances="/camera/instances/image_raw/compressed")
TF_TOPICS = TrialTopics(color=COMPRESSED.color, depth=COMPRESSED.depth)  # the tf recording's masks are raw
FORMATS = {"pose": TrialFormat(), "tf": TrialFormat("tf", colour="jpeg", depth="png"),
           "odometry": TrialFormat("odometry", colour="png", depth="png", masks="png")}
EXTRINSIC = [str(v) for v in CAMERA_IN_BASE]
READ_OPTIONS = {
    "pose": [],
    "tf": ["--pose-source", "tf", "--color-topic", COMPRESSED.color, "--depth-topic", COMPRESSED.depth],
    "odometry": ["--pose-source", "odometry", "--camera-in-base", *EXTRINSIC, "--color-topic", COMPRESSED.color,
                 "--depth-topic", COMPRESSED.depth, "--instances-topic", COMPRESSED.instances],
}


@pytest.fixture(scope="module")
def scenes(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One scene recorded three ways: PoseStamped + raw (simulated), then its frames written again with tf +
    jpeg/png and with odometry + png."""
    root = tmp_path_factory.mktemp("robot_inputs")
    simulate(root / "pose", 11, frames=FRAMES, width=240, height=180, num_objects=10, add=0, remove=0,
             trial_format=FORMATS["pose"])
    for name, trial_format in FORMATS.items():
        if name != "pose":
            for trial in TRIALS:
                write_trial(root / name / trial, TrialReader(root / "pose" / trial), trial_format=trial_format)
            shutil.copy(root / "pose" / "gt.json", root / name / "gt.json")
    return {name: root / name for name in FORMATS}


@pytest.fixture(scope="module")
def maps(scenes: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[int, np.ndarray]]:
    """build_map of each recording's new trial."""
    out = tmp_path_factory.mktemp("maps")
    clouds = {}
    for name, scene in scenes.items():
        assert build_map.main(["--bag", str(scene / "new"), "--out", str(out / name), *READ_OPTIONS[name]]) == 0
        clouds[name] = load_instance_clouds(out / name / INSTANCES_NAME)[0]
    return clouds


def test_the_recordings_hold_what_a_robot_records(scenes: dict[str, Path]):
    tf, odometry = bag_topics(scenes["tf"] / "new"), bag_topics(scenes["odometry"] / "new")
    assert tf["/tf"] == tf["/tf_static"] == "tf2_msgs/msg/TFMessage" and "/camera/pose" not in tf
    assert tf[COMPRESSED.color] == tf[COMPRESSED.depth] == "sensor_msgs/msg/CompressedImage"
    assert odometry["/odom"] == "nav_msgs/msg/Odometry" and "/tf_static" not in odometry
    assert odometry[COMPRESSED.instances] == "sensor_msgs/msg/CompressedImage"


@pytest.mark.parametrize("name", ["tf", "odometry"])
def test_tf_and_odometry_recordings_give_the_map_of_the_pose_recording(maps: dict, name: str):
    reference, other = maps["pose"], maps[name]
    assert sorted(other) == sorted(reference)
    for instance_id, cloud in reference.items():
        # poses interpolated between transforms stamped 23 ms before the images: the same surfaces, within the
        # 1 cm voxel grid (taking the transform before each image instead puts them 1-2 cm off)
        distances = cKDTree(cloud[:, :3]).query(other[instance_id][:, :3])[0]
        assert np.median(distances) < 0.005 and np.quantile(distances, 0.95) < 0.01, instance_id
        shift = np.linalg.norm(other[instance_id][:, :3].mean(axis=0) - cloud[:, :3].mean(axis=0))
        assert shift < 0.005, (instance_id, shift)
    for instance_id, cloud in maps["tf"].items():  # one base path, the extrinsic from /tf_static or the option
        assert np.quantile(cKDTree(cloud[:, :3]).query(maps["odometry"][instance_id][:, :3])[0], 0.99) < 1e-4


def test_a_trainer_and_evaluate_on_tf_and_compressed_bags_match_objects_well_above_chance(
        scenes: dict[str, Path], tmp_path: Path):
    config = tmp_path / "tiny.yaml"
    config.write_text(yaml.safe_dump(TINY_TRAINING))
    model = tmp_path / "model"
    assert trainer.main(["--bag", str(scenes["tf"] / "reference"), "--out", str(model), "--config", str(config),
                         "--no-progress", *READ_OPTIONS["tf"]]) == 0
    report = tmp_path / "report.json"
    assert evaluate.main(["--model", str(model), "--bag", str(scenes["odometry"] / "new"), "--gt",
                          str(scenes["odometry"] / "gt.json"), "--methods", "bye", "--device", "cpu",
                          "--no-progress", "--report", str(report), "--chart", str(tmp_path / "chart.png"),
                          *READ_OPTIONS["odometry"]]) == 0
    scores = json.loads(report.read_text())["PointNet bye"]
    assert scores["total"] >= 5 and scores["correct"] / scores["total"] > 2.0 / scores["total"]  # chance: 1 / n


def test_odometry_without_the_camera_extrinsic_drops_every_frame_with_a_clear_warning(
        scenes: dict[str, Path], caplog: pytest.LogCaptureFixture):
    reader = TrialReader(scenes["odometry"] / "new", COMPRESSED, poses=PoseSourceConfig("odometry"))
    with caplog.at_level(logging.WARNING):
        assert list(reader) == []
    assert reader.stats.skipped["no camera pose"] == FRAMES
    assert "'camera_color_optical_frame'" in caplog.text and "unknown frame" in caplog.text


def test_a_topic_of_the_wrong_type_is_a_bag_error(scenes: dict[str, Path]):
    with pytest.raises(BagError, match="TFMessage, expected sensor_msgs/msg/Image or sensor_msgs/msg/Compressed"):
        list(TrialReader(scenes["tf"] / "new", replace(TF_TOPICS, color="/tf_static")))
    with pytest.raises(BagError, match="one topic for several streams: /camera/color/camera_info"):
        list(TrialReader(scenes["tf"] / "new", replace(TF_TOPICS, color="/camera/color/camera_info")))
    with pytest.raises(BagError, match=r"no /camera/color/image_raw \(color\), /camera/depth/image_raw \(depth\) in"):
        list(TrialReader(scenes["tf"] / "new", poses=PoseSourceConfig("tf")))
    with pytest.raises(BagError, match="/camera/depth/image_raw/compressedDepth .*expected tf2_msgs/msg/TFMessage"):
        list(TrialReader(scenes["tf"] / "new", replace(TF_TOPICS, depth="/camera/depth/image_raw",
                                                       tf=COMPRESSED.depth), poses=PoseSourceConfig("tf")))


def test_a_corrupt_jpeg_is_one_warning_and_a_skipped_frame(tmp_path: Path, caplog: pytest.LogCaptureFixture):
    frames = [plane_frame(i) for i in range(4)]
    trial_format = TrialFormat(colour="jpeg")
    types = trial_format.types()
    with Writer(tmp_path / "bag", version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        topics = trial_format.topics(TrialTopics()).by_key(types)
        connections = {key: writer.add_connection(topic, types[key], typestore=TYPESTORE)
                       for key, topic in topics.items()}
        for index, frame in enumerate(frames):
            for key, message in frame_messages(frame, trial_format).items():
                if index == 2 and key == "color":
                    message.data = message.data[: len(message.data) // 2].copy()  # cut off mid-stream
                writer.write(connections[key], frame.stamp_ns, bytes(TYPESTORE.serialize_cdr(message, types[key])))
    reader = TrialReader(tmp_path / "bag", trial_format.topics(TrialTopics()))
    with caplog.at_level(logging.WARNING):
        read = list(reader)
    assert [f.stamp_ns for f in read] == [frames[i].stamp_ns for i in (0, 1, 3)]
    assert reader.stats.skipped_total == 1 and caplog.text.count("corrupt jpeg") == 1
    for frame, index in zip(read, (0, 1, 3), strict=True):  # lossy, but the colours are the frame's
        np.testing.assert_allclose(frame.rgb.mean(axis=(0, 1)), frames[index].rgb.mean(axis=(0, 1)), atol=3.0)


def tf_message(T: np.ndarray, stamp_ns: int, parent: str, child: str):
    return bag_message(tf_message_fields([(T, stamp_ns, parent, child)]))


def test_frames_wait_for_their_transforms_and_those_never_covered_are_dropped():
    frames = [plane_frame(i) for i in range(6)]
    messages = [frame_messages(f, TrialFormat("tf")) for f in frames]
    assembler = FrameAssembler(PoseSourceConfig("tf", max_wait_s=0.25))
    identity = np.eye(4)
    assert not assembler.push("tf_static", tf_message(identity, 0, "base_link", "camera_color_optical_frame")).frames
    first = [assembler.push(key, message) for key, message in messages[0].items()]
    assert not any(r.frames for r in first) and assembler.waiting == 1  # no /tf yet: frame 0 waits
    transforms = [assembler.push("tf", tf_message(frames[i].T_world_cam, frames[i].stamp_ns + 10_000_000, "map",
                                                  "base_link")) for i in (0, 1)]  # stamped 10 ms after images 0, 1
    assert assembler.waiting == 0  # frame 0 lies before the first transform: dropped, no extrapolation
    assert "extrapolation into the past" in transforms[0].problems[0][1]
    for key, message in messages[1].items():
        result = assembler.push(key, message)
    assert [f.stamp_ns for f in result.frames] == [frames[1].stamp_ns]  # frame 1 is inside [t0 + 10, t1 + 10] ms
    np.testing.assert_allclose(result.frames[0].T_world_cam[:3, 3], frames[1].T_world_cam[:3, 3] - [0.005, 0, 0],
                               atol=1e-9)  # 90 % of the way from pose 0 to pose 1
    later = [assembler.push(key, message) for index in (2, 3, 4, 5) for key, message in messages[index].items()]
    assert not any(r.frames for r in later) and assembler.waiting == 3  # /tf stopped: frame 2 waited 0.25 s
    assert sum(len(r.problems) for r in later) == 1
    final = assembler.finish()
    assert final.frames == [] and assembler.waiting == 0 and assembler.dropped == 5
    assert [reason for reason, _ in final.problems] == ["no camera pose"] * 3
    assert "extrapolation into the future" in final.problems[0][1]


@pytest.fixture(scope="module")
def live_map(scenes: dict[str, Path], colcon_install: Path, tmp_path_factory: pytest.TempPathFactory
             ) -> Iterator[dict[int, np.ndarray]]:
    """The installed mapper's latched instance map after `play` of the odometry + png recording."""
    work = tmp_path_factory.mktemp("live_mapper")
    env = ros_environment(offset=61, source_tree=False)
    parameters = ["--ros-args", "-p", "pose_source:=odometry", "-p", f"camera_in_base:=[{', '.join(EXTRINSIC)}]",
                  "-p", "input_qos_depth:=100", "-p", "instance_map_period_s:=0.2",
                  *(a for key in ("color", "depth", "instances")
                    for a in ("-p", f"{key}_topic:={getattr(COMPRESSED, key).lstrip('/')}"))]
    mapper = NodeProcess(installed(colcon_install, "mapper", *parameters), env, work / "mapper.log")
    processes = [mapper]
    try:
        with environment(env):
            probe = Probe("live_mapper_probe")
            try:
                clouds = probe.record(PointCloud2, "/byenc/instances", latched_qos())
                play = NodeProcess(installed(colcon_install, "play", "--bag", str(scenes["odometry"] / "new"),
                                             "--wait-subscribers", "60", "--linger", "0.5"), env, work / "play.log")
                processes.append(play)
                assert play.wait(120) == 0, play.log() + mapper.log()
                probe.wait_until(lambda: clouds and len(clouds_from_instances(*unpack_cloud(clouds[-1]))) > 0
                                 and stamp_to_ns(clouds[-1].header.stamp) >= last_stamp(scenes), 30.0,
                                 lambda: f"the instance map of the whole trial\n{mapper.log()}")
                yield clouds_from_instances(*unpack_cloud(clouds[-1]))
            finally:
                probe.close()
        assert mapper.interrupt() == 0, mapper.log()
        assert f"{FRAMES} frames mapped" in mapper.log() and "0 frames without a camera pose" in mapper.log()
    finally:
        stop_all(processes)


def last_stamp(scenes: dict[str, Path]) -> int:
    return max(frame.stamp_ns for frame in TrialReader(scenes["pose"] / "new"))


def test_the_live_mapper_on_odometry_and_compressed_topics_makes_the_offline_map(live_map: dict, maps: dict):
    offline = maps["odometry"]
    assert sorted(live_map) == sorted(offline)
    for instance_id, cloud in offline.items():
        np.testing.assert_allclose(live_map[instance_id][:, :3], cloud[:, :3], atol=1e-6)
