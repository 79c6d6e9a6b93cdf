#!/usr/bin/env python3
"""Encoder node memory over a long run: the observations of a simulated trial (what the mapper publishes) sent to
an `encoder` process at 10 Hz, over and over with ever later stamps, for --minutes; its resident memory each
minute and the votes that came back. (A replay loop of the bag itself would repeat the stamps, which the mapper
rightly takes for frames it has seen.) Example:

    .venv/bin/python scripts/benchmark_encoder_memory.py --minutes 10

The scene and the model are benchmark_live's (cached in --work).
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import rclpy  # noqa: E402
from benchmark_live import prepare  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from sensor_msgs.msg import PointCloud2  # noqa: E402
from std_msgs.msg import String  # noqa: E402

from byenc_ros.bag_io import TrialReader  # noqa: E402
from byenc_ros.mapping import InstanceMap  # noqa: E402
from byenc_ros.nodes.common import latched_qos, reliable_qos, use_fastdds_profile  # noqa: E402
from byenc_ros.ros_messages import cloud_message  # noqa: E402
from byenc_ros.wire import observation_cloud  # noqa: E402

PERIOD_S = 0.1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--frames", type=int, default=300, help="frames of the cached trial")
    parser.add_argument("--work", type=Path, default=Path("/tmp/byenc_benchmark_live"))
    parser.add_argument("--domain", type=int, default=1 + os.getpid() % 100, help="ROS_DOMAIN_ID")
    args = parser.parse_args(argv)
    scene, model = prepare(args.work, args.frames, 640, 480, 11, 50)
    instance_map = InstanceMap()
    frames = [(instance_map.integrate(frame), frame) for frame in TrialReader(scene / "new")]
    clouds = [observation_cloud(observations, frame.T_world_cam) for observations, frame in frames if observations]
    env = {**os.environ, "ROS_DOMAIN_ID": str(args.domain), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
           "PYTHONPATH": os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p)}
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
    use_fastdds_profile()
    encoder = subprocess.Popen([sys.executable, "-m", "byenc_ros.nodes.encoder_node", "--ros-args", "--params-file",
                                str(REPO / "config" / "byenc.yaml"), "-p", f"model_dir:={model}", "-p", "device:=cpu"],
                               env=env, stdout=(args.work / "memory_encoder.log").open("w"), stderr=subprocess.STDOUT)
    context = Context()
    rclpy.init(context=context)
    node = Node("memory_benchmark", context=context)
    votes = [0]
    node.create_subscription(String, "/byenc/votes", lambda _: votes.__setitem__(0, votes[0] + 1), latched_qos(300))
    publisher = node.create_publisher(PointCloud2, "/byenc/observations", reliable_qos(50))
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    threading.Thread(target=executor.spin, daemon=True).start()
    try:
        while publisher.get_subscription_count() == 0:
            if encoder.poll() is not None:
                raise RuntimeError(f"the encoder ended; see {args.work / 'memory_encoder.log'}")
            time.sleep(0.2)
        time.sleep(2.0)
        handle = psutil.Process(encoder.pid)
        print(f"{len(clouds)} observation frames, sent at 10 Hz for {args.minutes:g} min; encoder resident memory "
              f"at the start {handle.memory_info().rss / 2**20:.0f} MB", flush=True)
        started, sent, peak = time.monotonic(), 0, 0
        stamp_ns = 1_000_000_000_000
        next_minute = 1
        while time.monotonic() - started < args.minutes * 60:
            xyz, rgb, ids = clouds[sent % len(clouds)]
            publisher.publish(cloud_message(xyz, rgb, ids, stamp_ns, "camera_color_optical_frame"))
            sent, stamp_ns = sent + 1, stamp_ns + int(PERIOD_S * 1e9)
            rss = handle.memory_info().rss
            peak = max(peak, rss)
            if time.monotonic() - started >= next_minute * 60:
                print(f"  minute {next_minute}: {sent} frames sent, {votes[0]} votes back, resident memory "
                      f"{rss / 2**20:.0f} MB (peak so far {peak / 2**20:.0f} MB)", flush=True)
                next_minute += 1
            time.sleep(max(0.0, started + sent * PERIOD_S - time.monotonic()))
        time.sleep(2.0)
        print(f"end: {sent} frames sent, {votes[0]} votes back, resident memory "
              f"{handle.memory_info().rss / 2**20:.0f} MB, peak {peak / 2**20:.0f} MB", flush=True)
    finally:
        encoder.send_signal(signal.SIGINT)
        encoder.wait(timeout=30)
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    return 0


if __name__ == "__main__":
    sys.exit(main())
