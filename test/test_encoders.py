"""Preprocessing, augmentation, the PointNet / DGCNN encoders and checkpoint files."""

from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree
from synthetic_shapes import make_scene

from byenc_ros.checkpoint import CheckpointError, EmbeddingModel, EncoderCheckpoint
from byenc_ros.encoders import (
    DGCNN,
    EdgeConv,
    PointNet,
    ProjectionHead,
    build_encoder,
    fold_batchnorm,
    knn_indices,
    max_pooled_linear,
)
from byenc_ros.preprocess import augment, preprocess_batch, preprocess_points


def random_cloud(count: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.hstack([rng.uniform(-0.2, 0.2, (count, 3)), rng.random((count, 3))]).astype(np.float32)


def test_preprocess_large_cloud_is_voxelised_then_farthest_point_sampled():
    cloud = random_cloud(6000)
    out = preprocess_points(cloud, num_points=256)
    assert out.shape == (256, 6) and out.dtype == np.float32
    assert len(np.unique(out, axis=0)) == 256
    np.testing.assert_allclose(out[:, :3].mean(axis=0), 0.0, atol=1e-6)
    assert out[:, 3:].min() >= 0.0 and out[:, 3:].max() <= 1.0
    # farthest point sampling spreads the points: their extent nearly matches the input's
    extent_in = np.ptp(cloud[:, :3], axis=0)
    assert (np.ptp(out[:, :3], axis=0) > 0.9 * extent_in).all()
    np.testing.assert_array_equal(out, preprocess_points(cloud, num_points=256))


def test_preprocess_voxelises_dense_clouds_to_one_point_per_centimetre_voxel():
    rng = np.random.default_rng(1)
    # 5000 points in a 2 cm cube touch at most 3 x 3 x 3 voxels of 1 cm, wherever the grid is anchored
    xyz = rng.uniform(0.0, 0.0199, (5000, 3))
    cloud = np.hstack([xyz, rng.random((5000, 3))]).astype(np.float32)
    out = preprocess_points(cloud, num_points=1024, voxel_size=0.01)
    assert out.shape == (1024, 6)
    assert 8 <= len(np.unique(out, axis=0)) <= 27


def test_preprocess_thins_large_clouds_evenly_before_voxel_and_farthest_point_sampling():
    # 20000 points 2 cm apart (one per voxel); the 512 evenly spaced ones red, the rest blue
    rows, cols = np.divmod(np.arange(20000), 200)
    xyz = np.stack([cols * 0.02, rows * 0.02, np.zeros(20000)], axis=1)
    rgb = np.tile([0.0, 0.0, 1.0], (20000, 1))
    rgb[np.arange(512) * 20000 // 512] = [1.0, 0.0, 0.0]
    cloud = np.hstack([xyz, rgb]).astype(np.float32)
    thinned = preprocess_points(cloud, num_points=256, subsample_factor=2)
    assert thinned.shape == (256, 6) and len(np.unique(thinned, axis=0)) == 256
    assert (thinned[:, 3:] == [1.0, 0.0, 0.0]).all()
    assert (np.ptp(thinned[:, :3], axis=0)[:2] > 0.9 * np.ptp(xyz, axis=0)[:2]).all()  # still spread out
    whole = preprocess_points(cloud, num_points=256)  # the paper's rule samples the whole cloud
    assert (whole[:, 5] == 1.0).mean() > 0.9
    # at most subsample_factor x num_points points: nothing is thinned
    np.testing.assert_array_equal(preprocess_points(cloud[:500], 256, subsample_factor=2),
                                  preprocess_points(cloud[:500], 256))


def test_preprocess_pads_small_clouds_by_repeating_their_points():
    cloud = random_cloud(50, seed=2)
    out = preprocess_points(cloud, num_points=128)
    assert out.shape == (128, 6)
    centred = cloud.copy()
    centred[:, :3] -= centred[:, :3].mean(axis=0)
    np.testing.assert_allclose(np.unique(out, axis=0), np.unique(centred, axis=0), atol=1e-6)
    np.testing.assert_array_equal(out, preprocess_points(cloud, num_points=128))


def test_preprocess_drops_non_finite_rows_and_rejects_empty_clouds():
    cloud = random_cloud(20, seed=3)
    cloud[5, 0] = np.nan
    out = preprocess_points(cloud, num_points=32)
    assert np.isfinite(out).all() and len(np.unique(out, axis=0)) == 19
    with pytest.raises(ValueError, match="no finite points"):
        preprocess_points(np.full((4, 6), np.nan, np.float32))
    with pytest.raises(ValueError, match=r"\(N, 6\)"):
        preprocess_points(np.zeros((4, 3), np.float32))
    assert preprocess_batch([cloud, random_cloud(500)], num_points=64).shape == (2, 64, 6)


def test_augment_jitters_within_bounds_and_rotates_rigidly():
    batch = torch.from_numpy(preprocess_batch([random_cloud(300, s) for s in range(4)], num_points=128))
    rng = torch.Generator().manual_seed(0)
    jittered = augment(batch, rng, jitter_max=0.03, rot_max_deg=0.0)
    offsets = (jittered - batch)[..., :3].abs()
    assert offsets.max() <= 0.03 + 1e-6 and offsets.max() > 0.02
    torch.testing.assert_close(jittered[..., 3:], batch[..., 3:])

    rotated = augment(batch, rng, jitter_max=0.0, rot_max_deg=30.0)
    torch.testing.assert_close(rotated[..., :3].norm(dim=-1), batch[..., :3].norm(dim=-1))
    for before, after in zip(batch[..., :3].double(), rotated[..., :3].double(), strict=True):
        rotation = torch.linalg.lstsq(before, after).solution.T
        angle = math.degrees(math.acos((torch.trace(rotation).item() - 1.0) / 2.0))
        assert 0.0 < angle <= 90.0 + 1e-3  # three rotations of at most 30 degrees each


def test_augment_colour_gains_scale_each_cloud_and_channel_within_bounds():
    rng_np = np.random.default_rng(5)
    batch = torch.from_numpy(rng_np.uniform(0.2, 0.5, (6, 64, 6)).astype(np.float32))
    out = augment(batch, torch.Generator().manual_seed(1), 0.0, 0.0, brightness_max=0.4, channel_gain_max=0.2)
    torch.testing.assert_close(out[..., :3], batch[..., :3])
    ratio = out[..., 3:] / batch[..., 3:]
    torch.testing.assert_close(ratio, ratio[:, :1].expand_as(ratio))  # one gain per cloud and channel
    assert ratio.min() >= 0.6 * 0.8 - 1e-6 and ratio.max() <= 1.4 * 1.2 + 1e-6
    assert ratio[:, 0].std(dim=0).min() > 0.01  # gains differ between clouds
    bright = augment(torch.full((2, 8, 6), 0.9), torch.Generator().manual_seed(0), 0.0, 0.0, 0.4, 0.2)
    assert bright[..., 3:].max() <= 1.0


def test_pointnet_shapes_and_point_permutation_invariance():
    torch.manual_seed(0)
    model = PointNet().eval()
    points = torch.randn(3, 200, 6)
    out = model(points)
    assert out.shape == (3, 128)
    permuted = points[:, torch.randperm(200)]
    torch.testing.assert_close(model(permuted), out, atol=1e-5, rtol=1e-5)
    assert not torch.allclose(out[0], out[1])
    assert ProjectionHead()(out).shape == (3, 32)


def test_dgcnn_shapes_with_k10_and_permutation_invariance():
    torch.manual_seed(0)
    model = DGCNN().eval()
    assert model.edge1.k == model.edge2.k == 10
    points = torch.randn(2, 100, 6)
    out = model(points)
    assert out.shape == (2, 128)
    torch.testing.assert_close(model(points[:, torch.randperm(100)]), out, atol=1e-5, rtol=1e-5)
    assert build_encoder("dgcnn", width=32, k=5)(points).shape == (2, 128)


def plain_pooled_features(model: PointNet, points: torch.Tensor) -> torch.Tensor:
    """PointNet's pooled features as written in the paper: every layer on every point, then the max."""
    batch, count, _ = points.shape
    return model.point_mlp.layers(points.reshape(batch * count, -1)).reshape(batch, count, -1).max(dim=1).values


@pytest.mark.parametrize("momentum", [0.1, None])
def test_pointnet_pooling_equals_linear_batchnorm_max_in_train_and_eval_mode(momentum: float | None):
    """The fused widest layer gives the same features, parameter gradients and running statistics as
    Linear -> BatchNorm1d (batch statistics) -> max, including channels whose BatchNorm scale is negative."""
    torch.manual_seed(3)
    fused = PointNet()
    with torch.no_grad():
        for norm in fused.modules():
            if isinstance(norm, torch.nn.BatchNorm1d):
                norm.weight.uniform_(-1.5, 1.5)  # about half the scales negative: the max becomes a min
                norm.bias.uniform_(-0.5, 0.5)
                norm.momentum = momentum
    plain = copy.deepcopy(fused)
    points = torch.randn(20, 96, 6) * 0.3 + 0.1  # 20 clouds: two chunks of POOL_CHUNK
    for step in range(2):
        got, expected = fused.pooled_features(points), plain_pooled_features(plain, points)
        torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-4)
        weights = torch.randn_like(got)
        (got * weights).sum().backward()
        (expected * weights).sum().backward()
        for (name, a), b in zip(fused.point_mlp.named_parameters(), plain.point_mlp.parameters(), strict=True):
            torch.testing.assert_close(a.grad, b.grad, rtol=1e-3, atol=1e-3, msg=f"gradient of {name}, step {step}")
        for a, b in zip(fused.point_mlp.buffers(), plain.point_mlp.buffers(), strict=True):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    fused.eval()
    plain.eval()
    with torch.inference_mode():
        got, expected = fused.pooled_features(points), plain_pooled_features(plain, points)
    torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-4)


