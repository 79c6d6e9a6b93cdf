"""Simulator: determinism, ids, gt.json, scene changes, camera geometry and each realism option."""

from __future__ import annotations

import itertools
import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from byenc_ros.bag_io import TrialReader
from byenc_ros.cli.simulate import main as simulate_main
from byenc_ros.evaluation import GT_FORMAT
from byenc_ros.frames import Frame
from byenc_ros.sim.scene import (
    PALETTE,
    RANDOM_URDF_COUNT,
    ColourSource,
    DetailPart,
    ObjectFactory,
    SceneObject,
    generate_scene,
    named_assets,
    place_mesh,
    random_urdf_asset,
    read_mesh,
    world_vertices,
)
from byenc_ros.sim.simulator import (
    MIN_SEEN_PIXELS,
    TRIALS,
    Realism,
    SceneSimulator,
    Segmenter,
    SimConfig,
    body_motion,
    draw_lighting,
    simulate,
)
from byenc_ros.visibility import PlaceChecker, ReferenceViewRecorder, hidden_in_reference

SMALL = {"frames": 16, "width": 200, "height": 150, "num_objects": 12}
GT_TAGS = {"near_duplicate", "near_duplicate_part", "near_duplicate_scale", "thin", "occluded"}


def world_points(frame) -> tuple[np.ndarray, np.ndarray]:
    """World XYZ and instance id of every pixel with valid depth."""
    v, u = np.nonzero(frame.depth_m > 0)
    z = frame.depth_m[v, u].astype(np.float64)
    K, T = frame.K, frame.T_world_cam
    camera = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)
    return camera @ T[:3, :3].T + T[:3, 3], frame.instances[v, u]


