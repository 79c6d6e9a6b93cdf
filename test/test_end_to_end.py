"""Issue 4 §2, real processes over real DDS: simulate -> trainer -> the installed node executables (separate
processes, or `pipeline`, or separate processes with the shipped parameters in a namespace with a remapped input)
-> `play` the new trial -> a separate `listen` subscriber process.

Asserts: running updates arrive during the replay with growing tallies, a final message arrives, its assignment
is the one `evaluate` writes for the same bag and model (every frame counted: nothing dropped), a subscriber that
joins afterwards still gets it, and every topic lives in the run's namespace.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import yaml
from ros_helpers import NodeProcess, PrivateHosts, Probe, environment, installed, ros_environment, stop_all

from byenc_ros.association import Assignment
from byenc_ros.bag_io import TrialReader
from byenc_ros.cli import evaluate, trainer
from byenc_ros.offline import associate_trial, trial_changes, trial_registrations
from byenc_ros.scene_model import SceneModel
from byenc_ros.sim.simulator import simulate

pytestmark = pytest.mark.slow

TINY_TRAINING = {"arch": "pointnet", "encoder": {"point_widths": [32, 64, 128], "global_widths": [64]},
                 "num_points": 64, "batch_size": 16, "max_iterations": 20, "val_every": 10, "progress": False,
                 "device": "cpu", "num_threads": 2}
IDLE_TIMEOUT_S = 5.0  # the shipped default; a final message mid-replay would need a 5 s stall
STARTUP_TIMEOUT_S = 90.0
TUNED = ("device:=cpu", f"idle_timeout_s:={IDLE_TIMEOUT_S}", "input_qos_depth:=100", "torch_threads:=1")


@dataclass(frozen=True)
class Setup:
    """How the live run starts: executables, parameter overrides beyond model_dir, the namespace of every process
    (`-r __ns:=`), and the pose topic (relative; anything but camera/pose is a `-r` remap of play and mapper)."""

    name: str
    executables: tuple[str, ...]
    overrides: tuple[str, ...]
    offset: int
    namespace: str = ""
    pose_topic: str = "camera/pose"
    rate: float = 1.0  # of play

    def ros_args(self) -> list[str]:
        remaps = ([f"__ns:={self.namespace}"] if self.namespace else []) + \
            ([f"camera/pose:={self.pose_topic}"] if self.pose_topic != "camera/pose" else [])
        return ["--ros-args", *(a for remap in remaps for a in ("-r", remap))]

    def topic(self, relative: str) -> str:
        return f"{self.namespace}/{relative}"


SETUPS = (
    Setup("separate", ("mapper", "encoder", "association"), TUNED, offset=29),
    Setup("pipeline", ("pipeline",), TUNED, offset=41),
    # the shipped parameters (input_qos_depth 10 ...), a whole robot's pipeline in /robot1, its pose topic remapped
    Setup("namespaced-defaults", ("mapper", "encoder", "association"), (), offset=53, namespace="/robot1",
          pose_topic="tracking/camera_pose"),
)


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("scene")
    simulate(out, 5, frames=50, width=160, height=120, num_objects=10, add=1, remove=2)
    return out


@pytest.fixture(scope="module")
def model(scene: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    work = tmp_path_factory.mktemp("model")
    config = work / "tiny.yaml"
    config.write_text(yaml.safe_dump(TINY_TRAINING))
    assert trainer.main(["--bag", str(scene / "reference"), "--out", str(work / "model"), "--config",
                         str(config), "--no-progress"]) == 0
    return work / "model"


@pytest.fixture(scope="module")
def offline(model: Path, scene: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    output = tmp_path_factory.mktemp("evaluate") / "associations.json"
    assert evaluate.main(["--model", str(model), "--bag", str(scene / "new"), "--device", "cpu",
                          "--output", str(output)]) == 0
    return json.loads(output.read_text())


@dataclass
class LiveRun:
    records: list[dict]  # {"received_ns", "payload"} of every update the listener got, in order
    logs: str  # of the nodes, for failure messages
    play_started_ns: int
    play_ended_ns: int
    late_final: dict
    topics: set[str]  # of the ROS graph while the nodes ran


def wait_for_graph(probe: Probe, expected: dict[str, str], processes: list[NodeProcess]) -> None:
    """Until every topic has a subscription by the named node (so no frame is published into the void)."""
    def ready() -> bool:
        exited = [p for p in processes if p.process.poll() is not None]
        if exited:
            raise AssertionError(f"{exited[0].command[-1]} exited early:\n{exited[0].log()}")
        return all(any(i.node_name == node for i in probe.node.get_subscriptions_info_by_topic(topic))
                   for topic, node in expected.items())
    probe.wait_until(ready, STARTUP_TIMEOUT_S,
                     lambda: f"the nodes to subscribe to {expected}\n" + "\n".join(p.log() for p in processes))


def run_live(install: Path, model: Path, scene: Path, work: Path, setup: Setup,
             during_play: Callable[[list[NodeProcess], Path], None] | None = None,
             hosts: PrivateHosts | None = None) -> LiveRun:
    """One live run; during_play(nodes, updates file), called once play has started, may kill and restart nodes
    (replacing them in the list). With hosts, each node runs on the host of its name, play and the listeners on
    host "player"."""
    env = ros_environment(setup.offset, source_tree=False) if hosts is None else hosts.environment(setup.offset)

    def on(host: str, command: list[str]) -> list[str]:
        return command if hosts is None else hosts.command(host, command)
    parameters = [*setup.ros_args(), "--params-file",
                  str(install / "byenc_ros" / "share" / "byenc_ros" / "config" / "byenc.yaml"),
                  *(a for value in (f"model_dir:={model}", *setup.overrides) for a in ("-p", value))]
    nodes = [NodeProcess(on(name, installed(install, name, *parameters)), env, work / f"{name}.log")
             for name in setup.executables]
    record = work / "updates.jsonl"
    listener = NodeProcess(on("player", installed(install, "listen", "--record", str(record), "--output",
                                                  str(work / "final.json"), "--timeout", "180", *setup.ros_args())),
                           env, work / "listen.log")
    processes = [*nodes, listener]
    downstream = [setup.topic(t) for t in ("byenc/observations", "byenc/votes", "byenc/associations")]
    try:
        topics: set[str] = set()  # of the graph, seen from here (not from private hosts)
        if hosts is None:
            with environment(env):
                probe = Probe("graph_probe")
                try:
                    wait_for_graph(probe, {setup.topic(setup.pose_topic): "mapper", downstream[0]: "encoder",
                                           downstream[1]: "association", downstream[2]: "listen"}, processes)
                    topics = {name for name, _ in probe.node.get_topic_names_and_types()}
                finally:
                    probe.close()
        play_started_ns = time.time_ns()
        play = NodeProcess(on("player", installed(install, "play", "--bag", str(scene / "new"), "--wait-subscribers",
                                                  str(STARTUP_TIMEOUT_S), "--downstream", *downstream, "--linger",
                                                  "0.5", "--rate", str(setup.rate), *setup.ros_args())), env,
                           work / "play.log")
        processes.append(play)
        if during_play is not None:
            during_play(nodes, record)
            processes[:len(nodes)] = nodes
        assert play.wait(120) == 0, play.log()
        play_ended_ns = time.time_ns()
        assert listener.wait(60 + IDLE_TIMEOUT_S) == 0, listener.log() + "\n".join(n.log() for n in nodes)
        late = NodeProcess(on("player", installed(install, "listen", "--output", str(work / "late.json"), "--timeout",
                                                  "30", *setup.ros_args())), env, work / "late.log")
        processes.append(late)
        assert late.wait(60) == 0, late.log()
        for node in nodes:
            assert node.interrupt() == 0, node.log()  # Ctrl-C shuts every node down cleanly
    finally:
        stop_all(processes)
    records = [json.loads(line) for line in record.read_text().splitlines()]
    logs = "\n".join(p.log() for p in (*nodes, play))
    return LiveRun(records, logs, play_started_ns, play_ended_ns, json.loads((work / "late.json").read_text()),
                   topics)


@pytest.fixture(scope="module", params=SETUPS, ids=lambda setup: setup.name)
def live(request: pytest.FixtureRequest, colcon_install: Path, model: Path, scene: Path, offline: dict,
         tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveRun]:
    setup: Setup = request.param
    yield run_live(colcon_install, model, scene, tmp_path_factory.mktemp(setup.name), setup)


def assignment(payload: dict) -> dict[int, int | None]:
    return {item["new_id"]: item["reference_id"] for item in payload["objects"]}


def test_running_updates_arrive_during_replay_with_growing_tallies(live: LiveRun):
    running = [r for r in live.records if not r["payload"]["final"]]
    during = [r for r in running if live.play_started_ns <= r["received_ns"] <= live.play_ended_ns]
    assert len(during) >= 3, [r["received_ns"] for r in running]
    totals = [sum(o["observations"] for o in r["payload"]["objects"]) for r in running]
    votes = [sum(sum(o["votes"].values()) for o in r["payload"]["objects"]) for r in running]
    assert totals == sorted(totals) and totals[-1] > totals[0]
    assert votes == sorted(votes) and votes[-1] > votes[0]
    frames = [r["payload"]["frames"] for r in running]
    assert frames == sorted(frames)


def test_final_assignment_equals_the_offline_evaluation(live: LiveRun, offline: dict):
    final = live.records[-1]["payload"]
    assert final["final"] and [r["payload"]["final"] for r in live.records].count(True) == 1
    assert final["method"] == offline["method"]
    assert final["frames"] == 50, live.logs  # every frame of the new trial went through the pipeline
    assert final["frames_dropped"] == 0
    assert final["stamp"] == offline["stamp"]
    assert assignment(final) == assignment(offline)
    assert {o["new_id"]: o["observations"] for o in final["objects"]} == \
        {o["new_id"]: o["observations"] for o in offline["objects"]}
    assert final["unmatched_reference_ids"] == offline["unmatched_reference_ids"]
    # the open-world fields, from the same core function: statuses and sets exactly, geometry up to float32 clouds
    for key in ("removed_reference_ids", "unseen_reference_ids"):
        assert final[key] == offline[key], key
    live_objects, offline_objects = ({o["new_id"]: o for o in p["objects"]} for p in (final, offline))
    for new_id, expected in offline_objects.items():
        got = live_objects[new_id]
        assert (got["status"], got["moved"], got["hidden_in_reference"]) == \
            (expected["status"], expected["moved"], expected["hidden_in_reference"]), new_id
        for key in ("position", "reference_position"):
            assert (got[key] is None) == (expected[key] is None), (new_id, key)
            if expected[key] is not None:
                np.testing.assert_allclose(got[key], expected[key], atol=1e-3)
        if expected["transform"] is not None:
            np.testing.assert_allclose(got["transform"]["translation"], expected["transform"]["translation"],
                                       atol=0.01)
    assert len(final["objects"]) >= 3 and any(o["reference_id"] is not None for o in final["objects"])


def test_a_subscriber_joining_after_the_final_message_receives_it(live: LiveRun):
    assert live.late_final == live.records[-1]["payload"]


def test_topics_live_in_the_namespace_of_the_run(live: LiveRun, request: pytest.FixtureRequest):
    setup: Setup = request.node.callspec.params["live"]
    byenc = {t for t in live.topics if "/byenc/" in t}
    assert {setup.topic(f"byenc/{name}") for name in ("observations", "instances", "votes", "associations",
                                                      "association_markers")} <= byenc
    assert all(t.startswith(f"{setup.namespace}/byenc/") for t in byenc), byenc
    assert setup.topic(setup.pose_topic) in live.topics and setup.topic("camera/color/image_raw") in live.topics


def test_the_open_world_report_agrees_with_the_scene(offline: dict, scene: Path, model: Path):
    """The simulated scene adds one object and removes two (one of them seen in the reference trial). Given the
    true assignment, the report on the rendered trial finds the removed object and every move; the evaluator's
    own report (tiny model: too small a bank for novelty, so closed world) never calls a present object removed,
    and its correctly matched objects are moved exactly when they moved; it finds no object where the reference
    trial saw something no mask claimed that the reference trial did show."""
    gt = json.loads((scene / "gt.json").read_text())
    scene_model = SceneModel.load(model, "cpu")
    trial = associate_trial(scene_model, TrialReader(scene / "new"))
    matches = {o["new_id"]: o["reference_id"] for o in gt["objects"]}
    references = tuple(sorted(scene_model.bank.reference_ids))
    truth = Assignment(trial.state.new_ids, references, np.zeros((0, 0)), matches,
                       tuple(n for n in trial.state.new_ids if n not in matches),
                       tuple(r for r in references if r not in matches.values()))
    changes = trial_changes(trial, truth, trial_registrations(trial, scene_model.reference_clouds))
    assert gt["removed"] and set(changes.removed_reference_ids) == set(gt["removed"])
    assert all(changes.objects[o["new_id"]].moved == o["moved"] for o in gt["objects"])
    assert not set(offline["removed_reference_ids"]) & set(matches.values())
    status = {o["new_id"]: (o["reference_id"], o["moved"]) for o in offline["objects"]}
    matched = [o for o in gt["objects"] if status[o["new_id"]][0] == o["reference_id"]]
    assert len(matched) >= 3 and all(status[o["new_id"]][1] == o["moved"] for o in matched)
    # the trainer kept a coarse view of every reference frame; an instance found where the reference trial saw
    # something no mask claimed is one that trial never showed
    assert scene_model.reference_views is not None and len(scene_model.reference_views) == 50
    assert {o["new_id"] for o in offline["objects"] if o["hidden_in_reference"]} <= set(gt["hidden_in_reference"])


def kill_and_restart(name: str, after_frames: int, offset: int) -> Callable[[list[NodeProcess], Path], None]:
    """A during_play hook: once the listener has seen `after_frames` frames counted, kill -9 the node `name` (no
    clean-up of any kind) and start it again with the same command line."""
    def crash(nodes: list[NodeProcess], record: Path) -> None:
        def counted() -> int:
            lines = record.read_text().splitlines() if record.exists() else []
            return max((json.loads(line)["payload"]["frames"] for line in lines), default=0)
        deadline = time.monotonic() + 60
        while counted() < after_frames:
            assert time.monotonic() < deadline, f"{after_frames} frames were never counted"
            time.sleep(0.02)
        index = next(i for i, n in enumerate(nodes) if f"/lib/byenc_ros/{name} " in n.command[-1])
        killed = nodes[index]
        killed.process.kill()
        killed.wait(10)
        nodes[index] = NodeProcess(killed.command, ros_environment(offset, source_tree=False),
                                   killed.log_path.with_name(f"{name}-restarted.log"))
    return crash


def test_an_association_node_killed_mid_trial_resumes_and_ends_with_the_uninterrupted_result(
        colcon_install: Path, model: Path, scene: Path, offline: dict, tmp_path: Path):
    # the encoder keeps the last 30 votes: enough for the frames sent while the association node was down, too
    # few for the trial (50): the first ones come back from the journal only
    setup = Setup("restarted", ("mapper", "encoder", "association"), (*TUNED, "votes_history:=30"), offset=71)
    live = run_live(colcon_install, model, scene, tmp_path, setup, kill_and_restart("association", 20, setup.offset))
    resumed = [line for line in (tmp_path / "association-restarted.log").read_text().splitlines() if "resumed" in line]
    assert resumed and 20 <= int(resumed[0].split("resumed ")[1].split()[0]) < 50, resumed  # it did crash mid-trial
    final = live.records[-1]["payload"]
    assert final["final"] and final["frames"] == offline["frames"] == 50, live.logs
    assert final["stamp"] == offline["stamp"]
    assert assignment(final) == assignment(offline)
    assert [(o["new_id"], o["votes"], o["observations"]) for o in final["objects"]] == \
        [(o["new_id"], o["votes"], o["observations"]) for o in offline["objects"]]


def test_nodes_on_three_hosts_and_play_on_a_fourth_give_the_offline_assignment(
        colcon_install: Path, model: Path, scene: Path, offline: dict, tmp_path: Path):
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root")
    setup = Setup("hosts", ("mapper", "encoder", "association"), TUNED, offset=79)
    hosts = PrivateHosts(("mapper", "encoder", "association", "player"), tmp_path)
    try:
        live = run_live(colcon_install, model, scene, tmp_path, setup, hosts=hosts)
    finally:
        hosts.close()
    assert not any(netns in subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
                   for netns in (*hosts.netns.values(), hosts.hub))  # removed afterwards
    final = live.records[-1]["payload"]
    assert final["final"] and final["frames"] == offline["frames"] == 50, live.logs
    assert assignment(final) == assignment(offline)
    assert [(o["new_id"], o["votes"], o["observations"]) for o in final["objects"]] == \
        [(o["new_id"], o["votes"], o["observations"]) for o in offline["objects"]]


@pytest.mark.parametrize("rate, input_depth", [(3.0, 10), (100.0, 1)], ids=["3x", "100x, input depth 1"])
def test_a_replay_faster_than_the_nodes_counts_every_frame_it_did_not_vote_on(
        colcon_install: Path, model: Path, scene: Path, tmp_path: Path, rate: float, input_depth: int):
    setup = Setup(f"{rate}x", ("mapper", "encoder", "association"), ("device:=cpu", f"input_qos_depth:={input_depth}"),
                  offset=83, rate=rate)
    live = run_live(colcon_install, model, scene, tmp_path, setup)  # finishes: nothing crashed or hung
    final = live.records[-1]["payload"]
    assert final["final"], live.logs
    if rate == 3.0:
        assert final["frames"] + final["frames_dropped"] == 50, live.logs
    else:  # one message kept per input topic at 100x: frames are lost, and counted, but for any lost before the
        # first frame that arrived (no stamp tells of them): the mapper's summary says which that was
        assert final["frames_dropped"] > 0, live.logs
        span = re.search(r"frames seen \(([0-9.]+)-([0-9.]+) s\)", live.logs)
        stamps = np.array([frame.stamp_ns for frame in TrialReader(scene / "new")]) / 1e9
        within = int(((stamps >= float(span[1]) - 0.01) & (stamps <= float(span[2]) + 0.01)).sum())
        assert final["frames"] + final["frames_dropped"] == within, live.logs


def test_an_encoder_killed_mid_trial_comes_back_and_the_frames_it_missed_are_reported_dropped(
        colcon_install: Path, model: Path, scene: Path, tmp_path: Path):
    # at a third of the speed (15 s): the restarted encoder (torch, the model: 3-5 s alone, more under the whole
    # suite's load: at half speed it once voted on none of the 8 s of frames left after the kill) is back before
    # the trial ends; the association waits 20 s for votes, more than the outage (over 5 s once under CI load, and
    # a final message then ended the trial at the kill)
    setup = Setup("encoder-restarted", ("mapper", "encoder", "association"), (*TUNED, "idle_timeout_s:=20.0"),
                  offset=89, rate=1 / 3)
    live = run_live(colcon_install, model, scene, tmp_path, setup, kill_and_restart("encoder", 10, setup.offset))
    final = live.records[-1]["payload"]
    assert final["final"] and final["frames_dropped"] > 0, live.logs  # the encoder holds no state: frames lost
    assert final["frames"] + final["frames_dropped"] == 50, live.logs
    assert final["frames"] > 10, live.logs  # and it voted again once it was back
