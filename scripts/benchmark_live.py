#!/usr/bin/env python3
"""Live replay benchmark: a 10 Hz trial played at 1x (or --rate) through `pipeline` and through the separate nodes.

Per mode: fraction of frames that reached the association tally, the final payload's frames_dropped, each
process's resident memory (at the start of the replay, its peak, at the end), real-time factor (time the frames
took to be published / time their tallies took to arrive: below 1 the nodes fall behind), frame -> tally latency
(p50/p95, from the moment the frame's pose was published to the first /byenc/associations update that counts
it), the same split per stage (mapper: pose -> observations, encoder: observations -> votes, association:
votes -> update), and CPU use per process (100 % = one core) over the replay. Example:

    .venv/bin/python scripts/benchmark_live.py --frames 100 --width 640 --height 480

The scene (simulate) and the model (default training config, --train-iterations iterations: the timing
depends on the architecture, not on how long it trained) are cached in --work.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import psutil

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import rclpy  # noqa: E402
from geometry_msgs.msg import PoseStamped  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from sensor_msgs.msg import PointCloud2  # noqa: E402
from std_msgs.msg import String  # noqa: E402

from byenc_ros.bag_io import TrialReader, iter_bag_messages  # noqa: E402
from byenc_ros.conversions import stamp_to_ns  # noqa: E402
from byenc_ros.nodes.common import latched_qos, reliable_qos, use_fastdds_profile  # noqa: E402
from byenc_ros.resources import resource_path  # noqa: E402
from byenc_ros.scene_training import train_scene_model  # noqa: E402
from byenc_ros.sim.simulator import simulate  # noqa: E402
from byenc_ros.training import TrainConfig  # noqa: E402

MODES = {"pipeline": ["byenc_ros.nodes.pipeline"],  # which starts the three node processes
         "separate": ["byenc_ros.nodes.mapper_node", "byenc_ros.nodes.encoder_node",
                      "byenc_ros.nodes.association_node"]}
IDLE_TIMEOUT_S = 3.0


@dataclass
class Arrivals:
    """Wall-clock arrival times (monotonic s) by frame stamp, per topic, seen by the benchmark's own node."""

    pose: dict[int, float] = field(default_factory=dict)
    observations: dict[int, float] = field(default_factory=dict)
    votes: dict[int, float] = field(default_factory=dict)
    updates: list[tuple[float, int, dict]] = field(default_factory=list)  # (arrival, payload stamp, payload)


class Recorder:
    """rclpy node in a background thread that timestamps what arrives."""

    def __init__(self) -> None:
        self.context = Context()
        rclpy.init(context=self.context)
        self.node = Node("benchmark_recorder", context=self.context)
        self.arrivals = Arrivals()
        node, arrivals = self.node, self.arrivals
        node.create_subscription(PoseStamped, "/camera/pose",
                                 lambda m: arrivals.pose.setdefault(stamp_to_ns(m.header.stamp), time.monotonic()),
                                 reliable_qos(100))
        node.create_subscription(PointCloud2, "/byenc/observations",
                                 lambda m: arrivals.observations.setdefault(stamp_to_ns(m.header.stamp),
                                                                            time.monotonic()), reliable_qos(100))
        node.create_subscription(String, "/byenc/votes", self._on_votes, reliable_qos(100))
        node.create_subscription(String, "/byenc/associations", self._on_update, latched_qos())
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def _on_votes(self, message: String) -> None:
        stamp = json.loads(message.data)["stamp"]
        self.arrivals.votes.setdefault(stamp["sec"] * 10**9 + stamp["nanosec"], time.monotonic())

    def _on_update(self, message: String) -> None:
        payload = json.loads(message.data)
        stamp = payload["stamp"]["sec"] * 10**9 + payload["stamp"]["nanosec"]
        self.arrivals.updates.append((time.monotonic(), stamp, payload))

    def subscribed(self, topic: str, node_name: str) -> bool:
        return any(i.node_name == node_name for i in self.node.get_subscriptions_info_by_topic(topic))

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def prepare(work: Path, frames: int, width: int, height: int, seed: int, iterations: int) -> tuple[Path, Path]:
    scene, model = work / f"scene_{seed}_{frames}_{width}x{height}", work / f"model_{seed}_{frames}_{width}x{height}"
    if not (scene / "gt.json").exists():
        print(f"simulating {frames} frames at {width}x{height} ...", flush=True)
        simulate(scene, seed, frames=frames, width=width, height=height)
    if not (model / "bank.npz").exists():
        print(f"training ({iterations} iterations of the default config) ...", flush=True)
        config = TrainConfig.from_yaml(resource_path("config", "train_default.yaml"))
        train_scene_model(TrialReader(scene / "reference"), model,
                          replace(config, max_iterations=iterations, progress=False, device="cpu"))
    return scene, model