@pytest.fixture(scope="module")
def simulated(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "scene"
    simulate(out, 11, add=2, remove=2, **SMALL)
    return out


@pytest.fixture(scope="module")
def gt(simulated: Path) -> dict:
    return json.loads((simulated / "gt.json").read_text())


@pytest.fixture(scope="module")
def bag_ids(simulated: Path) -> dict[str, dict[int, int]]:
    """Trial -> instance id -> largest mask (pixels) over the trial, read back from the bags."""
    largest: dict[str, dict[int, int]] = {}
    for trial in TRIALS:
        largest[trial] = {}
        for frame in TrialReader(simulated / trial):
            ids, counts = np.unique(frame.instances[frame.instances > 0], return_counts=True)
            for instance_id, count in zip(ids.tolist(), counts.tolist(), strict=True):
                largest[trial][instance_id] = max(largest[trial].get(instance_id, 0), count)
    return largest


def test_gt_json_format(gt: dict) -> None:
    assert set(gt) == {"format", "scene_seed", "objects", "added", "removed", "hidden_in_reference", "hidden_in_new",
                       "covered_in_reference", "covered_in_new"}
    assert gt["format"] == GT_FORMAT and gt["scene_seed"] == 11
    assert gt["objects"], "no object seen in both trials"
    for obj in gt["objects"]:
        assert {"new_id", "reference_id", "category", "moved", "reference_position", "new_position", "tags",
                "name", "symmetry_yaws_deg"} <= set(obj)
        assert obj["symmetry_yaws_deg"][0] == 0.0 and all(0 < y < 360 for y in obj["symmetry_yaws_deg"][1:])
        assert all(isinstance(obj[key], int) and 1 <= obj[key] <= 65535 for key in ("new_id", "reference_id"))
        assert isinstance(obj["moved"], bool) and isinstance(obj["category"], str)
        assert all(len(obj[key]) == 3 and all(isinstance(v, float) for v in obj[key])
                   for key in ("reference_position", "new_position"))
        assert set(obj["tags"]) <= GT_TAGS
    assert all(isinstance(i, int) for i in gt["added"] + gt["removed"])


def test_symmetry_of_real_meshes_from_their_surface() -> None:
    """gt's symmetry_yaws_deg: the yaws that map an object's mesh (and its detail part) onto itself."""
    assets = {asset.key: asset for asset in named_assets()}

    def symmetry(key: str, detail: DetailPart | None = None) -> tuple[float, ...]:
        asset = assets[key]
        placement = place_mesh(asset, asset.size_range[1])
        return SceneObject(key, asset, placement, (0.5, 0.5, 0.5), detail, ()).symmetry_yaws_deg

    assert symmetry("mug") == (0.0,)  # the handle
    assert symmetry("duck") == (0.0,)
    assert symmetry("jenga") == (0.0, 180.0)  # a long block
    assert symmetry("soccerball") == tuple(float(y) for y in range(0, 360, 5))  # any turn (texture not counted)
    assert symmetry("jenga", DetailPart((0.01, 0.01, 0.01), (0.05, 0.0, 0.02), (1.0, 0.0, 0.0))) == (0.0,)


def test_instance_ids_never_coincide_across_trials(gt: dict, bag_ids: dict[str, dict[int, int]]) -> None:
    assert bag_ids["reference"] and bag_ids["new"]
    assert not set(bag_ids["reference"]) & set(bag_ids["new"])
    assert all(obj["new_id"] != obj["reference_id"] for obj in gt["objects"])


def test_gt_labels_every_seen_id_once(gt: dict, bag_ids: dict[str, dict[int, int]]) -> None:
    seen = {trial: {i for i, n in bag_ids[trial].items() if n >= MIN_SEEN_PIXELS} for trial in TRIALS}
    reference_ids = [obj["reference_id"] for obj in gt["objects"]] + gt["removed"] + gt["hidden_in_new"]
    new_ids = [obj["new_id"] for obj in gt["objects"]] + gt["added"] + gt["hidden_in_reference"]
    assert len(set(reference_ids)) == len(reference_ids) and len(set(new_ids)) == len(new_ids)
    assert set(reference_ids) == seen["reference"]
    assert set(new_ids) == seen["new"]


def test_moved_objects_moved_and_others_stayed(gt: dict) -> None:
    moved = [obj for obj in gt["objects"] if obj["moved"]]
    assert moved and len(moved) < len(gt["objects"])
    for obj in gt["objects"]:
        shift = np.linalg.norm(np.subtract(obj["new_position"], obj["reference_position"]))
        assert shift > 0.1 if obj["moved"] else shift == 0.0


def test_added_and_removed_objects_are_labelled() -> None:
    config = SimConfig(5, frames=24, width=320, height=240, num_objects=10, add=3, remove=3,
                       realism=Realism.easy())
    with SceneSimulator(config) as simulator:
        for trial in TRIALS:
            for _ in simulator.frames(trial):
                pass
        gt = simulator.ground_truth()
        scene, ids, stats = simulator.scene, simulator.instance_ids, simulator.stats
    assert len(scene.added) == 3 and len(scene.removed) == 3
    seen_added = {ids["new"][i] for i in scene.added if stats["new"].max_pixels[i] >= MIN_SEEN_PIXELS}
    seen_removed = {ids["reference"][i] for i in scene.removed
                    if stats["reference"].max_pixels[i] >= MIN_SEEN_PIXELS}
    assert seen_added and seen_removed
    assert seen_added <= set(gt["added"]) and seen_removed <= set(gt["removed"])
    names = {obj["name"] for obj in gt["objects"]}
    assert not names & {scene.objects[i].name for i in scene.added | scene.removed}
    assert set(gt["added"]) == seen_added and set(gt["removed"]) == seen_removed  # hidden ones are apart
    hidden = {ids["new"][i] for i in range(len(scene.objects)) if i not in scene.added
              and stats["new"].max_pixels.get(i, 0) >= MIN_SEEN_PIXELS
              and stats["reference"].max_pixels.get(i, 0) < MIN_SEEN_PIXELS}
    assert set(gt["hidden_in_reference"]) == hidden


def test_covers_hide_an_object_in_one_trial_and_its_place_is_not_found_free() -> None:
    """One object under a cover in the new trial (it stayed), one in the reference: no mask shows them there, gt
    says which, and the place checks of the new trial find the covered object's old place not free while they
    find a removed object's old place free (clouds back-projected from the reference masks); the other way round,
    the coarse reference views find the object covered in the reference trial where the new trial shows it, and
    no other object of the new trial."""
    config = SimConfig(9, frames=40, width=320, height=240, num_objects=10, add=0, remove=1, cover=2,
                       realism=Realism.easy())
    with SceneSimulator(config) as simulator:
        frames = {trial: list(simulator.frames(trial)) for trial in TRIALS}
        gt = simulator.ground_truth()
        scene, ids = simulator.scene, simulator.instance_ids
    (hidden_new,), (hidden_reference,), (removed,) = scene.covers["new"], scene.covers["reference"], scene.removed
    assert hidden_new not in scene.moved and hidden_new in scene.poses["new"]
    assert gt["covered_in_new"] == [ids["reference"][hidden_new]] == gt["hidden_in_new"]
    assert gt["covered_in_reference"] == [ids["new"][hidden_reference]]
    assert ids["new"][hidden_reference] in gt["hidden_in_reference"]
    for trial, index in (("new", hidden_new), ("reference", hidden_reference)):
        assert not any((frame.instances == ids[trial][index]).any() for frame in frames[trial])
    clouds: dict[int, list[np.ndarray]] = {ids["reference"][i]: [] for i in (hidden_new, removed)}
    for frame in frames["reference"]:
        points, instance = world_points(frame)
        for reference_id, parts in clouds.items():
            parts.append(points[instance == reference_id])
    checker = PlaceChecker({i: np.vstack(parts) for i, parts in clouds.items()})
    for frame in frames["new"]:
        checker.update(frame)
    evidence = checker.evidence
    assert evidence.occupied[ids["reference"][hidden_new]] >= checker.config.min_free_frames  # looked at
    assert not evidence.removed(ids["reference"][hidden_new], checker.config)
    assert evidence.removed(ids["reference"][removed], checker.config)
    new_clouds: dict[int, list[np.ndarray]] = {}
    for frame in frames["new"]:
        points, instance = world_points(frame)
        for new_id in np.unique(instance[instance > 0]).tolist():
            new_clouds.setdefault(new_id, []).append(points[instance == new_id])
    views = ReferenceViewRecorder()
    for frame in frames["reference"]:
        views.add(frame)
    assert hidden_reference not in scene.moved  # seed 9: it stays where the cover hid it
    assert hidden_in_reference(views.views(), {i: np.vstack(parts) for i, parts in new_clouds.items()}) == \
        {ids["new"][hidden_reference]}


def test_gt_motion_carries_an_object_from_its_reference_pose_to_its_new_one() -> None:
    scene = generate_scene(np.random.default_rng(3), num_objects=12, move_fraction=1.0)
    for index in sorted(scene.moved)[:4]:
        obj, before, after = scene.objects[index], scene.poses["reference"][index], scene.poses["new"][index]
        motion = body_motion(before, after)
        yaw = np.radians(motion["yaw_deg"])
        R = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
        moved = world_vertices(obj, before) @ R.T + motion["translation"]
        np.testing.assert_allclose(moved, world_vertices(obj, after), atol=1e-4)


def test_same_seed_same_output(simulated: Path, gt: dict, tmp_path: Path) -> None:
    simulate(tmp_path / "again", 11, add=2, remove=2, **SMALL)
    assert json.loads((tmp_path / "again" / "gt.json").read_text()) == gt
    for trial in TRIALS:
        first, again = next(iter(TrialReader(simulated / trial))), next(iter(TrialReader(tmp_path / "again" / trial)))
        assert first.stamp_ns == again.stamp_ns
        for name in ("rgb", "depth_m", "instances", "K", "T_world_cam"):
            np.testing.assert_array_equal(getattr(first, name), getattr(again, name))
    other = SimConfig(12, **SMALL)
    with SceneSimulator(other) as simulator:
        assert not np.array_equal(next(simulator.frames("reference")).rgb, first.rgb)


def test_stamps_are_10_hz() -> None:
    with SceneSimulator(SimConfig(3, frames=3, width=64, height=48, num_objects=4)) as simulator:
        stamps = [frame.stamp_ns for frame in simulator.frames("new")]
    assert np.all(np.diff(stamps) == 100_000_000)


def test_back_projected_masks_land_on_their_objects() -> None:
    """Exact depth + K + optical-frame pose put every mask point inside its object's box, floor at z = 0."""
    with SceneSimulator(SimConfig(2, frames=6, width=320, height=240, realism=Realism.easy())) as simulator:
        poses = simulator.scene.poses["reference"]
        object_of = {instance_id: i for i, instance_id in simulator.instance_ids["reference"].items()}
        checked = 0
        for frame in simulator.frames("reference"):
            points, ids = world_points(frame)
            near_floor = np.abs(points[ids == 0, 2]) < 0.02  # floor, and the feet of legs and walls
            assert np.mean(np.abs(points[ids == 0, 2][near_floor]) < 1e-4) > 0.95
            for instance_id in np.unique(ids[ids > 0]):
                index = object_of[int(instance_id)]
                vertices = world_vertices(simulator.scene.objects[index], poses[index])
                mine = points[ids == instance_id]
                outside = np.maximum(vertices.min(axis=0) - mine, mine - vertices.max(axis=0)).max(axis=1)
                assert outside.max() < 0.002, simulator.scene.objects[index].name
                checked += 1
        assert checked > 20


def test_new_trial_follows_a_new_trajectory() -> None:
    with SceneSimulator(SimConfig(4, frames=10, width=64, height=48, num_objects=4)) as simulator:
        reference, new = (np.array([T[:3, 3] for T in simulator.trajectories[t]]) for t in TRIALS)
    assert np.linalg.norm(reference - new, axis=1).mean() > 0.5
    assert reference[:, 2].min() >= 0.8 and reference[:, 2].max() <= 1.6


def test_palette_colours() -> None:
    """Palette on: every colour is a jittered household colour; off: saturated hues; the scene is otherwise the same."""
    palette = np.array(list(PALETTE.values()))
    household, unique = (generate_scene(np.random.default_rng(0), 25, palette=on) for on in (True, False))
    assert [obj.name for obj in household.objects] == [obj.name for obj in unique.objects]
    assert household.poses == unique.poses

    def distance_to_palette(scene) -> np.ndarray:
        colours = np.array([obj.colour for obj in scene.objects])
        return np.abs(colours[:, None, :] - palette[None]).max(axis=2).min(axis=1)

    assert distance_to_palette(household).max() < 0.1
    assert np.median(distance_to_palette(unique)) > 0.15


def test_near_duplicate_groups_of_both_kinds() -> None:
    def groups(seed: int, near_duplicates: bool) -> list[list]:
        scene = generate_scene(np.random.default_rng(seed), 25, near_duplicates=near_duplicates)
        by_key: dict[str, list] = {}
        for obj in scene.objects:
            by_key.setdefault(obj.asset.key, []).append(obj)
        return [members for members in by_key.values() if len(members) > 1]

    found = [members for seed in range(4) for members in groups(seed, True)]
    kinds = {"near_duplicate_part": 0, "near_duplicate_scale": 0}
    for members in found:
        assert 2 <= len(members) <= 4
        assert len({obj.colour for obj in members}) == 1
        (kind,) = {tag for obj in members for tag in obj.tags if tag in kinds}
        kinds[kind] += 1
        assert all({"near_duplicate", kind} <= set(obj.tags) for obj in members)
        parts = [obj.detail for obj in members if obj.detail is not None]
        if kind == "near_duplicate_part":
            assert len({obj.placement.mesh_scale for obj in members}) == 1
            assert len(parts) == len(members) - 1
            assert len({part.colour for part in parts}) == 1
            assert len({part.half_extents for part in parts}) == len(parts), "copies must differ by the part's shape"
        else:
            assert parts == []
            scales = sorted(obj.placement.mesh_scale[0] for obj in members)
            steps = np.array(scales[1:]) / np.array(scales[:-1])
            assert np.all((steps > 1.15 - 1e-9) & (steps < 1.2 + 1e-9)), f"size steps {steps}"
    assert min(kinds.values()) > 0, kinds
    assert groups(1, False) == []


def floor_colour(simulator: SceneSimulator, trial: str) -> np.ndarray:
    pixels = []
    for frame in simulator.frames(trial):
        points, ids = world_points(frame)
        v, u = np.nonzero(frame.depth_m > 0)
        floor = (ids == 0) & (np.abs(points[:, 2]) < 0.005)
        pixels.append(frame.rgb[v[floor], u[floor]].astype(np.float64))
    return np.vstack(pixels).mean(axis=0)


def test_lighting_change_between_trials() -> None:
    ratios = {}
    for change in (True, False):
        config = SimConfig(6, frames=5, width=160, height=120, num_objects=8,
                           realism=replace(Realism.easy(), lighting_change=change))
        with SceneSimulator(config) as simulator:
            ratios[change] = floor_colour(simulator, "new") / floor_colour(simulator, "reference")
    assert np.abs(ratios[True] - 1).max() > 0.1
    assert np.abs(ratios[False] - 1).max() < 0.05


def test_unrelated_light_is_lower_harder_and_of_any_colour() -> None:
    rng = np.random.default_rng(0)
    lights = {kind: [draw_lighting(rng, kind) for _ in range(300)] for kind in ("changed", "unrelated")}
    elevation = {kind: np.degrees(np.arcsin([light.direction[2] for light in drawn])) for kind, drawn in lights.items()}
    assert elevation["changed"].min() > 45 and elevation["unrelated"].min() < 25
    assert max(light.ambient for light in lights["unrelated"]) < min(light.ambient for light in lights["changed"])
    assert {light.colour[0] == 1.0 for light in lights["unrelated"]} == {True, False}  # warm and cool
    assert all(light.colour[2] == 1.0 for light in lights["changed"])
    simulators = {}
    for unrelated in (False, True):
        config = SimConfig(6, frames=1, width=32, height=24, num_objects=4, realism=Realism(unrelated_light=unrelated))
        with SceneSimulator(config) as simulator:
            simulators[unrelated] = simulator.lighting
    assert simulators[False]["reference"] == simulators[True]["reference"]
    assert simulators[False]["new"] != simulators[True]["new"]


def first_frame(realism: Realism, **overrides) -> object:
    config = SimConfig(8, frames=1, width=240, height=180, num_objects=12, realism=realism, **overrides)
    with SceneSimulator(config) as simulator:
        return next(simulator.frames("reference"))


def test_depth_noise_grows_with_distance() -> None:
    sigma = 0.004
    exact = first_frame(Realism.easy())
    noisy = first_frame(replace(Realism.easy(), depth_noise=True), depth_noise=sigma)
    np.testing.assert_array_equal(exact.rgb, noisy.rgb)
    valid = exact.depth_m > 0
    z, error = exact.depth_m[valid], (noisy.depth_m - exact.depth_m)[valid]
    near, far = z < 1.5, z > 2.5
    assert near.sum() > 1000 and far.sum() > 1000
    assert np.std(error[far]) > 2 * np.std(error[near])
    assert np.std(error / z**2) == pytest.approx(sigma, rel=0.1)


def test_mask_noise_jitters_borders_only() -> None:
    exact, noisy = first_frame(Realism.easy()), first_frame(replace(Realism.easy(), mask_noise=True))
    changed = exact.instances != noisy.instances
    outline, band = np.zeros_like(changed), np.zeros_like(changed)
    for instance_id in np.unique(exact.instances[exact.instances > 0]):
        mask = exact.instances == instance_id
        outline |= mask & ~ndimage.binary_erosion(mask)
        band |= ndimage.binary_dilation(mask, iterations=4) & ~ndimage.binary_erosion(mask, iterations=4)
    assert changed.sum() > 0.3 * outline.sum()
    assert (noisy.instances > 0).sum() < (exact.instances > 0).sum()  # mostly erosion
    assert not (changed & ~band).any()


def test_random_urdfs_only_below_500() -> None:
    indices = []
    for seed in range(20):
        scene = generate_scene(np.random.default_rng(seed), add=3)
        indices += [int(obj.asset.key.rsplit("_", 1)[1]) for obj in scene.objects
                    if obj.asset.category == "random_urdf"]
    assert indices and max(indices) < RANDOM_URDF_COUNT == 500
    with pytest.raises(ValueError):
        random_urdf_asset(500)


def test_a_mesh_without_finite_vertices_is_never_drawn() -> None:
    assert not np.isfinite(read_mesh(random_urdf_asset(168).mesh)[0]).all()  # pybullet_data's broken mesh
    factory = ObjectFactory(np.random.default_rng(0), ColourSource(np.random.default_rng(1), palette=True))
    drawn = []
    with pytest.raises(IndexError):  # until every mesh is drawn
        while True:
            drawn.append(factory.next_asset().key)
    random_urdfs = {key for key in drawn if key.startswith("random_urdf_")}
    assert len(random_urdfs) == RANDOM_URDF_COUNT - 1 and "random_urdf_168" not in random_urdfs


def test_cli_writes_trials_and_refuses_to_overwrite(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    args = ["--out", str(tmp_path / "cli"), "--seed", "1", "--frames", "3", "--width", "96", "--height", "72",
            "--objects", "6", "--easy"]
    assert simulate_main(args) == 0
    printed = capsys.readouterr().out
    assert "reference: 3 frames" in printed and "gt.json" in printed
    assert sum(1 for _ in TrialReader(tmp_path / "cli" / "new")) == 3
    assert simulate_main(args) == 2


SEGMENTER_SEED = 7
SEGMENTER_SCENE = {"frames": 40, "width": 160, "height": 120, "num_objects": 12}
SEGMENTERS = {
    "plain": None,
    "default": Segmenter(),
    "per_frame_ids": Segmenter(per_frame_ids=True),
    "missed": Segmenter(missed_masks=0.3),
    "split": Segmenter(split_masks=0.5),
    "merge": Segmenter(merge_masks=0.5),
    "all": Segmenter(per_frame_ids=True, missed_masks=0.2, split_masks=0.3, merge_masks=0.5),
}


@dataclass(frozen=True)
class SegmentedRun:
    """A simulated trial pair (same seed and scene for every segmenter model) read back from disk."""

    path: Path
    gt: dict
    frames: dict[str, list[Frame]]

    def labels(self, trial: str, frame: Frame) -> dict[int, dict[int, int]]:
        """gt.json frame_labels of one frame: label -> true id -> pixels."""
        record = self.gt["frame_labels"][trial][str(frame.stamp_ns)]
        return {int(label): {int(i): n for i, n in parts.items()} for label, parts in record.items()}


@pytest.fixture(scope="module")
def segmented(tmp_path_factory: pytest.TempPathFactory) -> Callable[[str], SegmentedRun]:
    """Name in SEGMENTERS -> its run, simulated once per module."""
    runs: dict[str, SegmentedRun] = {}

    def run(name: str) -> SegmentedRun:
        if name not in runs:
            out = tmp_path_factory.mktemp("segmenter") / name
            simulate(out, SEGMENTER_SEED, segmenter=SEGMENTERS[name], **SEGMENTER_SCENE)
            runs[name] = SegmentedRun(out, json.loads((out / "gt.json").read_text()),
                                      {trial: list(TrialReader(out / trial)) for trial in TRIALS})
        return runs[name]

    return run


def mask_pixels(instances: np.ndarray) -> dict[int, int]:
    ids, counts = np.unique(instances[instances > 0], return_counts=True)
    return dict(zip(ids.tolist(), counts.tolist(), strict=True))


def frame_pairs(plain: SegmentedRun, other: SegmentedRun) -> Iterator[tuple[str, Frame, Frame]]:
    """(trial, frame without the segmenter model, same frame with it) over both trials."""
    for trial in TRIALS:
        assert len(plain.frames[trial]) == len(other.frames[trial]) == SEGMENTER_SCENE["frames"]
        for truth, seen in zip(plain.frames[trial], other.frames[trial], strict=True):
            assert truth.stamp_ns == seen.stamp_ns
            yield trial, truth, seen


def test_segmenter_per_frame_ids_change_labels_but_frame_labels_name_the_true_masks(
        segmented: Callable[[str], SegmentedRun]) -> None:
    plain, relabelled = segmented("plain"), segmented("per_frame_ids")
    label_of: dict[str, list[dict[int, int]]] = {trial: [] for trial in TRIALS}  # per frame: true id -> label
    for trial, truth, seen in frame_pairs(plain, relabelled):
        labels = relabelled.labels(trial, seen)
        assert mask_pixels(seen.instances) == {label: sum(parts.values()) for label, parts in labels.items()}
        assert all(len(parts) == 1 for parts in labels.values())
        for label, parts in labels.items():
            (true_id, count), = parts.items()
            np.testing.assert_array_equal(seen.instances == label, truth.instances == true_id)
            assert count == int((truth.instances == true_id).sum())
        label_of[trial].append({next(iter(parts)): label for label, parts in labels.items()})
        assert set(label_of[trial][-1]) == set(mask_pixels(truth.instances))
    changed = [previous[i] != current[i] for trial in TRIALS
               for previous, current in itertools.pairwise(label_of[trial]) for i in previous.keys() & current]
    assert len(changed) > 200 and np.mean(changed) > 0.95


def test_segmenter_keeps_rgb_depth_poses_and_objects(segmented: Callable[[str], SegmentedRun]) -> None:
    plain, default, everything = segmented("plain"), segmented("default"), segmented("all")
    for trial, truth, seen in frame_pairs(plain, everything):
        for name in ("rgb", "depth_m", "K", "T_world_cam"):
            np.testing.assert_array_equal(getattr(seen, name), getattr(truth, name))
        labels = everything.labels(trial, seen)
        assert set(mask_pixels(seen.instances)) == set(labels)
        for label, parts in labels.items():  # what each label covers in the true mask image
            assert mask_pixels(np.where(seen.instances == label, truth.instances, 0)) == parts
    assert any(not np.array_equal(seen.instances, truth.instances) for _, truth, seen in frame_pairs(plain, everything))
    assert everything.gt["segmenter"] == {"per_frame_ids": True, "missed_masks": 0.2, "split_masks": 0.3,
                                          "merge_masks": 0.5}
    assert {key: value for key, value in everything.gt.items() if key not in ("segmenter", "frame_labels")} == plain.gt
    assert "segmenter" not in plain.gt and "frame_labels" not in plain.gt
    files = sorted(p.relative_to(plain.path) for p in plain.path.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(default.path) for p in default.path.rglob("*") if p.is_file())
    assert all((plain.path / f).read_bytes() == (default.path / f).read_bytes() for f in files)


def test_segmenter_misses_masks_at_its_rate(segmented: Callable[[str], SegmentedRun]) -> None:
    plain, missing = segmented("plain"), segmented("missed")
    masks = missed = 0
    for trial, truth, seen in frame_pairs(plain, missing):
        labels = missing.labels(trial, seen)
        true_pixels = mask_pixels(truth.instances)
        assert labels == {label: {label: true_pixels[label]} for label in labels}  # kept masks are untouched
        assert mask_pixels(seen.instances) == {label: true_pixels[label] for label in labels}
        masks += len(true_pixels)
        missed += len(true_pixels.keys() - labels.keys())
    assert masks > 300
    assert missed / masks == pytest.approx(0.3, abs=0.07)


def test_segmenter_splits_masks_in_two(segmented: Callable[[str], SegmentedRun]) -> None:
    plain, split = segmented("plain"), segmented("split")
    with SceneSimulator(SimConfig(SEGMENTER_SEED, **SEGMENTER_SCENE)) as simulator:
        largest_id = {trial: max(simulator.instance_ids[trial].values()) for trial in TRIALS}
    halves = splittable = 0
    for trial, truth, seen in frame_pairs(plain, split):
        labels = split.labels(trial, seen)
        assert all(len(parts) == 1 for parts in labels.values())
        labels_of: dict[int, list[int]] = {}
        for label, parts in labels.items():
            labels_of.setdefault(next(iter(parts)), []).append(label)
        true_pixels = mask_pixels(truth.instances)
        assert set(labels_of) == set(true_pixels)
        for true_id, own in labels_of.items():
            assert len(own) in (1, 2) and true_id in own
            assert all(largest_id[trial] < label <= 65535 for label in own if label != true_id)
            np.testing.assert_array_equal(np.isin(seen.instances, own), truth.instances == true_id)
            assert sum(labels[label][true_id] for label in own) == true_pixels[true_id]
            if true_pixels[true_id] > 1:
                splittable += 1
                halves += len(own) == 2
            else:
                assert len(own) == 1
    assert splittable > 300
    assert halves / splittable == pytest.approx(0.5, abs=0.07)


def touching(instances: np.ndarray, first: int, second: int) -> bool:
    """Whether two masks have 4-neighbouring pixels."""
    return bool((ndimage.binary_dilation(instances == first) & (instances == second)).any())


def test_segmenter_merges_touching_masks(segmented: Callable[[str], SegmentedRun]) -> None:
    plain, merged = segmented("plain"), segmented("merge")
    merges = touching_pairs = 0
    for trial, truth, seen in frame_pairs(plain, merged):
        labels = merged.labels(trial, seen)
        true_pixels = mask_pixels(truth.instances)
        true_ids = [i for parts in labels.values() for i in parts]
        assert sorted(true_ids) == sorted(true_pixels)  # nothing lost, each mask in one label
        for label, parts in labels.items():
            assert len(parts) in (1, 2) and label in parts and parts == {i: true_pixels[i] for i in parts}
            np.testing.assert_array_equal(seen.instances == label, np.isin(truth.instances, list(parts)))
            if len(parts) == 2:
                assert touching(truth.instances, *parts)
                merges += 1
        touching_pairs += sum(touching(truth.instances, a, b) for a, b in itertools.combinations(true_pixels, 2))
    assert merges >= 10 and 0.25 * touching_pairs <= merges <= 0.5 * touching_pairs + 5


@pytest.mark.parametrize("name", ["missed_masks", "split_masks", "merge_masks"])
@pytest.mark.parametrize("value", [-0.1, 1.5, float("nan")])
def test_segmenter_rejects_invalid_probabilities(name: str, value: float) -> None:
    with pytest.raises(ValueError, match=name):
        Segmenter(**{name: value})


def test_cli_segmenter_flags_reach_gt_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = ["--out", str(tmp_path / "cli"), "--seed", "1", "--frames", "3", "--width", "96", "--height", "72",
            "--objects", "6", "--easy", "--no-progress"]
    assert simulate_main([*args, "--per-frame-ids", "--missed-masks", "0.1", "--split-masks", "0.2",
                          "--merge-masks", "0.4"]) == 0
    gt = json.loads((tmp_path / "cli" / "gt.json").read_text())
    assert gt["segmenter"] == {"per_frame_ids": True, "missed_masks": 0.1, "split_masks": 0.2, "merge_masks": 0.4}
    for trial in TRIALS:
        frames = list(TrialReader(tmp_path / "cli" / trial))
        assert set(gt["frame_labels"][trial]) == {str(frame.stamp_ns) for frame in frames}
        for frame in frames:
            assert {int(label) for label in gt["frame_labels"][trial][str(frame.stamp_ns)]} == \
                set(mask_pixels(frame.instances))
    capsys.readouterr()
    assert simulate_main([*args[:1], str(tmp_path / "bad"), *args[2:], "--split-masks", "2"]) == 2
    assert "split_masks" in capsys.readouterr().err
