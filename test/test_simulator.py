"""Simulator: determinism, ids, gt.json, scene changes, camera geometry and each realism option."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from byenc_ros.bag_io import TrialReader
from byenc_ros.cli.simulate import main as simulate_main
from byenc_ros.evaluation import GT_FORMAT
from byenc_ros.sim.scene import (
    PALETTE,
    RANDOM_URDF_COUNT,
    DetailPart,
    SceneObject,
    generate_scene,
    named_assets,
    place_mesh,
    random_urdf_asset,
    world_vertices,
)
from byenc_ros.sim.simulator import (
    MIN_SEEN_PIXELS,
    TRIALS,
    Realism,
    SceneSimulator,
    SimConfig,
    body_motion,
    simulate,
)

SMALL = {"frames": 16, "width": 200, "height": 150, "num_objects": 12}
GT_TAGS = {"near_duplicate", "thin", "occluded"}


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
    assert set(gt) == {"format", "scene_seed", "objects", "added", "removed", "hidden_in_reference", "hidden_in_new"}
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


def test_near_duplicate_groups() -> None:
    def groups(near_duplicates: bool) -> list[list]:
        scene = generate_scene(np.random.default_rng(1), 25, near_duplicates=near_duplicates)
        by_key: dict[str, list] = {}
        for obj in scene.objects:
            by_key.setdefault(obj.asset.key, []).append(obj)
        return [members for members in by_key.values() if len(members) > 1]

    found = groups(True)
    assert found
    for members in found:
        assert 2 <= len(members) <= 4
        assert len({obj.colour for obj in members}) == 1
        assert len({obj.placement.mesh_scale for obj in members}) == 1
        assert all("near_duplicate" in obj.tags for obj in members)
        parts = [obj.detail for obj in members if obj.detail is not None]
        assert len(parts) == len(members) - 1
        assert len({part.colour for part in parts}) == 1
        assert len({part.half_extents for part in parts}) == len(parts), "copies must differ by the part's shape"
    assert groups(False) == []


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


def test_cli_writes_trials_and_refuses_to_overwrite(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    args = ["--out", str(tmp_path / "cli"), "--seed", "1", "--frames", "3", "--width", "96", "--height", "72",
            "--objects", "6", "--easy"]
    assert simulate_main(args) == 0
    printed = capsys.readouterr().out
    assert "reference: 3 frames" in printed and "gt.json" in printed
    assert sum(1 for _ in TrialReader(tmp_path / "cli" / "new")) == 3
    assert simulate_main(args) == 2
