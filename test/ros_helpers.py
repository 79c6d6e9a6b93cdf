"""Helpers of the live-node tests: a private ROS domain per test module, node processes, an in-process probe."""

from __future__ import annotations

import os
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile

from byenc_ros.bank import MemoryBank
from byenc_ros.checkpoint import CHECKPOINT_NAME, EncoderCheckpoint
from byenc_ros.encoders import ProjectionHead, build_encoder
from byenc_ros.mapping import INSTANCES_NAME, save_instance_clouds
from byenc_ros.scene_model import BANK_NAME, MAP_DIR

REPO = Path(__file__).resolve().parents[1]


def ros_environment(offset: int, source_tree: bool = True) -> dict[str, str]:
    """os.environ plus a domain id of its own (1..100, from pid and offset), localhost discovery, Fast DDS, a
    ROS_HOME of its own (the association node's journal lives there); with source_tree, this checkout first on
    PYTHONPATH (without: for installed executables)."""
    domain = 1 + (os.getpid() * 3 + offset) % 100
    ros_home = Path(tempfile.gettempdir()) / f"byenc_test_ros_home_{os.getpid()}_{offset}"
    env = {**os.environ, "ROS_DOMAIN_ID": str(domain), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
           "RMW_IMPLEMENTATION": "rmw_fastrtps_cpp", "PYTHONUNBUFFERED": "1", "ROS_HOME": str(ros_home)}
    if source_tree:
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH", "")) if p)
    else:
        env.pop("PYTHONPATH", None)
        env.pop("AMENT_PREFIX_PATH", None)
    return env


def installed(install: Path, executable: str, *args: str) -> list[str]:
    """Command line that sources the workspace and runs lib/byenc_ros/<executable> (what `ros2 run` does)."""
    quoted = " ".join(shlex.quote(a) for a in args)
    return ["bash", "-c", f"source {shlex.quote(str(install / 'setup.bash'))} && exec "
            f"{shlex.quote(str(install / 'byenc_ros' / 'lib' / 'byenc_ros' / executable))} {quoted}"]


@contextmanager
def environment(env: Mapping[str, str]) -> Iterator[None]:
    """Temporarily apply env to this process (rclpy reads the domain and discovery range at init)."""
    saved = dict(os.environ)
    os.environ.update(env)
    try:
        yield
    finally:
        os.environ.clear()
        os.environ.update(saved)


