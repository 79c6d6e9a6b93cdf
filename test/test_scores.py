"""Score providers: appearance ranks true matches first and is invariant to yaw and global colour casts;
the CLIP provider fails clearly without weights; the registry."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

from byenc_ros.association import AssociationState
from byenc_ros.scores import (
    AppearanceScores,
    ClipScores,
    ScoreProviderError,
    make_score_provider,
    render_views,
)

LIGHT = np.array([0.3, 0.2, 0.93]) / np.linalg.norm([0.3, 0.2, 0.93])


def box_surface(dims: tuple[float, float, float], count: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """Area-uniform samples and outward normals on a box centred at the origin."""
    dims_arr = np.asarray(dims)
    areas = np.array([dims[1] * dims[2], dims[0] * dims[2], dims[0] * dims[1]]).repeat(2)
    face = rng.choice(6, count, p=areas / areas.sum())
    axis, sign = face // 2, np.where(face % 2 == 0, 1.0, -1.0)
    points = (rng.random((count, 3)) - 0.5) * dims_arr
    points[np.arange(count), axis] = sign * dims_arr[axis] / 2
    normals = np.zeros((count, 3))
    normals[np.arange(count), axis] = sign
    return points, normals


def cylinder_surface(radius: float, height: float, count: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    side, cap = 2 * np.pi * radius * height, np.pi * radius**2
    on_side = rng.random(count) < side / (side + 2 * cap)
    angle = rng.uniform(0, 2 * np.pi, count)
    r = np.where(on_side, radius, radius * np.sqrt(rng.random(count)))
    z = np.where(on_side, rng.uniform(-height / 2, height / 2, count), np.sign(rng.random(count) - 0.5) * height / 2)
    points = np.stack([r * np.cos(angle), r * np.sin(angle), z], axis=1)
    side_normals = np.stack([np.cos(angle), np.sin(angle), np.zeros(count)], axis=1)
    normals = np.where(on_side[:, None], side_normals, np.array([0.0, 0.0, 1.0]) * np.sign(z)[:, None])
    return points, normals


# (shape, dimensions, RGB): a household palette with a size near-duplicate pair (2 is 1 scaled by 1.15).
OBJECTS = {
    1: ("box", (0.20, 0.12, 0.10), (0.80, 0.15, 0.12)),
    2: ("box", (0.23, 0.138, 0.115), (0.80, 0.15, 0.12)),
    3: ("cylinder", (0.04, 0.12), (0.15, 0.25, 0.75)),
    4: ("cylinder", (0.04, 0.12), (0.15, 0.65, 0.20)),
    5: ("box", (0.30, 0.20, 0.05), (0.90, 0.90, 0.88)),
    6: ("cylinder", (0.06, 0.20), (0.90, 0.80, 0.15)),
    7: ("box", (0.10, 0.10, 0.10), (0.45, 0.45, 0.45)),
    8: ("box", (0.40, 0.25, 0.30), (0.45, 0.30, 0.15)),
}


def instance_cloud(instance_id: int, rng: np.random.Generator, yaw: float = 0.0, count: int = 3000) -> np.ndarray:
    """World-frame (N, 6) cloud of an object at a random place with the given yaw, Lambert-shaded."""
    shape, dims, colour = OBJECTS[instance_id]
    points, normals = box_surface(dims, count, rng) if shape == "box" else cylinder_surface(*dims, count, rng)
    c, s = np.cos(yaw), np.sin(yaw)
    rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    points, normals = points @ rotation.T, normals @ rotation.T
    shading = 0.7 + 0.3 * np.clip(normals @ LIGHT, 0.0, 1.0)
    rgb = np.clip(np.asarray(colour) * shading[:, None] + rng.normal(0, 0.02, (count, 3)), 0.0, 1.0)
    return np.hstack([points + rng.uniform(-2, 2, 3) * [1, 1, 0], rgb])


def trial(seed: int, random_yaw: bool) -> dict[int, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {i: instance_cloud(i, rng, rng.uniform(0, 2 * np.pi) if random_yaw else 0.0) for i in OBJECTS}


def recolour(cloud: np.ndarray, gains: tuple[float, float, float]) -> np.ndarray:
    out = cloud.copy()
    out[:, 3:] *= gains
    return out


def rotate_yaw(cloud: np.ndarray, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    out = cloud.copy()
    out[:, :3] = cloud[:, :3] @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T + [0.7, -1.2, 0.0]
    return out


def test_appearance_ranks_the_true_match_first_under_yaw_and_light_changes() -> None:
    reference = trial(seed=1, random_yaw=False)
    new = {i: recolour(cloud, (0.75, 0.7, 0.6)) for i, cloud in trial(seed=2, random_yaw=True).items()}
    new_ids, reference_ids, scores = AppearanceScores().score_matrix(new, reference)
    np.testing.assert_array_equal(new_ids, sorted(OBJECTS))
    np.testing.assert_array_equal(reference_ids, sorted(OBJECTS))
    np.testing.assert_allclose(scores.sum(axis=1), 1.0)
    assert (scores >= 0).all()
    np.testing.assert_array_equal(reference_ids[scores.argmax(axis=1)], new_ids)
    # The size near-duplicates 1 and 2 are each other's runner-up, well above the other objects.
    assert scores[0, 1] == max(scores[0, 1:]) and scores[1, 0] == max(np.delete(scores[1], 1))
    state = AssociationState(reference_ids)
    assert state.assign(AppearanceScores().score_matrix(new, reference)).matches == {i: i for i in OBJECTS}


def test_appearance_is_invariant_to_yaw_translation_and_global_colour_cast() -> None:
    reference = trial(seed=3, random_yaw=False)
    new = trial(seed=4, random_yaw=True)
    provider = AppearanceScores()
    baseline = provider.score_matrix(new, reference).scores
    rng = np.random.default_rng(5)
    moved = {i: rotate_yaw(cloud, rng.uniform(0, 2 * np.pi)) for i, cloud in new.items()}
    np.testing.assert_allclose(provider.score_matrix(moved, reference).scores, baseline, atol=1e-9)
    dimmed = {i: recolour(cloud, (0.6, 0.6, 0.6)) for i, cloud in new.items()}
    np.testing.assert_allclose(provider.score_matrix(dimmed, reference).scores, baseline, atol=1e-9)
    white_balance = {i: recolour(cloud, (0.9, 0.75, 0.55)) for i, cloud in new.items()}
    np.testing.assert_allclose(provider.score_matrix(white_balance, reference).scores, baseline, atol=1e-9)


def test_appearance_without_colour_correction_would_be_fooled() -> None:
    """The grey-world step matters: the colour cast alone changes raw descriptors but not the scores."""
    new = trial(seed=6, random_yaw=True)
    provider = AppearanceScores()
    cast = {i: recolour(cloud, (0.9, 0.75, 0.55)) for i, cloud in new.items()}
    raw = provider.describe(new[3], np.array([0.5, 0.5, 0.5]))
    raw_cast = provider.describe(cast[3], np.array([0.5, 0.5, 0.5]))
    assert not np.allclose(raw.colour, raw_cast.colour, atol=1e-3)
    balanced = provider.describe_trial(new)[3]
    balanced_cast = provider.describe_trial(cast)[3]
    np.testing.assert_allclose(balanced.colour, balanced_cast.colour, atol=1e-12)


def test_appearance_rejects_bad_clouds_and_options() -> None:
    provider = AppearanceScores()
    with pytest.raises(ValueError, match="instance 3: RGB must be in"):
        provider.score_matrix({3: np.hstack([np.zeros((10, 3)), np.full((10, 3), 200.0)])}, {1: np.zeros((10, 6))})
    with pytest.raises(ValueError, match="instance 4: 2 points"):
        provider.score_matrix({4: np.zeros((2, 6))}, {1: np.zeros((10, 6))})
    with pytest.raises(ScoreProviderError, match="weights"):
        AppearanceScores(colour_weight=-1.0)


def test_render_views_draws_the_object_colour_on_white() -> None:
    rng = np.random.default_rng(7)
    cloud = instance_cloud(6, rng)  # yellow cylinder
    images = render_views(cloud, views=3, image_size=64)
    assert images.shape == (3, 64, 64, 3) and images.dtype == np.float32
    for image in images:
        np.testing.assert_array_equal(image[0, 0], [1.0, 1.0, 1.0])
        centre = image[28:36, 28:36].reshape(-1, 3).mean(axis=0)
        assert centre[0] > 0.6 and centre[1] > 0.5 and centre[2] < 0.3  # yellow, not background


def test_clip_provider_requires_weights_on_disk(tmp_path: Path) -> None:
    with pytest.raises(ScoreProviderError, match="does not exist"):
        ClipScores(tmp_path / "missing.bin")
    garbage = tmp_path / "garbage.bin"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(ScoreProviderError, match="not a readable PyTorch state dict"):
        ClipScores(garbage)
    not_a_state_dict = tmp_path / "list.pt"
    torch.save([1, 2, 3], not_a_state_dict)
    with pytest.raises(ScoreProviderError, match="does not hold a state dict"):
        ClipScores(not_a_state_dict)
    foreign = tmp_path / "foreign.pt"
    torch.save({"layer.weight": torch.zeros(2, 2)}, foreign)
    expected = "open_clip_torch package" if importlib.util.find_spec("open_clip") is None else "does not fit"
    with pytest.raises(ScoreProviderError, match=expected):
        ClipScores(foreign)


def test_registry() -> None:
    assert isinstance(make_score_provider("appearance", size_sigma=0.2), AppearanceScores)
    with pytest.raises(ScoreProviderError, match="unknown score provider 'vlm'"):
        make_score_provider("vlm")
    with pytest.raises(ScoreProviderError, match="invalid options"):
        make_score_provider("appearance", colour="red")
    with pytest.raises(ScoreProviderError, match="invalid options"):
        make_score_provider("clip")
    with pytest.raises(ScoreProviderError, match="does not exist"):
        make_score_provider("clip", checkpoint="/nonexistent/clip.bin")
