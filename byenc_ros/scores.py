"""Pluggable score-matrix providers for A_other in A = A_BYE + w * A_other.

A provider compares the fused instance clouds of the new trial with those of the reference trial
({id: (N, 6) float world XYZ + RGB in [0, 1]}) and returns a ScoreMatrix whose rows sum to 1, like the
vote shares of A_BYE. "appearance" needs no weights; "clip" loads open_clip weights from disk only.
"""

from __future__ import annotations

import os
import pickle
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from byenc_ros.association import ScoreMatrix

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
_OFFLINE_ENV = ("HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE", "HF_DATASETS_OFFLINE")


class ScoreProviderError(Exception):
    """A score provider that cannot be built or run (missing weights, package, bad options)."""


class ScoreProvider(Protocol):
    """Anything that scores new against reference instance clouds ({id: (N, 6) world XYZ + RGB})."""

    def score_matrix(
        self,
        new_instances: Mapping[int, np.ndarray],
        reference_instances: Mapping[int, np.ndarray],
    ) -> ScoreMatrix: ...


def normalise_rows(similarity: np.ndarray) -> np.ndarray:
    """Scale non-negative similarities so each row sums to 1 (all-zero rows stay 0)."""
    totals = similarity.sum(axis=1, keepdims=True)
    return np.divide(similarity, totals, out=np.zeros_like(similarity), where=totals > 0)


def _checked_cloud(instance_id: int, points: np.ndarray, min_points: int) -> np.ndarray:
    cloud = np.asarray(points, dtype=np.float64)
    if cloud.ndim != 2 or cloud.shape[1] != 6:
        raise ValueError(f"instance {instance_id}: cloud must be (N, 6) XYZ + RGB, got shape {cloud.shape}")
    if cloud.shape[0] < min_points:
        raise ValueError(f"instance {instance_id}: {cloud.shape[0]} points, at least {min_points} needed")
    if not np.isfinite(cloud).all():
        raise ValueError(f"instance {instance_id}: cloud contains NaN or inf")
    if cloud[:, 3:].min() < -1e-6 or cloud[:, 3:].max() > 1 + 1e-6:
        raise ValueError(f"instance {instance_id}: RGB must be in [0, 1]")
    return cloud


def _smoothed_histogram(hist: np.ndarray) -> np.ndarray:
    """[1, 2, 1] / 4 blur along every axis (soft binning), normalised to sum 1."""
    for axis in range(hist.ndim):
        row = np.moveaxis(hist, axis, -1)
        blurred = 0.5 * row
        blurred[..., 1:] += 0.25 * row[..., :-1]
        blurred[..., :-1] += 0.25 * row[..., 1:]
        hist = np.moveaxis(blurred, -1, axis)
    total = hist.sum()
    return (hist / total).ravel() if total > 0 else np.full(hist.size, 1.0 / hist.size)


