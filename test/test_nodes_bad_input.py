"""Bad input to the live nodes (issue 4 §3), sent by a real rclpy publisher to node processes: each case gives a
warning naming the problem, the node keeps running, and the next good input is still processed."""

from __future__ import annotations

import itertools
import json
import signal
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import plane_frame
from rcl_interfaces.msg import Log
from ros_helpers import (
    NodeProcess,
    Probe,
    environment,
    python_module,
    ros_environment,
    stop_all,
    untrained_model_dir,
)
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import String
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from byenc_ros.bank import MemoryBank
from byenc_ros.conversions import image_message_fields, stamp_to_ns
from byenc_ros.frame_assembly import MESSAGE_TYPES
from byenc_ros.journal import VotesJournal, model_key
from byenc_ros.mapping import InstanceMap, MapConfig
from byenc_ros.nodes.common import latched_qos, reliable_qos
from byenc_ros.ros_messages import cloud_message, frame_messages, message_class, ros_message
from byenc_ros.scene_model import BANK_NAME
from byenc_ros.sync import FRAME_KEYS
from byenc_ros.wire import VOTES_HISTORY, instances_cloud, observation_cloud, votes_payload

CAMERA_TOPICS = {"color": "/camera/color/image_raw", "depth": "/camera/depth/image_raw",
                 "instances": "/camera/instances/image_raw", "camera_info": "/camera/color/camera_info",
                 "pose": "/camera/pose"}
REFERENCE_IDS = (3, 9, 27)
TIMEOUT_S = 20.0
QUIET_PARAMETERS = ("-p", "warning_period_s:=600.0")  # every kind warns once in this module
TEST_VOTES_TOPIC = "/association_test/votes"  # not the encoder fixture's /byenc/votes (its history would come too)


@pytest.fixture(scope="module")
def ros_env() -> Iterator[dict[str, str]]:
    env = ros_environment(offset=17)
    with environment(env):
        yield env


@pytest.fixture(scope="module")
def probe(ros_env: dict[str, str]) -> Iterator[Probe]:
    probe = Probe("bad_input_probe")
    yield probe
    probe.close()


class Harness:
    """The probe's publishers and recordings around one node process under test."""

    def __init__(self, probe: Probe, process: NodeProcess, node_name: str):
        self.probe, self.process, self.node_name = probe, process, node_name
        self.rosout = probe.record(Log, "/rosout", reliable_qos(1000))

    def warnings(self) -> list[str]:
        return [m.msg for m in self.rosout if m.name == self.node_name and m.level == Log.WARN]

    def expect_warning(self, action: Callable[[], Any], text: str) -> str:
        """Run action; the first new warning of the node that contains text."""
        before = len(self.warnings())
        action()
        found = self.probe.wait_until(lambda: [w for w in self.warnings()[before:] if text in w], TIMEOUT_S,
                                      f"a {self.node_name} warning containing {text!r}\n{self.process.log()}")
        assert self.process.process.poll() is None, self.process.log()
        return found[0]

    def wait_for_subscribers(self, publishers: list[Any]) -> None:
        """Until the node under test (not just any node) subscribes to every publisher's topic."""
        def subscribed(topic: str) -> bool:
            return any(i.node_name == self.node_name for i in self.probe.node.get_subscriptions_info_by_topic(topic))
        self.probe.wait_until(lambda: all(subscribed(p.topic_name) for p in publishers), TIMEOUT_S,
                              f"{self.node_name} to subscribe\n{self.process.log()}")
        time.sleep(0.5)  # the node's readers match our writers a moment after our writers see them


# ---------------------------------------------------------------- mapper


class MapperHarness(Harness):
    def __init__(self, probe: Probe, process: NodeProcess):
        super().__init__(probe, process, "mapper")
        self.publishers = {key: probe.node.create_publisher(message_class(MESSAGE_TYPES[key][0]), CAMERA_TOPICS[key],
                                                            reliable_qos(20)) for key in FRAME_KEYS}
        self.clouds = probe.record(PointCloud2, "/byenc/observations", reliable_qos(50))
        self.frame_index = itertools.count()
        self.wait_for_subscribers(list(self.publishers.values()))
        self.probe.wait_until(lambda: probe.node.count_publishers("/byenc/observations"), TIMEOUT_S,
                              "the mapper's observations publisher")

    def messages(self) -> dict[str, Any]:
        """The five messages of the next good frame."""
        return frame_messages(plane_frame(next(self.frame_index)), "camera_optical", "map")

    def publish(self, messages: dict[str, Any]) -> None:
        for key, message in messages.items():
            self.publishers[key].publish(message)

    def expect_good_frame_processed(self) -> None:
        messages = self.messages()
        stamp_ns = stamp_to_ns(messages["color"].header.stamp)
        self.publish(messages)
        cloud = self.probe.wait_until(
            lambda: [c for c in self.clouds if stamp_to_ns(c.header.stamp) == stamp_ns], TIMEOUT_S,
            f"observations of good frame {stamp_ns}\n{self.process.log()}")[0]
        assert cloud.width > 0 and cloud.header.frame_id == "camera_optical"