class NodeProcess:
    """A node (or any command) in its own process; output goes to a log file."""

    def __init__(self, command: Sequence[str], env: Mapping[str, str], log_path: Path, cwd: Path = REPO):
        self.command = list(command)
        self.env = dict(env)
        self.log_path = log_path
        self._log = log_path.open("w")
        self.process = subprocess.Popen(self.command, env=dict(env), cwd=cwd, stdout=self._log,
                                        stderr=subprocess.STDOUT)

    def log(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text()

    def wait(self, timeout_s: float) -> int:
        """The exit status (the log is closed then); TimeoutExpired while it still runs."""
        status = self.process.wait(timeout=timeout_s)
        self._log.close()
        return status

    def interrupt(self, timeout_s: float = 20.0) -> int:
        """Ctrl-C (SIGINT) and wait; kills and raises when it does not stop in time."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
        try:
            return self.wait(timeout_s)
        except subprocess.TimeoutExpired:
            threads = self.backtraces()
            self.process.kill()
            self.wait(timeout_s)
            raise AssertionError(f"{self.command[-1]} did not stop on SIGINT:\n{self.log()}\n{threads}") from None

    def backtraces(self) -> str:
        """Every thread's native stack (gdb, where installed): where a process that does not stop hangs."""
        gdb = shutil.which("gdb")
        if gdb is None:
            return "(no gdb for the threads' stacks)"
        result = subprocess.run([gdb, "-p", str(self.process.pid), "-batch", "-ex", "thread apply all bt 25"],
                                capture_output=True, text=True, timeout=120)
        return result.stdout[-20000:]


def stop_all(processes: Sequence[NodeProcess]) -> None:
    """Clean-up after a failure: Ctrl-C what still runs, kill what does not stop; never raises."""
    for process in processes:
        if process.process.poll() is None:
            process.process.send_signal(signal.SIGINT)
    for process in processes:
        try:
            process.wait(10)
        except subprocess.TimeoutExpired:
            process.process.kill()
            process.process.wait()


UDP_ONLY_PROFILE = """<?xml version="1.0" encoding="UTF-8" ?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>udp_only</transport_id><type>UDPv4</type>
      <sendBufferSize>4194304</sendBufferSize><receiveBufferSize>4194304</receiveBufferSize>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="udp_only" is_default_profile="true">
    <rtps><userTransports><transport_id>udp_only</transport_id></userTransports>
      <useBuiltinTransports>false</useBuiltinTransports></rtps>
  </participant>
</profiles>
"""


class PrivateHosts:
    """Linux network namespaces as separate hosts, each with one veth link to a private bridge that lives in a
    namespace of its own; made here and removed by close() (root only). DDS between them runs over UDP only (no
    shared memory, no localhost discovery range): as between two computers."""

    def __init__(self, hosts: Sequence[str], work: Path, subnet: str = "10.201.0"):
        tag = f"byenc{os.getpid() % 100000}"
        self.hub = f"{tag}hub"
        self.netns = {host: f"{tag}h{i}" for i, host in enumerate(hosts)}
        self.addresses = {host: f"{subnet}.{i + 2}" for i, host in enumerate(hosts)}
        self.profile = work / "udp_only.xml"
        self.profile.write_text(UDP_ONLY_PROFILE)
        try:
            self._ip("netns", "add", self.hub)
            self._ip("-n", self.hub, "link", "add", "br0", "type", "bridge")
            self._ip("-n", self.hub, "link", "set", "br0", "up")
            for i, (host, netns) in enumerate(self.netns.items()):
                self._ip("netns", "add", netns)
                self._ip("-n", netns, "link", "set", "lo", "up")
                self._ip("-n", netns, "link", "add", "eth0", "type", "veth", "peer", "name", f"port{i}", "netns",
                         self.hub)
                self._ip("-n", netns, "addr", "add", f"{self.addresses[host]}/24", "dev", "eth0")
                self._ip("-n", netns, "link", "set", "eth0", "up")
                self._ip("-n", netns, "route", "add", "224.0.0.0/4", "dev", "eth0")  # DDS discovery multicast
                self._ip("-n", self.hub, "link", "set", f"port{i}", "master", "br0")
                self._ip("-n", self.hub, "link", "set", f"port{i}", "up")
        except BaseException:
            self.close()
            raise

    @staticmethod
    def _ip(*args: str) -> None:
        subprocess.run(["ip", *args], check=True, capture_output=True, timeout=30)

    def command(self, host: str, command: Sequence[str]) -> list[str]:
        """The command line run on that host."""
        return ["ip", "netns", "exec", self.netns[host], *command]

    def environment(self, offset: int) -> dict[str, str]:
        """ros_environment for installed executables, discovering over the subnet, UDP only."""
        env = ros_environment(offset, source_tree=False)
        env.pop("ROS_AUTOMATIC_DISCOVERY_RANGE")
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(self.profile)
        return env

    def close(self) -> None:
        """Remove every namespace (their links go with them); never raises."""
        for netns in (*self.netns.values(), self.hub):
            subprocess.run(["ip", "netns", "del", netns], capture_output=True, timeout=30)


def python_module(module: str, *ros_args: str) -> list[str]:
    """Command line of `python -m module --ros-args ...` with this interpreter."""
    return [sys.executable, "-m", module, *(("--ros-args", *ros_args) if ros_args else ())]


class Probe:
    """An in-process rclpy node spinning in a background thread; records what arrives on its subscriptions."""

    def __init__(self, name: str):
        self.context = Context()
        rclpy.init(context=self.context)
        self.node = Node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._lock = threading.Condition()
        self._thread = threading.Thread(target=self.executor.spin, daemon=True)
        self._thread.start()

    def record(self, message_type: type, topic: str, qos: QoSProfile) -> list[Any]:
        """Subscribe; returns the list that receives every message (append under the probe's lock)."""
        received: list[Any] = []

        def on_message(message: Any) -> None:
            with self._lock:
                received.append(message)
                self._lock.notify_all()

        self.node.create_subscription(message_type, topic, on_message, qos)
        return received

    def wait_until(self, predicate: Callable[[], Any], timeout_s: float, what: str | Callable[[], str]) -> Any:
        """predicate()'s first truthy value; AssertionError naming `what` (or what() then) after timeout_s."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while True:
                value = predicate()
                if value:
                    return value
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for "
                                         f"{what() if callable(what) else what}")
                self._lock.wait(min(remaining, 0.1))

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
        self._thread.join(timeout=5)


def untrained_model_dir(out: Path, reference_ids: Sequence[int], entries_per_id: int = 4, seed: int = 0) -> Path:
    """A loadable MODEL_DIR without training: random-weight PointNet, a bank of random unit embeddings,
    a small cubic cloud per reference id (for nodes whose tests are about messages, not accuracy)."""
    rng = np.random.default_rng(seed)
    out.mkdir(parents=True, exist_ok=True)
    encoder = build_encoder("pointnet", point_widths=(16, 32), global_widths=(32,))
    EncoderCheckpoint.from_modules("pointnet", {"point_widths": (16, 32), "global_widths": (32,)}, encoder,
                                   ProjectionHead(in_dim=encoder.embed_dim), num_points=64, voxel_size=0.01,
                                   l2_normalize=True, iteration=0, val_loss=0.0).save(out / CHECKPOINT_NAME)
    ids = np.repeat(np.asarray(reference_ids, np.int64), entries_per_id)
    embeddings = rng.normal(size=(len(ids), encoder.embed_dim)).astype(np.float32)
    embeddings /= np.linalg.norm(embeddings, axis=1, keepdims=True)
    centres = {int(i): rng.uniform(-2, 2, 3) for i in reference_ids}
    MemoryBank(embeddings, ids, centres).save(out / BANK_NAME)
    clouds = {i: np.hstack([c + rng.uniform(-0.05, 0.05, (200, 3)), rng.uniform(0, 1, (200, 3))]).astype(np.float32)
              for i, c in centres.items()}
    (out / MAP_DIR).mkdir(exist_ok=True)
    save_instance_clouds(out / MAP_DIR / INSTANCES_NAME, clouds, {i: entries_per_id for i in clouds})
    return out