def bhattacharyya(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Bhattacharyya coefficients (n, m) between rows of a (n, B) and b (m, B), each summing to 1."""
    return np.clip(np.sqrt(a) @ np.sqrt(b).T, 0.0, 1.0)


def _balanced_trial(clouds: Mapping[int, np.ndarray]) -> tuple[dict[int, np.ndarray], np.ndarray | None]:
    """A trial's clouds, checked, and its grey-world illuminant (AppearanceScores.illuminant; None without clouds)."""
    checked = {int(i): _checked_cloud(int(i), c, min_points=4) for i, c in clouds.items()}
    return checked, AppearanceScores.illuminant(checked) if checked else None


@dataclass(frozen=True)
class AppearanceDescriptor:
    colour: np.ndarray  # joint histogram of rg chromaticity x brightness, flattened, sums to 1
    extents: np.ndarray  # (3,) robust principal extents, metres, descending
    shape: np.ndarray  # histogram of pairwise point distances / object diameter (D2), sums to 1


class AppearanceScores:
    """Colour and size/shape similarity of fused instance clouds; no learned weights.

    Colour: every trial is white-balanced on its own by the grey-world estimate over its instances
    (mean of the per-instance mean RGB), which cancels global exposure and white-balance changes;
    then a joint histogram of rg chromaticity (shading-invariant) and brightness, compared by the
    Bhattacharyya coefficient, and by the soft Jaccard overlap of the colours present (bins holding
    at least presence_mass), which notices a small part of another colour.
    Geometry (rotation-invariant, objects move with arbitrary yaw): 2-98 % percentile extents along
    the principal axes, compared in log scale with a Gaussian of width size_sigma, and the D2 shape
    distribution (Bhattacharyya). Similarity = product of the four terms, each to the power of its
    weight; rows are normalised to sum to 1."""

    def __init__(
        self,
        chroma_bins: int = 8,
        brightness_bins: int = 6,
        shape_bins: int = 16,
        size_sigma: float = 0.15,
        presence_mass: float = 0.01,
        colour_weight: float = 1.0,
        presence_weight: float = 0.5,
        size_weight: float = 1.0,
        shape_weight: float = 0.5,
        max_points: int = 2048,
        shape_pairs: int = 8192,
    ) -> None:
        if min(chroma_bins, brightness_bins, shape_bins, max_points, shape_pairs) < 2:
            raise ScoreProviderError("appearance: bins, max_points and shape_pairs must be >= 2")
        if size_sigma <= 0 or not 0 < presence_mass < 1:
            raise ScoreProviderError("appearance: size_sigma must be > 0 and presence_mass in (0, 1)")
        weights = (colour_weight, presence_weight, size_weight, shape_weight)
        if min(weights) < 0 or sum(weights) == 0:
            raise ScoreProviderError(f"appearance: weights must be >= 0 and not all 0, got {weights}")
        self.chroma_bins = chroma_bins
        self.brightness_bins = brightness_bins
        self.shape_bins = shape_bins
        self.size_sigma = size_sigma
        self.presence_mass = presence_mass
        self.weights = weights
        self.max_points = max_points
        self.shape_pairs = shape_pairs
        self._reference: tuple[list[tuple[int, np.ndarray]], dict[int, AppearanceDescriptor]] | None = None

    @staticmethod
    def illuminant(clouds: Mapping[int, np.ndarray]) -> np.ndarray:
        """Grey-world estimate of a trial: mean over its instances of their mean RGB."""
        means = np.array([np.asarray(cloud, dtype=np.float64)[:, 3:6].mean(axis=0) for cloud in clouds.values()])
        return np.maximum(means.mean(axis=0), 1e-3)

    def colour_histogram(self, cloud: np.ndarray, illuminant: np.ndarray) -> np.ndarray:
        """The colour term of one (N, 6) cloud of a trial with the given grey-world illuminant: joint histogram of
        rg chromaticity x brightness, smoothed, flattened, summing to 1."""
        rgb = cloud[:, 3:6] * (0.5 / illuminant)
        brightness = rgb.sum(axis=1)
        chromaticity = rgb[:, :2] / np.maximum(brightness, 1e-6)[:, None]
        colour, _ = np.histogramdd(
            np.column_stack([chromaticity, np.clip(brightness / 3.0, 0.0, 1.5)]),
            bins=(self.chroma_bins, self.chroma_bins, self.brightness_bins),
            range=[(0.0, 1.0), (0.0, 1.0), (0.0, 1.5)],
        )
        return _smoothed_histogram(colour)

    def describe(self, cloud: np.ndarray, illuminant: np.ndarray) -> AppearanceDescriptor:
        """Descriptor of one (N, 6) cloud of a trial with the given grey-world illuminant."""
        xyz = cloud[:, :3]
        centred = xyz - xyz.mean(axis=0)
        _, axes = np.linalg.eigh(np.cov(centred.T))
        projected = centred @ axes
        low, high = np.percentile(projected, [2.0, 98.0], axis=0)
        extents = np.sort(np.maximum(high - low, 5e-3))[::-1]

        rng = np.random.default_rng(0)  # fixed: the same points always give the same descriptor
        if len(xyz) > self.max_points:
            xyz = xyz[rng.choice(len(xyz), self.max_points, replace=False)]
        first, second = rng.integers(len(xyz), size=(2, self.shape_pairs))
        distances = np.linalg.norm(xyz[first] - xyz[second], axis=1)
        diameter = max(float(np.percentile(distances, 95.0)), 1e-6)
        shape, _ = np.histogram(np.clip(distances / diameter, 0.0, 1.5), bins=self.shape_bins, range=(0, 1.5))
        return AppearanceDescriptor(
            colour=self.colour_histogram(cloud, illuminant),
            extents=extents,
            shape=_smoothed_histogram(shape.astype(np.float64)),
        )

    def describe_trial(self, clouds: Mapping[int, np.ndarray]) -> dict[int, AppearanceDescriptor]:
        checked, illuminant = _balanced_trial(clouds)
        return {i: self.describe(cloud, illuminant) for i, cloud in checked.items()}

    def colour_histograms(self, clouds: Mapping[int, np.ndarray]) -> dict[int, np.ndarray]:
        """The colour terms alone of describe_trial (no size or shape): what a colour check needs."""
        checked, illuminant = _balanced_trial(clouds)
        return {i: self.colour_histogram(cloud, illuminant) for i, cloud in checked.items()}

    def _described_reference(self, clouds: Mapping[int, np.ndarray]) -> dict[int, AppearanceDescriptor]:
        """describe_trial of the reference clouds, kept while the same (unmodified) arrays come again: the live
        association scores every instance map against the one reference trial (half of 60 ms per map)."""
        key = [(int(i), cloud) for i, cloud in clouds.items()]
        if self._reference is not None and len(self._reference[0]) == len(key) and all(
            i == j and a is b for (i, a), (j, b) in zip(key, self._reference[0], strict=True)
        ):
            return self._reference[1]
        described = self.describe_trial(clouds)
        self._reference = (key, described)
        return described

    def similarity(
        self, new: Mapping[int, AppearanceDescriptor], reference: Mapping[int, AppearanceDescriptor]
    ) -> np.ndarray:
        """Raw similarities (n_new, n_ref) in [0, 1], rows and columns in the mappings' order."""
        if not new or not reference:
            return np.zeros((len(new), len(reference)))
        a, b = list(new.values()), list(reference.values())
        colour_a, colour_b = np.stack([d.colour for d in a]), np.stack([d.colour for d in b])
        colour = bhattacharyya(colour_a, colour_b)
        present_a = np.minimum(1.0, colour_a / self.presence_mass)
        present_b = np.minimum(1.0, colour_b / self.presence_mass)
        presence = np.minimum(present_a[:, None], present_b[None]).sum(axis=2) / np.maximum(
            np.maximum(present_a[:, None], present_b[None]).sum(axis=2), 1e-12
        )
        shape = bhattacharyya(np.stack([d.shape for d in a]), np.stack([d.shape for d in b]))
        log_ratio = np.log(np.stack([d.extents for d in a]))[:, None, :] - np.log(np.stack([d.extents for d in b]))
        size = np.exp(-(log_ratio**2).sum(axis=2) / (2.0 * self.size_sigma**2))
        terms = np.stack([colour, presence, size, shape])
        weights = np.array(self.weights)[:, None, None]
        return np.exp((weights * np.log(np.maximum(terms, 1e-12))).sum(axis=0))

    def score_matrix(
        self,
        new_instances: Mapping[int, np.ndarray],
        reference_instances: Mapping[int, np.ndarray],
    ) -> ScoreMatrix:
        new = self.describe_trial(new_instances)
        reference = self._described_reference(reference_instances)
        new_ids, reference_ids = sorted(new), sorted(reference)
        similarity = self.similarity({i: new[i] for i in new_ids}, {i: reference[i] for i in reference_ids})
        return ScoreMatrix(
            np.array(new_ids, dtype=np.int64),
            np.array(reference_ids, dtype=np.int64),
            normalise_rows(similarity),
        )


def render_views(cloud: np.ndarray, views: int = 4, image_size: int = 224, elevation_deg: float = 20.0) -> np.ndarray:
    """Orthographic z-buffered splat renders (views, S, S, 3) float32 in [0, 1] of an (N, 6) world cloud,
    from `views` yaw angles around world Z at the given elevation; white background."""
    xyz = cloud[:, :3] - cloud[:, :3].mean(axis=0)
    rgb = cloud[:, 3:6]
    elevation = np.deg2rad(elevation_deg)
    radius = max(1, int(round(image_size / (2.0 * np.sqrt(len(xyz))))))
    offsets = np.stack(np.meshgrid(np.arange(-radius, radius + 1), np.arange(-radius, radius + 1)), -1).reshape(-1, 2)
    images = np.ones((views, image_size, image_size, 3), dtype=np.float32)
    for view in range(views):
        yaw = 2.0 * np.pi * view / views
        cos_y, sin_y, cos_e, sin_e = np.cos(yaw), np.sin(yaw), np.cos(elevation), np.sin(elevation)
        right = np.array([cos_y, sin_y, 0.0])
        forward = np.array([-sin_y * cos_e, cos_y * cos_e, -sin_e])  # viewing direction, looking down
        up = np.cross(right, forward)
        u, v, depth = xyz @ right, xyz @ up, xyz @ forward
        half = max(np.abs(u).max(), np.abs(v).max(), 1e-6) * 1.1
        cols = np.round((u / half + 1.0) * 0.5 * (image_size - 1)).astype(np.int64)
        rows = np.round((1.0 - v / half) * 0.5 * (image_size - 1)).astype(np.int64)
        pix_r = (rows[:, None] + offsets[None, :, 1]).ravel()
        pix_c = (cols[:, None] + offsets[None, :, 0]).ravel()
        point = np.repeat(np.arange(len(xyz)), len(offsets))
        inside = (pix_r >= 0) & (pix_r < image_size) & (pix_c >= 0) & (pix_c < image_size)
        pixel, point = pix_r[inside] * image_size + pix_c[inside], point[inside]
        order = np.lexsort((depth[point], pixel))  # per pixel, nearest point first
        pixel, point = pixel[order], point[order]
        first = np.ones(len(pixel), dtype=bool)
        first[1:] = pixel[1:] != pixel[:-1]
        images[view].reshape(-1, 3)[pixel[first]] = rgb[point[first]]
    return images


def _load_state_dict(path: Path) -> dict[str, torch.Tensor]:
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, OSError, ValueError) as exc:
        raise ScoreProviderError(f"CLIP checkpoint {path} is not a readable PyTorch state dict: {exc}") from exc
    if isinstance(checkpoint, dict) and isinstance(checkpoint.get("state_dict"), dict):
        checkpoint = checkpoint["state_dict"]
    if not isinstance(checkpoint, dict) or not all(isinstance(v, torch.Tensor) for v in checkpoint.values()):
        raise ScoreProviderError(f"CLIP checkpoint {path} does not hold a state dict of tensors")
    return {key.removeprefix("module."): value for key, value in checkpoint.items()}


