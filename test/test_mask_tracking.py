"""Per-frame segmenter labels -> trial-consistent instances (byenc_ros.mask_tracking and InstanceMap per_frame):
relabelled, split, merged and missed masks, an object first seen from two sides, ghosts."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import plane_frame

from byenc_ros.association import AssociationState
from byenc_ros.cli import evaluate, trainer
from byenc_ros.frames import Frame
from byenc_ros.mapping import InstanceMap, MapConfig
from byenc_ros.mask_tracking import MaskTracker
from byenc_ros.sim.simulator import Segmenter, simulate

RNG = np.random.default_rng(3)


def box_points(centre: tuple[float, float, float], half: float = 0.05, count: int = 400) -> np.ndarray:
    """(count, 3) points filling a cube (a mask's back-projection, as voxels see it)."""
    return RNG.uniform(-half, half, (count, 3)) + np.asarray(centre)


def test_relabelled_split_and_missed_masks_keep_their_objects_and_a_merged_mask_is_skipped():
    tracker = MaskTracker()
    a, b = (0.0, 0.0, 0.0), (0.5, 0.0, 0.0)
    first = tracker.assign({17: box_points(a), 4: box_points(b)})
    assert sorted(first.values()) == [1, 2]
    again = tracker.assign({900: box_points(b), 33: box_points(a)})  # new labels, same objects
    assert again == {900: first[4], 33: first[17]}
    left, right = box_points(a), box_points(a)
    split = tracker.assign({5: left[left[:, 0] < 0], 6: right[right[:, 0] >= 0]})  # a cut in two
    assert split == {5: first[17], 6: first[17]}
    assert tracker.assign({8: box_points(b)}) == {8: first[4]}  # a missed (absent) mask changes nothing
    assert tracker.assign({2: np.vstack([box_points(a), box_points(b)])}) == {}  # both objects in one mask
    assert tracker.skipped_merged_masks == 1
    assert tracker.assign({3: box_points((2.0, 0.0, 0.0))}) == {3: 3}  # elsewhere: a new object


def test_an_object_first_seen_from_two_sides_becomes_one_instance_once_the_views_meet():
    tracker = MaskTracker()
    front = tracker.assign({1: box_points((0.0, -0.06, 0.0), half=0.03)})[1]
    back = tracker.assign({1: box_points((0.0, 0.06, 0.0), half=0.03)})[1]
    assert front != back  # the two views share no voxel yet
    whole = tracker.assign({9: box_points((0.0, 0.0, 0.0), half=0.09, count=3000)})[9]
    # the whole view overlaps neither half enough to join it: a third instance, then all three are one
    assert whole == front and tracker.resolve(back) == front and set(tracker.merges().values()) == {front}
    assert len(tracker.merges()) == 2


def test_instances_a_frame_showed_apart_are_never_merged():
    tracker = MaskTracker()
    apart = tracker.assign({1: box_points((0.0, 0.0, 0.0)), 2: box_points((0.5, 0.0, 0.0))})
    spanning = np.vstack([box_points((x, 0.0, 0.0), count=400) for x in np.arange(0.0, 0.55, 0.05)])
    tracker.assign({7: spanning})  # one view over both (a bad mask) overlaps each of them heavily
    assert tracker.resolve(apart[1]) != tracker.resolve(apart[2])


def test_a_merged_mask_met_before_its_second_object_does_not_fuse_the_two():
    tracker = MaskTracker()
    a, b = (0.0, 0.0, 0.0), (0.12, 0.0, 0.0)
    first = tracker.assign({1: box_points(a)})[1]
    # A and the still unknown B in one mask: A holds enough of it to take it, B's voxels come in once
    assert tracker.assign({4: np.vstack([box_points(a), box_points(b)])}) == {4: first}
    apart = tracker.assign({8: box_points(a), 9: box_points(b)})
    assert apart[8] == first and apart[9] != first  # B's own mask starts its own instance
    for _ in range(5):
        again = tracker.assign({2: box_points(b), 3: box_points(a)})
        assert again == {2: apart[9], 3: first}
    assert tracker.merges() == {}


def test_an_object_whose_voxels_touch_another_is_not_taken_for_a_merged_mask():
    tracker = MaskTracker()
    bowl, can = (0.0, 0.0, 0.0), (0.07, 0.0, 0.0)  # 3 cm of the can share the bowl's voxels
    ids = tracker.assign({1: box_points(bowl), 2: box_points(can)})
    for _ in range(3):
        assert tracker.assign({5: box_points(can)}) == {5: ids[2]}
        assert tracker.assign({6: box_points(bowl)}) == {6: ids[1]}
    assert tracker.skipped_merged_masks == 0


def wall_frames(index: int, labels: dict[int, int]) -> Frame:
    """plane_frame's two rectangles (ids 7 and 300) under other labels; a label 0 drops that mask."""
    frame = plane_frame(index)
    relabelled = np.zeros_like(frame.instances)
    for true_id, label in labels.items():
        relabelled[frame.instances == true_id] = label
    frame.instances = relabelled
    return frame


def test_a_per_frame_map_equals_the_consistent_one_and_leaves_ghosts_out():
    labels = [{7: 11, 300: 12}, {7: 5, 300: 99}, {7: 300, 300: 7}, {7: 1, 300: 0}, {7: 42, 300: 43},
              {7: 8, 300: 9}]  # frame 3 misses the mask of 300
    consistent = InstanceMap().integrate_all(
        wall_frames(i, {t: t if label else 0 for t, label in frame_labels.items()}) for i, frame_labels in
        enumerate(labels))
    tracked = InstanceMap(MapConfig(instance_ids="per_frame")).integrate_all(
        wall_frames(i, frame_labels) for i, frame_labels in enumerate(labels))
    assert len(tracked.instance_ids) == 2
    by_size = sorted(tracked.instance_ids, key=lambda i: len(tracked.instance_cloud(i)))
    for tracked_id, true_id in zip(by_size, sorted(consistent.instance_ids, key=lambda i: len(
            consistent.instance_cloud(i))), strict=True):
        np.testing.assert_array_equal(tracked.instance_cloud(tracked_id), consistent.instance_cloud(true_id))
    assert {o.instance_id for o in tracked.observations} == set(tracked.instance_ids)
    rows = tracked.resolved_mask_labels()
    assert len(rows) == 11 and {instance for _, _, instance in rows} == set(tracked.instance_ids)
    ghost = InstanceMap(MapConfig(instance_ids="per_frame"))
    ghost.integrate_all(wall_frames(i, {7: 3, 300: 4 if i == 0 else 0}) for i in range(4))  # 300 seen once
    assert len(ghost.instance_ids) == 1 and len(ghost.observations) == 4


def test_votes_of_two_instances_found_to_be_one_object_are_counted_together():
    state = AssociationState([1, 2])
    state.add_votes(5, [1, 1, 2], [0.1, 0.1, 0.2])
    state.add_votes(8, [1, 2, 2], [0.3, 0.3, 0.3])
    state.merge(8, 5)
    assert state.tally(5) == {1: 3, 2: 3} and state.observations(5) == 2 and state.new_ids == (5,)
    assert len(state.observation_distances(5)) == 2
    assert state.restricted([8]).new_ids == () and state.restricted([5]).tally(5) == {1: 3, 2: 3}


@pytest.fixture(scope="module")
def per_frame_scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("per_frame_scene")
    simulate(out, 13, frames=120, width=240, height=180, num_objects=10, add=0, remove=0,
             segmenter=Segmenter(per_frame_ids=True, missed_masks=0.1, split_masks=0.03, merge_masks=0.03))
    return out


@pytest.fixture(scope="module")
def per_frame_model(per_frame_scene: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    work = tmp_path_factory.mktemp("per_frame_model")
    config = work / "tiny.yaml"
    config.write_text(yaml.safe_dump({"arch": "pointnet", "encoder": {"point_widths": [32, 64, 128],
                                      "global_widths": [64]}, "num_points": 64, "batch_size": 16,
                                      "max_iterations": 30, "val_every": 10, "progress": False, "device": "cpu"}))
    assert trainer.main(["--bag", str(per_frame_scene / "reference"), "--out", str(work / "model"), "--config",
                         str(config), *PER_FRAME]) == 0
    return work / "model"


PER_FRAME = ["--instance-ids", "per_frame", "--no-progress"]


def test_the_per_frame_id_pipeline_trains_and_matches_objects_well_above_chance(
        per_frame_scene: Path, per_frame_model: Path, tmp_path: Path, capsys: pytest.CaptureFixture):
    gt = json.loads((per_frame_scene / "gt.json").read_text())
    assert gt["segmenter"]["per_frame_ids"] and gt["frame_labels"]["new"]
    assert (per_frame_model / "map" / "mask_labels.npz").exists()
    capsys.readouterr()
    report = tmp_path / "report.json"
    assert evaluate.main(["--model", str(per_frame_model), "--bag", str(per_frame_scene / "new"), "--gt",
                          str(per_frame_scene / "gt.json"), "--methods", "bye", "--device", "cpu", "--report",
                          str(report), "--chart", str(tmp_path / "chart.png"), *PER_FRAME]) == 0
    printed = capsys.readouterr().out
    for trial in ("reference", "new"):  # e.g. "new: 9 objects, 9 (100.0 %) as exactly one instance; ..."
        line = next(line for line in printed.splitlines() if line.strip().startswith(f"{trial}:"))
        objects, exactly_one = int(line.split()[1]), int(line.split()[3])
        assert objects >= 5 and exactly_one >= 0.8 * objects, line
    scores = json.loads(report.read_text())["PointNet bye"]
    assert scores["total"] >= 5 and scores["correct"] >= 0.6 * scores["total"]  # chance: about 1 / total


def test_live_nodes_on_per_frame_masks_give_the_offline_assignment(
        per_frame_scene: Path, per_frame_model: Path, colcon_install: Path, tmp_path: Path):
    from test_end_to_end import TUNED, Setup, assignment, run_live

    output = tmp_path / "offline.json"
    assert evaluate.main(["--model", str(per_frame_model), "--bag", str(per_frame_scene / "new"), "--device", "cpu",
                          "--output", str(output), *PER_FRAME]) == 0
    offline = json.loads(output.read_text())
    setup = Setup("per-frame", ("mapper", "encoder", "association"), (*TUNED, "instance_ids:=per_frame"), offset=67)
    (tmp_path / "live").mkdir()
    live = run_live(colcon_install, per_frame_model, per_frame_scene, tmp_path / "live", setup)
    final = live.records[-1]["payload"]
    assert final["final"] and final["frames"] == offline["frames"]
    assert assignment(final) == assignment(offline)
    assert [o["votes"] for o in final["objects"]] == [o["votes"] for o in offline["objects"]]
