"""`play`: publishes a bag's messages with their recorded stamps, paced by log time, from --start, only --topics."""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from conftest import STAMP0_NS, plane_frame
from geometry_msgs.msg import PoseStamped
from ros_helpers import NodeProcess, Probe, environment, python_module, ros_environment
from sensor_msgs.msg import Image

from byenc_ros.bag_io import write_trial
from byenc_ros.conversions import stamp_to_ns
from byenc_ros.nodes.common import reliable_qos

FRAMES = 5


@pytest.fixture(scope="module")
def bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("play") / "trial"
    write_trial(path, (plane_frame(i) for i in range(FRAMES)))
    return path


@pytest.fixture(scope="module")
def ros_env() -> Iterator[dict[str, str]]:
    env = ros_environment(offset=53)
    with environment(env):
        yield env


def test_play_publishes_recorded_stamps_paced_from_start_on_chosen_topics(bag: Path, ros_env: dict[str, str],
                                                                          tmp_path: Path):
    probe = Probe("play_probe")
    try:
        poses = probe.record(PoseStamped, "/camera/pose", reliable_qos(20))
        arrivals: list[float] = []
        probe.node.create_subscription(PoseStamped, "/camera/pose", lambda _: arrivals.append(time.monotonic()),
                                       reliable_qos(20))
        colour = probe.record(Image, "/camera/color/image_raw", reliable_qos(20))
        depth = probe.record(Image, "/camera/depth/image_raw", reliable_qos(20))
        # frames at 0.0 .. 0.4 s; --start 0.15 skips two, --rate 2 halves the 0.1 s spacing
        play = NodeProcess(python_module("byenc_ros.cli.play") + [
            "--bag", str(bag), "--topics", "/camera/pose", "/camera/color/image_raw", "--start", "0.15",
            "--rate", "2", "--wait-subscribers", "20", "--linger", "0.5"], ros_env, tmp_path / "play.log")
        assert play.wait(60) == 0, play.log()
        probe.wait_until(lambda: len(poses) == 3 and len(colour) == 3, 10, f"3 poses and images\n{play.log()}")
        expected = [STAMP0_NS + i * 100_000_000 for i in range(2, FRAMES)]
        assert [stamp_to_ns(m.header.stamp) for m in poses] == expected
        assert [stamp_to_ns(m.header.stamp) for m in colour] == expected
        assert colour[0].width == 64 and colour[0].encoding == "rgb8"
        assert depth == []
        assert arrivals[-1] - arrivals[0] >= 0.8 * 0.2 / 2  # paced, never faster than log time / rate
        assert "published 6 messages" in play.log()
    finally:
        probe.close()


def test_play_names_the_topics_a_bag_has_when_asked_for_another(bag: Path, ros_env: dict[str, str]):
    result = subprocess.run([sys.executable, "-m", "byenc_ros.cli.play", "--bag", str(bag), "--topics", "/nope"],
                            env=ros_env, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert "no topic /nope" in result.stderr and "/camera/pose" in result.stderr