@pytest.fixture(scope="module")
def mapper(probe: Probe, ros_env: dict[str, str], tmp_path_factory: pytest.TempPathFactory) -> Iterator[MapperHarness]:
    log = tmp_path_factory.mktemp("mapper") / "mapper.log"
    process = NodeProcess(python_module("byenc_ros.nodes.mapper_node", *QUIET_PARAMETERS), ros_env, log)
    try:
        harness = MapperHarness(probe, process)
        harness.expect_good_frame_processed()
        yield harness
        assert process.interrupt() == 0, process.log()
    finally:
        stop_all([process])


def _nan_inf_depth(m: dict[str, Any]) -> None:
    depth = np.full((m["depth"].height, m["depth"].width), np.nan, np.float32)
    depth[::2] = np.inf
    m["depth"] = ros_message(image_message_fields(depth, "32FC1", stamp_to_ns(m["depth"].header.stamp),
                                                  m["depth"].header.frame_id))


def _replace_image(key: str, pixels: np.ndarray, encoding: str) -> Callable[[dict[str, Any]], None]:
    def mutate(m: dict[str, Any]) -> None:
        m[key] = ros_message(image_message_fields(pixels, encoding, stamp_to_ns(m[key].header.stamp),
                                                  m[key].header.frame_id))
    return mutate


def _set(path: str, value: Any) -> Callable[[dict[str, Any]], None]:
    def mutate(m: dict[str, Any]) -> None:
        *parents, name = path.split(".")
        target = m
        for part in parents:
            target = target[part] if isinstance(target, dict) else getattr(target, part)
        setattr(target, name, value)
    return mutate


BAD_FRAMES = {
    "unknown encoding": (_set("color.encoding", "yuv422"), "encoding 'yuv422'"),
    "image size mismatch": (_replace_image("depth", np.full((24, 32), 2000, np.uint16), "16UC1"),
                            "image sizes differ"),
    "NaN/inf depth": (_nan_inf_depth, "depth is invalid (NaN, inf or 0)"),
    "all-zero mask": (_replace_image("instances", np.zeros((48, 64), np.uint16), "16UC1"),
                      "instance mask is empty"),
    "empty mask image": (_replace_image("instances", np.zeros((0, 0), np.uint16), "16UC1"), "empty image"),
    "NaN pose": (_set("pose.pose.position.x", float("nan")), "pose contains NaN"),
    "non-unit quaternion": (_set("pose.pose.orientation.w", 2.0), "not unit length"),
    "all-zero K": (_set("camera_info.k", np.zeros(9)), "camera_info K is zero"),
}


@pytest.mark.parametrize("case", BAD_FRAMES)
def test_bad_frame_is_warned_about_and_the_next_good_frame_is_mapped(mapper: MapperHarness, case: str):
    mutate, text = BAD_FRAMES[case]
    messages = mapper.messages()
    mutate(messages)
    mapper.expect_warning(lambda: mapper.publish(messages), text)
    mapper.expect_good_frame_processed()


def test_missing_camera_info_is_named(mapper: MapperHarness):
    messages = mapper.messages()
    del messages["camera_info"]
    mapper.publish(messages)
    mapper.expect_warning(mapper.expect_good_frame_processed, "no camera_info")


def test_out_of_order_stamp_is_dropped(mapper: MapperHarness):
    old = frame_messages(plane_frame(0), "camera_optical", "map")  # long before the last mapped frame
    mapper.expect_warning(lambda: mapper.publish(old), "out-of-order stamp")
    mapper.expect_good_frame_processed()