def cpu_seconds(process: psutil.Process) -> float:
    times = process.cpu_times()
    return times.user + times.system


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def node_processes(processes: dict[str, subprocess.Popen]) -> dict[str, psutil.Process]:
    """Each started process, or, for one that started node processes of its own (`pipeline`), those."""
    handles = {}
    for name, process in processes.items():
        parent = psutil.Process(process.pid)
        children = parent.children()
        # a child is `python -m byenc_ros.nodes.<module> --ros-args ...`
        handles.update({f"{name}/{c.cmdline()[2].rsplit('.', 1)[-1]}": c for c in children} if children
                       else {name: parent})
    return handles


def run_mode(mode: str, scene: Path, model: Path, env: dict[str, str], logs: Path, rate: float, loops: int) -> dict:
    bag_stamps = [stamp_to_ns(m.decode().header.stamp) for m in iter_bag_messages(scene / "new", ["/camera/pose"])]
    parameters = ["--ros-args", "--params-file", str(REPO / "config" / "byenc.yaml"), "-p", f"model_dir:={model}",
                  "-p", "device:=cpu", "-p", f"idle_timeout_s:={IDLE_TIMEOUT_S}"]
    processes = {module.rsplit(".", 1)[-1]: subprocess.Popen(
        [sys.executable, "-m", module, *parameters], env=env, stdout=(logs / f"{mode}_{module}.log").open("w"),
        stderr=subprocess.STDOUT) for module in MODES[mode]}
    recorder = Recorder()
    try:
        deadline = time.monotonic() + 120
        wanted = {"/camera/pose": "mapper", "/byenc/observations": "encoder", "/byenc/votes": "association"}
        while not all(recorder.subscribed(t, n) for t, n in wanted.items()):
            if time.monotonic() > deadline or any(p.poll() is not None for p in processes.values()):
                raise RuntimeError(f"{mode}: nodes did not start; see {logs}")
            time.sleep(0.2)
        time.sleep(1.0)  # let the nodes finish start-up work before the clock starts
        handles = node_processes(processes)
        cpu_before = {name: cpu_seconds(h) for name, h in handles.items()}
        started = time.monotonic()
        rss = {name: [h.memory_info().rss] for name, h in handles.items()}
        loop_end_rss: list[dict[str, int]] = []
        play_cpu = 0.0
        for _ in range(loops):
            play = subprocess.Popen([sys.executable, "-m", "byenc_ros.cli.play", "--bag", str(scene / "new"),
                                     "--wait-subscribers", "30", "--linger", "0.5", "--rate", str(rate)], env=env,
                                    stdout=(logs / f"{mode}_play.log").open("w"), stderr=subprocess.STDOUT)
            play_handle, play_before = psutil.Process(play.pid), play_cpu
            while play.poll() is None:
                play_cpu = play_before + cpu_seconds(play_handle)
                for name, h in handles.items():
                    rss[name].append(h.memory_info().rss)
                time.sleep(0.1)
            loop_end_rss.append({name: h.memory_info().rss for name, h in handles.items()})
        played_s = time.monotonic() - started
        deadline = time.monotonic() + 120
        while not any(p["final"] for _, _, p in recorder.arrivals.updates):
            if time.monotonic() > deadline:
                raise RuntimeError(f"{mode}: no final associations message; see {logs}")
            time.sleep(0.1)
        cpu = {name: cpu_seconds(h) - cpu_before[name] for name, h in handles.items()}
        for name, h in handles.items():
            rss[name].append(h.memory_info().rss)
    finally:
        for process in processes.values():
            process.send_signal(signal.SIGINT)
        for process in processes.values():
            process.wait(timeout=30)
        recorder.close()
    return {**summarise(recorder.arrivals, bag_stamps, cpu, play_cpu, played_s),
            "rss_mb": {name: (values[0] / 2**20, max(values) / 2**20, values[-1] / 2**20)
                       for name, values in rss.items()},
            "loop_end_rss_mb": {name: [r[name] / 2**20 for r in loop_end_rss] for name in handles}}


