"""Trial bags: write/read round trip, official mcap reader, bare .mcap, bad frames, wrong bags."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
from conftest import plane_frame
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.rosbag2 import StoragePlugin, Writer

from byenc_ros.bag_io import (
    TYPESTORE,
    BagError,
    TrialFormat,
    TrialReader,
    TrialTopics,
    frame_messages,
    write_trial,
)
from byenc_ros.sync import FRAME_KEYS

TOPIC_TYPES = TrialFormat().types()


def assert_same_frame(a, b) -> None:
    assert a.stamp_ns == b.stamp_ns
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(a.instances, b.instances)
    np.testing.assert_allclose(a.depth_m, b.depth_m, atol=5e-4)
    np.testing.assert_allclose(a.K, b.K)
    np.testing.assert_allclose(a.T_world_cam, b.T_world_cam, atol=1e-9)


def test_written_trial_reads_back_as_a_directory_and_as_a_bare_mcap(tmp_path: Path, plane_frames):
    bag = tmp_path / "trial"
    assert write_trial(bag, plane_frames) == len(plane_frames)
    assert (bag / "metadata.yaml").exists()
    for path in (bag, next(bag.glob("*.mcap"))):
        reader = TrialReader(path)
        frames = list(reader)
        assert reader.stats.frames == len(plane_frames) and reader.stats.skipped_total == 0
        for written, read in zip(plane_frames, frames, strict=True):
            assert_same_frame(written, read)


def test_official_mcap_ros2_reader_decodes_the_same_messages(tmp_path: Path, plane_frames):
    bag = tmp_path / "trial"
    write_trial(bag, plane_frames)
    topic_key = {topic: key for key, topic in TrialTopics().by_key(FRAME_KEYS).items()}
    expected = {(f.stamp_ns, key): msg for f in plane_frames for key, msg in frame_messages(f).items()}
    seen = 0
    with next(bag.glob("*.mcap")).open("rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for _, channel, message, decoded in reader.iter_decoded_messages():
            key = topic_key[channel.topic]
            stamp = decoded.header.stamp.sec * 1_000_000_000 + decoded.header.stamp.nanosec
            assert message.log_time == stamp
            original = expected[(stamp, key)]
            if TOPIC_TYPES[key] == "sensor_msgs/msg/Image":
                assert (decoded.height, decoded.width, decoded.encoding, decoded.step) == (
                    original.height, original.width, original.encoding, original.step)
                assert bytes(decoded.data) == original.data.tobytes()
            elif key == "camera_info":
                np.testing.assert_array_equal(decoded.k, original.k)
            else:
                assert decoded.pose.orientation.w == original.pose.orientation.w
                assert decoded.header.frame_id == "map"
            seen += 1
    assert seen == 5 * len(plane_frames)


def write_messages(path: Path, frames: list, mutate) -> None:
    """Write contract messages, letting mutate(index, key, message) alter or drop (return None) each one."""
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connections = {key: writer.add_connection(topic, TOPIC_TYPES[key], typestore=TYPESTORE)
                       for key, topic in TrialTopics().by_key(FRAME_KEYS).items()}
        for index, frame in enumerate(frames):
            for key, message in frame_messages(frame).items():
                message = mutate(index, key, message)
                if message is not None:
                    writer.write(connections[key], frame.stamp_ns,
                                 bytes(TYPESTORE.serialize_cdr(message, TOPIC_TYPES[key])))


def test_bad_frames_are_skipped_with_one_warning_each_and_the_run_continues(tmp_path: Path, caplog):
    frames = [plane_frame(i) for i in range(7)]

    def spoil(index: int, key: str, message):
        if index == 1 and key == "color":
            message.encoding = "yuv422"
        if index == 2 and key == "depth":
            small = plane_frame(2, width=32, height=24)
            message = frame_messages(small)["depth"]
        if index == 3 and key == "camera_info":
            return None
        if index == 4 and key == "pose":
            message.pose.orientation.w = float("nan")
        if index == 5 and key == "camera_info":
            message.k = np.zeros(9)
        return message

    write_messages(tmp_path / "bad", frames, spoil)
    reader = TrialReader(tmp_path / "bad")
    with caplog.at_level(logging.WARNING, logger="byenc_ros.bag_io"):
        good = list(reader)
    assert [f.stamp_ns for f in good] == [frames[i].stamp_ns for i in (0, 6)]
    assert reader.stats.frames == 2 and reader.stats.skipped_total == 5
    warnings = [r.getMessage() for r in caplog.records]
    assert len(warnings) == 5
    for needle in ("colour image has encoding 'yuv422'", "image sizes differ", "no camera_info within slop",
                   "NaN", "K is zero"):
        assert sum(needle in w for w in warnings) == 1, (needle, warnings)


def test_approximate_stamps_pair_within_the_slop_only(tmp_path: Path):
    frames = [plane_frame(i) for i in range(3)]

    def shift_depth(index: int, key: str, message):
        if key == "depth":
            message.header.stamp.nanosec += 8_000_000
        return message

    write_messages(tmp_path / "shifted", frames, shift_depth)
    assert len(list(TrialReader(tmp_path / "shifted", slop_s=0.02))) == 3
    strict = TrialReader(tmp_path / "shifted", slop_s=0.002)
    assert list(strict) == [] and strict.stats.skipped_total >= 3


def test_bag_without_trial_topics_lists_what_it_has(tmp_path: Path):
    with Writer(tmp_path / "other", version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connection = writer.add_connection("/chatter", "std_msgs/msg/String", typestore=TYPESTORE)
        message = TYPESTORE.types["std_msgs/msg/String"](data="hi")
        writer.write(connection, 1, bytes(TYPESTORE.serialize_cdr(message, "std_msgs/msg/String")))
    with pytest.raises(BagError, match=r"it has: /chatter \[std_msgs/msg/String\]"):
        list(TrialReader(tmp_path / "other"))
    with pytest.raises(BagError, match="no such bag"):
        list(TrialReader(tmp_path / "missing"))


def test_custom_topic_names(tmp_path: Path, plane_frames):
    topics = TrialTopics(color="/rgb", depth="/d", instances="/seg", camera_info="/info", pose="/odom_cam")
    write_trial(tmp_path / "renamed", plane_frames, topics)
    assert len(list(TrialReader(tmp_path / "renamed", topics))) == len(plane_frames)
    assert set(topics.by_key()) == {*FRAME_KEYS, "tf", "tf_static", "odometry"}