def test_frame_sent_twice_is_mapped_once(mapper: MapperHarness):
    messages = mapper.messages()
    stamp_ns = stamp_to_ns(messages["color"].header.stamp)
    mapper.publish(messages)
    mapper.probe.wait_until(lambda: any(stamp_to_ns(c.header.stamp) == stamp_ns for c in mapper.clouds),
                            TIMEOUT_S, "the first copy to be mapped")
    mapper.expect_warning(lambda: mapper.publish(messages), "duplicate stamp")
    mapper.expect_good_frame_processed()
    assert sum(stamp_to_ns(c.header.stamp) == stamp_ns for c in mapper.clouds) == 1


def test_duplicate_message_while_waiting_for_the_frame(mapper: MapperHarness):
    messages = mapper.messages()
    mapper.publishers["color"].publish(messages["color"])
    mapper.expect_warning(lambda: mapper.publishers["color"].publish(messages["color"]), "color: duplicate stamp")
    mapper.publish({key: m for key, m in messages.items() if key != "color"})
    mapper.expect_good_frame_processed()


def test_warnings_are_throttled_per_kind(mapper: MapperHarness):
    before = len(mapper.warnings())
    for _ in range(3):
        messages = mapper.messages()
        messages["camera_info"].width = 10
        mapper.publish(messages)
    mapper.expect_good_frame_processed()  # processed in order, so all three bad frames were handled
    new = [w for w in mapper.warnings()[before:] if "camera_info is 10x48" in w]
    assert len(new) == 1, mapper.warnings()[before:]


def test_sigterm_shuts_a_node_down_as_ctrl_c_does(probe: Probe, ros_env: dict[str, str], tmp_path: Path):
    """What a supervisor sends (systemd, the pipeline whose parent died): exit 0 after the node's own clean-up,
    which says what it mapped."""
    process = NodeProcess(python_module("byenc_ros.nodes.mapper_node", *QUIET_PARAMETERS, "-r", "__ns:=/terminated"),
                          ros_env, tmp_path / "mapper.log")
    try:
        probe.wait_until(lambda: probe.node.count_publishers("/terminated/byenc/observations"), TIMEOUT_S,
                         f"the terminated mapper's observations publisher\n{process.log()}")
        process.process.send_signal(signal.SIGTERM)
        assert process.wait(TIMEOUT_S) == 0, process.log()
        assert "/terminated/mapper: 0 frames mapped" in process.log()
    finally:
        stop_all([process])


# ---------------------------------------------------------------- encoder and association


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return untrained_model_dir(tmp_path_factory.mktemp("model"), REFERENCE_IDS)


def _node(module: str, name: str, env: dict[str, str], model_dir: Path, tmp: Path, *extra: str) -> NodeProcess:
    command = python_module(module, "-p", f"model_dir:={model_dir}", "-p", "device:=cpu", *QUIET_PARAMETERS,
                            *extra)
    return NodeProcess(command, env, tmp / f"{name}.log")


@pytest.fixture(scope="module")
def encoder(probe: Probe, ros_env: dict[str, str], model_dir: Path, tmp_path_factory: pytest.TempPathFactory
            ) -> Iterator[Harness]:
    process = _node("byenc_ros.nodes.encoder_node", "encoder", ros_env, model_dir,
                    tmp_path_factory.mktemp("encoder"))
    try:
        harness = Harness(probe, process, "encoder")
        harness.publisher = probe.node.create_publisher(PointCloud2, "/byenc/observations", reliable_qos(50))
        harness.votes = probe.record(String, "/byenc/votes", reliable_qos(50))
        harness.wait_for_subscribers([harness.publisher])
        yield harness
        assert process.interrupt() == 0, process.log()
    finally:
        stop_all([process])


def good_observations(index: int) -> PointCloud2:
    frame = plane_frame(index)
    observations = InstanceMap(MapConfig(keep_observations=False)).integrate(frame)
    return cloud_message(*observation_cloud(observations, frame.T_world_cam), frame.stamp_ns, "camera_optical")