def test_max_pooled_linear_without_gradient_equals_the_max_of_the_product():
    """Blocks of whole clouds (here one cloud each, 1024 x 300 floats > 1 MB) give the same maxima as the
    training path and as the product formed at once."""
    torch.manual_seed(4)
    hidden, weight = torch.relu(torch.randn(5, 300, 128)), torch.randn(1024, 128, requires_grad=True)
    expected = (hidden @ weight.T).max(dim=1).values
    trained = max_pooled_linear(hidden, weight)
    assert trained.requires_grad
    with torch.inference_mode():
        inferred = max_pooled_linear(hidden, weight)
    torch.testing.assert_close(inferred, expected.detach(), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(inferred, trained.detach(), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("arch", ["pointnet", "dgcnn"])
def test_folding_batchnorm_into_the_linear_layers_keeps_the_embeddings(arch: str):
    torch.manual_seed(0)
    encoder = build_encoder(arch)
    encoder.train()
    with torch.no_grad():  # running statistics other than the initial 0 / 1
        for _ in range(3):
            encoder(torch.randn(8, 128, 6) * 2.0 + 0.5)
    encoder.eval()
    folded = fold_batchnorm(encoder)
    points = torch.randn(5, 128, 6)
    with torch.inference_mode():
        expected, got = encoder(points), folded(points)
    torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-5)
    assert not any(isinstance(m, torch.nn.BatchNorm1d) for m in folded.modules())
    assert any(isinstance(m, torch.nn.BatchNorm1d) for m in encoder.modules())  # the original is left as it was


def test_knn_indices_match_a_kd_tree():
    features = torch.randn(2, 80, 5)
    idx = knn_indices(features, 10)
    for b in range(2):
        _, expected = cKDTree(features[b].numpy()).query(features[b].numpy(), k=10)
        assert (np.sort(idx[b].numpy(), axis=1) == np.sort(expected, axis=1)).all()


def test_edgeconv_equals_the_explicit_edge_feature_formula():
    torch.manual_seed(1)
    conv = EdgeConv(4, 8, k=5).eval()
    with torch.no_grad():
        conv.norm.running_mean.uniform_(-0.5, 0.5)
        conv.norm.running_var.uniform_(0.5, 2.0)
    x = torch.randn(1, 30, 4)
    theta = conv.neighbor.weight
    phi = conv.center.weight + conv.neighbor.weight
    neighbours = knn_indices(x, 5)[0]
    expected = torch.zeros(30, 8)
    for i in range(30):
        edges = torch.stack([theta @ (x[0, j] - x[0, i]) + phi @ x[0, i] for j in neighbours[i]])
        expected[i] = torch.relu(conv.norm(edges)).max(dim=0).values
    torch.testing.assert_close(conv(x)[0], expected, atol=1e-5, rtol=1e-5)


def make_checkpoint(arch: str, num_points: int = 64) -> EncoderCheckpoint:
    torch.manual_seed(2)
    encoder, head = build_encoder(arch).eval(), ProjectionHead().eval()
    return EncoderCheckpoint.from_modules(
        arch,
        {},
        encoder,
        head,
        num_points=num_points,
        voxel_size=0.01,
        l2_normalize=True,
        iteration=7,
        val_loss=1.25,
        train_config={"arch": arch},
    )


def test_checkpoint_round_trip_and_embedding_model(tmp_path: Path):
    checkpoint = make_checkpoint("pointnet")
    path = tmp_path / "encoder.pt"
    checkpoint.save(path)
    loaded = EncoderCheckpoint.load(path, expected_arch="pointnet")
    assert (loaded.iteration, loaded.val_loss, loaded.num_points) == (7, 1.25, 64)
    for name, tensor in checkpoint.encoder_state.items():
        torch.testing.assert_close(loaded.encoder_state[name], tensor)

    _, clouds, _ = make_scene(3, 2, seed=0, points_range=(300, 900))
    model = EmbeddingModel.load(path, device="cpu")
    embeddings = model.embed(clouds, batch_size=4)
    assert embeddings.shape == (6, 128) and embeddings.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(embeddings, axis=1), 1.0, atol=1e-5)
    with torch.inference_mode():
        direct = checkpoint.build_encoder().eval()(torch.from_numpy(preprocess_batch(clouds, 64)))
    np.testing.assert_allclose(embeddings, torch.nn.functional.normalize(direct).numpy(), atol=1e-5)
    np.testing.assert_allclose(model.embed(clouds[:1]), embeddings[:1], atol=1e-5)
    assert model.embed([]).shape == (0, 128)