class ClipScores:
    """CLIP image-embedding similarity of rendered instance clouds (the paper's VLM ensemble partner).

    Loads an open_clip model architecture by name and its weights from a local state-dict file
    (e.g. open_clip_pytorch_model.bin; OpenAI's weights go with the "-quickgelu" model names); never
    downloads (HF offline variables are forced on). Needs the open_clip_torch package.
    Each cloud is rendered from `views` yaws; per-object embedding = normalised mean over views;
    scores = row softmax of the model's logit scale x cosine similarity."""

    def __init__(
        self,
        checkpoint: str | os.PathLike[str],
        model_name: str = "ViT-B-32",
        device: str = "cpu",
        views: int = 4,
        elevation_deg: float = 20.0,
    ) -> None:
        path = Path(checkpoint).expanduser()
        if not path.is_file():
            raise ScoreProviderError(
                f"CLIP checkpoint {path} does not exist: the clip provider only loads weights you have on disk"
            )
        if views < 1:
            raise ScoreProviderError(f"clip: views must be >= 1, got {views}")
        state = _load_state_dict(path)
        for name in _OFFLINE_ENV:
            os.environ[name] = "1"
        try:
            import open_clip
        except ImportError as exc:
            raise ScoreProviderError(
                "the clip score provider needs the open_clip_torch package, which is not installed"
            ) from exc
        try:
            model = open_clip.create_model(model_name, pretrained=None, device=device)
            model.load_state_dict(state, strict=True)
        except RuntimeError as exc:
            raise ScoreProviderError(
                f"CLIP checkpoint {path} does not fit open_clip model {model_name}: {exc}"
            ) from exc
        self.model = model.eval()
        self.device = device
        self.views = views
        self.elevation_deg = elevation_deg
        size = model.visual.image_size
        self.image_size = int(size[0] if isinstance(size, tuple | list) else size)
        self.logit_scale = float(model.logit_scale.exp()) if hasattr(model, "logit_scale") else 100.0

    def embed(self, clouds: Mapping[int, np.ndarray]) -> np.ndarray:
        """(n, E) unit embeddings of one trial's clouds, in the mapping's order. Colours are first
        white-balanced by the trial's grey-world estimate (see AppearanceScores)."""
        checked = {int(i): _checked_cloud(int(i), c, min_points=1) for i, c in clouds.items()}
        illuminant = AppearanceScores.illuminant(checked)
        balance = illuminant.mean() / illuminant
        mean = torch.tensor(CLIP_MEAN).view(1, 3, 1, 1)
        std = torch.tensor(CLIP_STD).view(1, 3, 1, 1)
        embeddings = []
        with torch.no_grad():
            for points in checked.values():
                cloud = np.hstack([points[:, :3], np.clip(points[:, 3:6] * balance, 0.0, 1.0)])
                images = render_views(cloud, self.views, self.image_size, self.elevation_deg)
                batch = (torch.from_numpy(images).permute(0, 3, 1, 2) - mean) / std
                features = self.model.encode_image(batch.to(self.device)).float().cpu()
                features = torch.nn.functional.normalize(features, dim=1).mean(dim=0)
                embeddings.append(torch.nn.functional.normalize(features, dim=0).numpy())
        return np.stack(embeddings)

    def score_matrix(
        self,
        new_instances: Mapping[int, np.ndarray],
        reference_instances: Mapping[int, np.ndarray],
    ) -> ScoreMatrix:
        new_ids, reference_ids = sorted(new_instances), sorted(reference_instances)
        scores = np.zeros((len(new_ids), len(reference_ids)))
        if new_ids and reference_ids:
            new = self.embed({i: new_instances[i] for i in new_ids})
            reference = self.embed({i: reference_instances[i] for i in reference_ids})
            logits = self.logit_scale * (new @ reference.T)
            scores = np.exp(logits - logits.max(axis=1, keepdims=True))
            scores = normalise_rows(scores)
        return ScoreMatrix(np.array(new_ids, dtype=np.int64), np.array(reference_ids, dtype=np.int64), scores)


PROVIDERS: dict[str, type] = {"appearance": AppearanceScores, "clip": ClipScores}


def make_score_provider(name: str, **options: Any) -> ScoreProvider:
    """Build the provider registered under name ("appearance", "clip") with its keyword options."""
    provider = PROVIDERS.get(name)
    if provider is None:
        raise ScoreProviderError(f"unknown score provider {name!r}; known: {sorted(PROVIDERS)}")
    try:
        return provider(**options)
    except TypeError as exc:
        raise ScoreProviderError(f"invalid options for score provider {name!r}: {exc}") from exc