def test_encoder_rejects_bad_clouds_and_keeps_encoding(encoder: Harness):
    good = good_observations(1000)
    lacking = PointCloud2(header=good.header, height=1, width=good.width, point_step=good.point_step,
                          row_step=good.row_step, fields=[f for f in good.fields if f.name != "instance_id"],
                          data=good.data)
    encoder.expect_warning(lambda: encoder.publisher.publish(lacking), "lacks fields ['instance_id']")
    nan = good_observations(1001)
    points = np.frombuffer(nan.data, np.float32).reshape(-1, 5).copy()
    points[:, :3] = np.nan
    nan.data = points.view(np.uint8).reshape(-1).tobytes()
    encoder.expect_warning(lambda: encoder.publisher.publish(nan), "no finite points")
    truncated = good_observations(1002)
    truncated.data = truncated.data[: len(truncated.data) // 2]
    encoder.expect_warning(lambda: encoder.publisher.publish(truncated), "point cloud data has")
    good = good_observations(1003)
    encoder.publisher.publish(good)
    stamp = {"sec": good.header.stamp.sec, "nanosec": good.header.stamp.nanosec}
    votes = encoder.probe.wait_until(
        lambda: [p for p in (json.loads(v.data) for v in encoder.votes) if p["stamp"] == stamp],
        TIMEOUT_S, f"votes of the good cloud\n{encoder.process.log()}")[0]
    assert sorted(o["new_id"] for o in votes["observations"]) == [7, 300]
    assert all(set(o["reference_ids"]) <= set(REFERENCE_IDS) for o in votes["observations"])


@pytest.fixture(scope="module")
def association(probe: Probe, ros_env: dict[str, str], model_dir: Path, tmp_path_factory: pytest.TempPathFactory
                ) -> Iterator[Harness]:
    process = _node("byenc_ros.nodes.association_node", "association", ros_env, model_dir,
                    tmp_path_factory.mktemp("association"), "-p", "idle_timeout_s:=600.0", "-p",
                    f"votes_topic:={TEST_VOTES_TOPIC}")
    try:
        harness = Harness(probe, process, "association")
        harness.publisher = probe.node.create_publisher(String, TEST_VOTES_TOPIC, latched_qos(VOTES_HISTORY))
        harness.associations = probe.record(String, "/byenc/associations", latched_qos())
        harness.wait_for_subscribers([harness.publisher])
        yield harness
        assert process.interrupt() == 0, process.log()
    finally:
        stop_all([process])


def test_association_rejects_malformed_votes_and_keeps_counting(association: Harness):
    publish = association.publisher.publish
    association.expect_warning(lambda: publish(String(data="{not json")), "not valid JSON")
    association.expect_warning(lambda: publish(String(data=json.dumps({"schema": "byenc_ros/votes/1"}))),
                               "invalid votes payload")
    unknown = votes_payload(5, 0, 2, [40], np.array([[3, 4]]), np.array([[0.1, 0.2]]), [120])
    association.expect_warning(lambda: publish(String(data=json.dumps(unknown))), "reference ids [4]")
    good = votes_payload(6, 0, 2, [40, 41], np.array([[3, 9], [27, 27]]), np.array([[0.1, 0.2], [0.1, 0.3]]),
                         [120, 80])
    publish(String(data=json.dumps(good)))
    payload = association.probe.wait_until(
        lambda: [p for p in (json.loads(m.data) for m in association.associations) if p["stamp"]["sec"] == 6],
        TIMEOUT_S, f"associations after the good votes\n{association.process.log()}")[-1]
    assert not payload["final"] and payload["frames"] == 1
    by_id = {o["new_id"]: o for o in payload["objects"]}
    assert by_id[40]["votes"] == {"3": 1, "9": 1} and by_id[41]["votes"] == {"27": 2}
    assert by_id[41]["reference_id"] == 27


def test_finalize_service_publishes_the_final_assignment_and_markers(association: Harness, model_dir: Path):
    probe = association.probe
    markers = probe.record(MarkerArray, "/byenc/association_markers", latched_qos())
    instances = probe.node.create_publisher(PointCloud2, "/byenc/instances", latched_qos())
    rng = np.random.default_rng(1)
    centre = np.array([1.0, 2.0, 0.5])
    cloud = np.hstack([centre + rng.uniform(-0.05, 0.05, (300, 3)), rng.uniform(0, 1, (300, 3))])
    instances.publish(cloud_message(*instances_cloud({41: cloud.astype(np.float32)}), 0, "map"))
    probe.wait_until(lambda: any(m.ns == "labels" and m.id == 41 for a in markers for m in a.markers), TIMEOUT_S,
                     f"a marker label of new object 41\n{association.process.log()}")
    client = probe.node.create_client(Trigger, "/byenc/finalize")
    assert client.wait_for_service(timeout_sec=TIMEOUT_S)
    future = client.call_async(Trigger.Request())
    response = probe.wait_until(lambda: future.done() and future.result(), TIMEOUT_S, "the finalize response")
    assert response.success and response.message.startswith("final assignment of")
    final = probe.wait_until(
        lambda: [p for p in (json.loads(m.data) for m in association.associations) if p["final"]], TIMEOUT_S,
        "a final associations message")[-1]
    reference_id = {o["new_id"]: o["reference_id"] for o in final["objects"]}[41]
    assert reference_id in REFERENCE_IDS
    # the reference cubes lie metres away from object 41: the final message calls it moved, drawn as an arrow
    assert {o["new_id"]: o["status"] for o in final["objects"]}[41] == "moved"
    arrow = probe.wait_until(lambda: [m for m in markers[-1].markers if m.ns == "moves" and m.id == 41], TIMEOUT_S,
                             "the arrow marker of new object 41")[0]
    reference_centre = MemoryBank.load(model_dir / BANK_NAME).centroids[reference_id]
    np.testing.assert_allclose([arrow.points[0].x, arrow.points[0].y, arrow.points[0].z], reference_centre)
    np.testing.assert_allclose([arrow.points[1].x, arrow.points[1].y, arrow.points[1].z], centre, atol=0.01)


def test_reset_service_drops_the_tallies_and_the_journal_and_counting_starts_afresh(association: Harness):
    probe = association.probe
    journals = list(Path(association.process.env["ROS_HOME"], "byenc_ros").glob("*.votes.jsonl"))
    assert len(journals) == 1 and journals[0].read_text().count("byenc_ros/votes/1") >= 1  # the votes so far
    client = probe.node.create_client(Trigger, "/byenc/reset")
    assert client.wait_for_service(timeout_sec=TIMEOUT_S)
    future = client.call_async(Trigger.Request())
    response = probe.wait_until(lambda: future.done() and future.result(), TIMEOUT_S, "the reset response")
    assert response.success and response.message.startswith("dropped the tallies of")
    assert not journals[0].exists() and journals[0].with_name(journals[0].name + ".old").exists()
    votes = votes_payload(90, 0, 2, [7], np.array([[9, 9]]), np.array([[0.1, 0.2]]), [100])
    association.publisher.publish(String(data=json.dumps(votes)))
    payload = probe.wait_until(
        lambda: [p for p in (json.loads(m.data) for m in association.associations) if p["stamp"]["sec"] == 90],
        TIMEOUT_S, f"associations after the reset\n{association.process.log()}")[-1]
    assert payload["frames"] == 1 and [o["new_id"] for o in payload["objects"] if o["votes"]] == [7]
    assert journals[0].read_text().count("byenc_ros/votes/1") == 1  # a new journal, with this message only


@pytest.mark.parametrize("next_sec, frames", [(12, 3), (5000, 1)], ids=["the trial goes on", "another trial"])
def test_a_restarted_association_node_resumes_its_journal_only_while_the_trial_goes_on(
        probe: Probe, ros_env: dict[str, str], model_dir: Path, tmp_path: Path, next_sec: int, frames: int):
    state, namespace = tmp_path / "state", f"/resume_{next_sec}"
    journal = VotesJournal(state / f"resume_{next_sec}.resumed_association.votes.jsonl",  # the node's full name
                           model_key(model_dir / BANK_NAME))
    for sec in (10, 11):  # what a node killed after two frames left
        journal.append(json.dumps(votes_payload(sec, 0, 2, [7], np.array([[9, 9]]), np.array([[0.1, 0.2]]), [100])),
                       sec * 10**9)
    process = _node("byenc_ros.nodes.association_node", "resumed_association", ros_env, model_dir, tmp_path,
                    "-r", "__node:=resumed_association", "-r", f"__ns:={namespace}", "-p", f"state_dir:={state}",
                    "-p", "idle_timeout_s:=600.0")
    try:
        harness = Harness(probe, process, "resumed_association")
        publisher = probe.node.create_publisher(String, f"{namespace}/byenc/votes", latched_qos(VOTES_HISTORY))
        associations = probe.record(String, f"{namespace}/byenc/associations", latched_qos())
        harness.wait_for_subscribers([publisher])
        votes = votes_payload(next_sec, 0, 2, [7], np.array([[27, 9]]), np.array([[0.1, 0.2]]), [100])
        publisher.publish(String(data=json.dumps(votes)))
        payload = probe.wait_until(
            lambda: [p for p in (json.loads(m.data) for m in associations) if p["stamp"]["sec"] == next_sec],
            TIMEOUT_S, f"associations after the votes\n{process.log()}")[-1]
        assert payload["frames"] == frames, process.log()
        assert ("resumed 2 frames" in process.log()) and (("do not continue" in process.log()) == (frames == 1))
        assert process.interrupt() == 0, process.log()
    finally:
        stop_all([process])


def test_a_fresh_association_node_does_not_count_votes_published_before_it_started(
        probe: Probe, ros_env: dict[str, str], model_dir: Path, tmp_path: Path):
    namespace = "/fresh_start"
    publisher = probe.node.create_publisher(String, f"{namespace}/byenc/votes", latched_qos(VOTES_HISTORY))
    for sec in (20, 21):  # an earlier run's votes, still in the (encoder's) transient-local history
        publisher.publish(String(data=json.dumps(votes_payload(sec, 0, 2, [7], np.array([[9, 9]]),
                                                               np.array([[0.1, 0.2]]), [100]))))
    process = _node("byenc_ros.nodes.association_node", "fresh_association", ros_env, model_dir, tmp_path,
                    "-r", "__node:=fresh_association", "-r", f"__ns:={namespace}", "-p",
                    f"state_dir:={tmp_path / 'state'}", "-p", "idle_timeout_s:=600.0")
    try:
        harness = Harness(probe, process, "fresh_association")
        associations = probe.record(String, f"{namespace}/byenc/associations", latched_qos())
        harness.wait_for_subscribers([publisher])
        publisher.publish(String(data=json.dumps(votes_payload(30, 0, 2, [8], np.array([[27, 27]]),
                                                               np.array([[0.1, 0.2]]), [100]))))
        payload = probe.wait_until(
            lambda: [p for p in (json.loads(m.data) for m in associations) if p["stamp"]["sec"] == 30],
            TIMEOUT_S, f"associations after the new votes\n{process.log()}")[-1]
        assert payload["frames"] == 1 and [o["new_id"] for o in payload["objects"] if o["votes"]] == [8]
        assert process.interrupt() == 0, process.log()
    finally:
        stop_all([process])


CANNOT_START = [
    ("encoder_node", [], "encoder: parameter model_dir is not set"),
    ("encoder_node", ["model_dir:=/nonexistent/model"], "encoder: cannot load model_dir /nonexistent/model"),
    ("association_node", ["model_dir:=MODEL", "method:=bye+nothing"], "method 'bye+nothing' is not one of bye,"),
    ("association_node", ["model_dir:=MODEL", "publish_rate_hz:=0"],
     "association: parameter publish_rate_hz 0 is outside its range [0.1, 1000.0]"),
    ("encoder_node", ["model_dir:=MODEL", "k:=-3"], "encoder: parameter k -3 is outside its range [1, 1000]"),
    ("mapper_node", ["input_qos_depth:=0"], "mapper: parameter input_qos_depth 0 is outside its range [1, 1000]"),
    ("mapper_node", ["sync_slop_s:=fast"], "mapper: parameter sync_slop_s 'fast' is a str, expected a float"),
    ("mapper_node", ["pose_source:=tf"], "mapper: parameter pose_source 'tf' is not one of pose, odometry"),
    ("mapper_node", ["camera_in_base:=[1.0, 2.0]"], "parameter camera_in_base [1.0, 2.0] has 2 numbers, expected 7"),
    ("mapper_node", ["pose_source:=odometry", "camera_in_base:=[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 2.0]"],
     "mapper: parameter camera_in_base: camera_in_base quaternion is not unit length (norm 2.0000)"),
    ("association_node", ["model_dir:=MODEL", "method:=bye+clip", "clip_weights:=/nonexistent/clip.bin"],
     "CLIP checkpoint /nonexistent/clip.bin does not exist"),
]


@pytest.fixture(scope="module")
def cannot_start(model_dir: Path, ros_env: dict[str, str]) -> Iterator[list[subprocess.Popen]]:
    """Every node of CANNOT_START started at once (each run is mostly interpreter and torch start-up)."""
    processes = [subprocess.Popen(python_module(f"byenc_ros.nodes.{module}", *(
        a for p in parameters for a in ("-p", p.replace("MODEL", str(model_dir))))), env=ros_env,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for module, parameters, _ in CANNOT_START]
    yield processes
    for process in processes:
        process.kill()
        process.communicate()


@pytest.mark.parametrize("case", range(len(CANNOT_START)), ids=lambda case: CANNOT_START[case][2])
def test_a_node_that_cannot_start_says_why_and_exits_1(case: int, cannot_start: list[subprocess.Popen]):
    stdout, stderr = cannot_start[case].communicate(timeout=120)
    assert cannot_start[case].returncode == 1
    output = stderr + stdout
    assert CANNOT_START[case][2] in output
    assert "Traceback" not in output and len([line for line in output.splitlines() if "FATAL" in line]) == 1, output