def test_checkpoint_keeps_its_sampling_and_older_checkpoints_sample_as_the_paper(tmp_path: Path):
    checkpoint = make_checkpoint("pointnet")
    checkpoint.subsample_factor = 2
    checkpoint.save(tmp_path / "new.pt")
    assert EmbeddingModel.load(tmp_path / "new.pt", device="cpu").subsample_factor == 2
    payload = torch.load(tmp_path / "new.pt", weights_only=True)
    del payload["subsample_factor"]  # as written before the field existed
    torch.save(payload, tmp_path / "old.pt")
    old = EmbeddingModel.load(tmp_path / "old.pt", device="cpu")
    assert old.subsample_factor == 0
    cloud = random_cloud(3000, seed=4)
    with torch.inference_mode():
        paper = old.encoder(torch.from_numpy(preprocess_batch([cloud], 64)))
    np.testing.assert_allclose(old.embed([cloud]), torch.nn.functional.normalize(paper).numpy(), atol=1e-5)


def test_bad_checkpoints_raise_checkpoint_error_naming_file_and_problem(tmp_path: Path):
    good = tmp_path / "good.pt"
    make_checkpoint("dgcnn").save(good)
    data = good.read_bytes()

    with pytest.raises(CheckpointError, match=r"missing\.pt: checkpoint file not found"):
        EmbeddingModel.load(tmp_path / "missing.pt")

    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=r"truncated\.pt: not a readable checkpoint"):
        EmbeddingModel.load(truncated)

    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(CheckpointError, match=r"garbage\.pt: not a readable checkpoint"):
        EncoderCheckpoint.load(garbage)

    foreign = tmp_path / "foreign.pt"
    torch.save(build_encoder("pointnet").state_dict(), foreign)
    with pytest.raises(CheckpointError, match=r"foreign\.pt: not a byenc_ros encoder checkpoint"):
        EncoderCheckpoint.load(foreign)

    with pytest.raises(CheckpointError, match=r"good\.pt: holds a 'dgcnn' encoder, expected 'pointnet'"):
        EmbeddingModel.load(good, expected_arch="pointnet")

    mislabelled = make_checkpoint("dgcnn")
    mislabelled.arch = "pointnet"
    mislabelled.save(tmp_path / "mislabelled.pt")
    with pytest.raises(
        CheckpointError, match=r"mislabelled\.pt: weights do not match the pointnet architecture"
    ):
        EmbeddingModel.load(tmp_path / "mislabelled.pt")

    unknown = make_checkpoint("pointnet")
    unknown.arch = "transformer"
    unknown.save(tmp_path / "unknown.pt")
    with pytest.raises(CheckpointError, match=r"unknown\.pt: unknown encoder architecture 'transformer'"):
        EmbeddingModel.load(tmp_path / "unknown.pt")
