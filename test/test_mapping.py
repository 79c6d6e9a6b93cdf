"""Instance map: back-projection geometry, filtering, fusion, save/load, summary PNG."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from conftest import plane_frame

from byenc_ros.bag_io import write_trial
from byenc_ros.cli.build_map import main as build_map_main
from byenc_ros.mapping import (
    InstanceMap,
    MapConfig,
    backproject_masks,
    load_instance_clouds,
    load_observations,
)


def test_backprojection_matches_the_pinhole_model():
    frame = plane_frame(0)
    clouds = backproject_masks(frame, MapConfig())
    assert sorted(clouds) == [7, 300]
    cloud = clouds[7]
    assert cloud.shape == (400, 6) and cloud.dtype == np.float32
    fx, cx = frame.K[0, 0], frame.K[0, 2]
    expected_x = (np.arange(5, 25) - cx) * 2.0 / fx
    np.testing.assert_allclose(np.unique(cloud[:, 0]), np.sort(expected_x), rtol=1e-6)
    np.testing.assert_allclose(cloud[:, 2], 2.0)
    rows, cols = np.nonzero(frame.instances == 7)
    np.testing.assert_allclose(np.sort(cloud[:, 3]), np.sort(frame.rgb[rows, cols, 0] / 255.0), atol=1e-6)


def test_small_masks_far_depth_and_border_outliers_are_dropped():
    frame = plane_frame(0)
    frame.instances[0:3, 0:3] = 9  # 9 pixels < min_points
    frame.depth_m[5, 5:25] = 5.5  # mask border pixels hitting the background behind the object
    frame.depth_m[20:45, 35:60] = 7.0  # instance 300 beyond depth_max
    clouds = backproject_masks(frame, MapConfig(min_points=50, depth_max_m=6.0))
    assert sorted(clouds) == [7]
    assert len(clouds[7]) == 380 and np.all(clouds[7][:, 2] == 2.0)


def test_map_fuses_world_points_and_keeps_centred_observations(tmp_path: Path):
    frames = [plane_frame(i) for i in range(4)]
    instance_map = InstanceMap().integrate_all(frames)
    assert instance_map.instance_ids == [7, 300]
    assert instance_map.observation_counts == {7: 4, 300: 4}
    observations = [o for o in instance_map.observations if o.instance_id == 300]
    assert len(observations) == 4
    for n, observation in enumerate(observations):
        np.testing.assert_allclose(observation.points[:, :3].mean(axis=0), 0.0, atol=1e-5)
        camera_centroid = np.array([(47.0 - 32) * 2 / 60, (32.0 - 24) * 2 / 60, 2.0])
        np.testing.assert_allclose(observation.world_centroid, camera_centroid + [0.05 * n, 0, 0], atol=1e-6)
    cloud = instance_map.instance_cloud(300)
    # the camera slides 15 cm along x, so the fused wall patch is 15 cm wider than one view
    one_view = np.ptp(backproject_masks(frames[0], MapConfig())[300][:, 0])
    assert np.ptp(cloud[:, 0]) > one_view + 0.14
    assert len(cloud) < 4 * 625  # voxel fusion merged overlapping points

    instance_map.save(tmp_path)
    clouds, counts = load_instance_clouds(tmp_path / "instances.npz")
    assert counts == {7: 4, 300: 4}
    np.testing.assert_array_equal(clouds[300], cloud)
    loaded = load_observations(tmp_path / "observations.npz")
    assert [o.instance_id for o in loaded] == [o.instance_id for o in instance_map.observations]
    np.testing.assert_array_equal(loaded[3].points, instance_map.observations[3].points)
    assert (tmp_path / "instances" / "instance_300.ply").stat().st_size > 0


def test_build_map_command_writes_map_table_and_png(tmp_path: Path, capsys):
    write_trial(tmp_path / "bag", [plane_frame(i) for i in range(3)])
    assert build_map_main(["--bag", str(tmp_path / "bag"), "--out", str(tmp_path / "map")]) == 0
    printed = capsys.readouterr().out
    assert "instance" in printed and "frames used: 3, skipped: 0" in printed
    png = (tmp_path / "map" / "instance_map.png").read_bytes()
    assert png.startswith(b"\x89PNG") and len(png) > 10_000
    assert build_map_main(["--bag", str(tmp_path / "nothing"), "--out", str(tmp_path / "x")]) == 2


def test_simulated_trials_map_every_gt_object_within_5_cm(tmp_path: Path):
    from byenc_ros.bag_io import TrialReader
    from byenc_ros.sim.simulator import simulate

    gt = simulate(tmp_path, seed=3, frames=40, width=320, height=240).ground_truth
    assert len(gt["objects"]) >= 10
    maps = {trial: InstanceMap().integrate_all(TrialReader(tmp_path / trial)) for trial in ("reference", "new")}
    assert not set(maps["reference"].instance_ids) & set(maps["new"].instance_ids)
    for item in gt["objects"]:
        for trial in ("reference", "new"):
            centroid = maps[trial].instance_cloud(item[f"{trial}_id"])[:, :3].mean(axis=0)
            error = np.linalg.norm(centroid - np.asarray(item[f"{trial}_position"]))
            assert error < 0.05, (trial, item["name"], error)


def test_colour_constancy_cancels_a_global_exposure_and_white_balance_change():
    frames = [plane_frame(i) for i in range(3)]
    shifted = [plane_frame(i) for i in range(3)]
    gain = np.array([0.7, 0.9, 1.1])
    for frame in shifted:
        frame.rgb = np.clip(np.rint(frame.rgb * gain * 0.8), 0, 255).astype(np.uint8)
    plain = InstanceMap().integrate_all(frames).observations
    changed = InstanceMap().integrate_all(shifted).observations
    unclipped = (plain[-1].points[:, 3:] < 0.95).all(axis=1)
    np.testing.assert_allclose(changed[-1].points[unclipped, 3:], plain[-1].points[unclipped, 3:], atol=0.03)
    raw = InstanceMap(MapConfig(colour_constancy=False)).integrate_all(shifted).observations
    assert np.abs(raw[-1].points[unclipped, 3:] - plain[-1].points[unclipped, 3:]).mean() > 0.05