def summarise(arrivals: Arrivals, bag_stamps: list[int], cpu: dict[str, float], play_cpu: float,
              played_s: float) -> dict:
    stamps = sorted(arrivals.pose)  # latencies: frames whose publication the recorder saw
    final = next(p for _, _, p in arrivals.updates if p["final"])
    running = [(t, s) for t, s, p in arrivals.updates if not p["final"]]
    tally_at = {}
    for stamp in stamps:
        later = [t for t, s in running if s >= stamp]
        if later:
            tally_at[stamp] = min(later)
    published = arrivals.pose
    total = [tally_at[s] - published[s] for s in stamps if s in tally_at]
    mapper = [arrivals.observations[s] - published[s] for s in stamps if s in arrivals.observations]
    encoder = [arrivals.votes[s] - arrivals.observations[s] for s in stamps
               if s in arrivals.votes and s in arrivals.observations]
    association = [tally_at[s] - arrivals.votes[s] for s in stamps if s in arrivals.votes and s in tally_at]
    counted = [s for s in stamps if s in tally_at]
    # keeping up: the tallies span no more time than the frames' publication did (< 1: falling behind)
    publish_span = published[counted[-1]] - published[counted[0]] if len(counted) > 1 else float("nan")
    tally_span = tally_at[counted[-1]] - tally_at[counted[0]] if len(counted) > 1 else float("nan")
    window = played_s + IDLE_TIMEOUT_S
    return {
        "frames": len(bag_stamps), "processed": final["frames"], "dropped": final.get("frames_dropped"),
        "missed_by_recorder": len(bag_stamps) - len(stamps),
        "realtime": publish_span / tally_span if tally_span > 0 else float("nan"),
        "p50": 1e3 * percentile(total, 50), "p95": 1e3 * percentile(total, 95),
        "mapper_p50": 1e3 * percentile(mapper, 50), "mapper_p95": 1e3 * percentile(mapper, 95),
        "encoder_p50": 1e3 * percentile(encoder, 50), "encoder_p95": 1e3 * percentile(encoder, 95),
        "association_p50": 1e3 * percentile(association, 50), "association_p95": 1e3 * percentile(association, 95),
        "counts": (len(bag_stamps), len(arrivals.observations), len(arrivals.votes), final["frames"]),
        "cpu": {name: 100 * seconds / window for name, seconds in cpu.items()},
        "play_cpu": 100 * play_cpu / played_s,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=100, help="frames per trial (10 Hz)")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--seed", type=int, default=11, help="scene seed")
    parser.add_argument("--train-iterations", type=int, default=50, help="training iterations of the model")
    parser.add_argument("--modes", nargs="+", choices=sorted(MODES), default=["pipeline", "separate"])
    parser.add_argument("--rate", type=float, default=1.0, help="replay speed (play --rate)")
    parser.add_argument("--loops", type=int, default=1,
                        help="replays of the trial back to back (the resident memory at each one's end is printed; "
                             "the mapper takes the repeated stamps for frames it has seen, so only the first is "
                             "processed: for memory under load see benchmark_encoder_memory.py)")
    parser.add_argument("--work", type=Path, default=Path("/tmp/byenc_benchmark_live"),
                        help="cache of the simulated scene and the model, and the node logs")
    parser.add_argument("--domain", type=int, default=1 + os.getpid() % 100, help="ROS_DOMAIN_ID")
    args = parser.parse_args(argv)
    args.work.mkdir(parents=True, exist_ok=True)
    scene, model = prepare(args.work, args.frames, args.width, args.height, args.seed, args.train_iterations)
    env = {**os.environ, "ROS_DOMAIN_ID": str(args.domain), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
           "RMW_IMPLEMENTATION": "rmw_fastrtps_cpp",
           "PYTHONPATH": os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p)}
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", "RMW_IMPLEMENTATION")})
    use_fastdds_profile()  # the recorder, like the nodes and play
    print(f"{args.frames} frames {args.width}x{args.height} at 10 Hz, replayed at {args.rate:g}x on "
          f"{psutil.cpu_count()} CPUs")
    results = {mode: run_mode(mode, scene, model, env, args.work, args.rate, args.loops) for mode in args.modes}
    header = (f"{'mode':<9} {'processed':>10} {'realtime':>9} {'lat p50':>8} {'lat p95':>8} {'mapper':>13} "
              f"{'encoder':>13} {'assoc':>13}  cpu % of one core")
    print(header)
    for mode, r in results.items():
        stages = "".join(f" {r[f'{s}_p50']:>6.0f}/{r[f'{s}_p95']:<6.0f}" for s in ("mapper", "encoder", "association"))
        cpu = ", ".join(f"{name} {value:.0f}" for name, value in r["cpu"].items())
        print(f"{mode:<9} {r['processed']:>4}/{r['frames']:<5} {r['realtime']:>8.2f}x {r['p50']:>6.0f}ms "
              f"{r['p95']:>6.0f}ms{stages}  {cpu}; play {r['play_cpu']:.0f}")
    for mode, r in results.items():
        print(f"{mode}: frames in the bag / observations / votes / counted by association: "
              + " / ".join(map(str, r["counts"])) + f"; latency of the {r['frames'] - r['missed_by_recorder']} "
              f"frames whose publication the benchmark saw; frames_dropped {r['dropped']}")
        print(f"{mode}: resident memory MB (replay start / peak / end): " + ", ".join(
            f"{name} {first:.0f} / {peak:.0f} / {last:.0f}" for name, (first, peak, last) in r["rss_mb"].items()))
        if args.loops > 1:
            print(f"{mode}: resident memory MB at the end of each of the {args.loops} replays: " + "; ".join(
                f"{name} " + " ".join(f"{v:.0f}" for v in values) for name, values in r["loop_end_rss_mb"].items()))
    print("stage columns: p50/p95 ms; latencies from the pose's publication; an update is sent at most at "
          "publish_rate_hz")
    return 0


if __name__ == "__main__":
    sys.exit(main())
