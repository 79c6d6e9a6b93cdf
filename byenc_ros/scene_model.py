"""A trained scene model directory (MODEL_DIR), read back in one call by the evaluator and the live nodes.

MODEL_DIR layout: encoder.pt, bank.npz, map/ (instances.npz, observations.npz, instances/*.ply,
instance_map.png), reference_views.npz (coarse depth + mask views of the reference trial,
byenc_ros.visibility.ReferenceViews; models trained before 2026-12-20 have none), train_config.yaml (the
configuration used), train_log.csv, loss_curve.png, training_summary.json; `byenc_ros.scene_training` writes it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from byenc_ros.bank import MemoryBank
from byenc_ros.checkpoint import CHECKPOINT_NAME, EmbeddingModel
from byenc_ros.mapping import INSTANCES_NAME, MAP_DIR, load_instance_clouds
from byenc_ros.visibility import ReferenceViews

BANK_NAME = "bank.npz"
REFERENCE_VIEWS_NAME = "reference_views.npz"


@dataclass(frozen=True)
class ReferenceScene:
    """What association needs of the reference trial: the memory bank (ids, centroids), instance clouds and the
    coarse views of the trial (None for a model without them)."""

    bank: MemoryBank
    clouds: dict[int, np.ndarray]
    views: ReferenceViews | None = None

    @classmethod
    def load(cls, model_dir: Path, expected_dim: int | None = None) -> ReferenceScene:
        """bank.npz, map/instances.npz and reference_views.npz (if there) of MODEL_DIR; BankError / ValueError /
        OSError name the file."""
        model_dir = Path(model_dir)
        bank = MemoryBank.load(model_dir / BANK_NAME, expected_dim=expected_dim)
        clouds, _ = load_instance_clouds(model_dir / MAP_DIR / INSTANCES_NAME)
        views_path = model_dir / REFERENCE_VIEWS_NAME
        return cls(bank, clouds, ReferenceViews.load(views_path) if views_path.exists() else None)


class SceneModel:
    """Encoder + memory bank + reference instance clouds and views of one scene."""

    def __init__(self, embedding: EmbeddingModel, reference: ReferenceScene):
        self.embedding = embedding
        self.bank = reference.bank
        self.reference_clouds = reference.clouds
        self.reference_views = reference.views

    @classmethod
    def load(cls, model_dir: Path, device: str = "auto") -> SceneModel:
        """Load MODEL_DIR; CheckpointError / BankError name the file that is wrong."""
        model_dir = Path(model_dir)
        embedding = EmbeddingModel.load(model_dir / CHECKPOINT_NAME, device=device)
        return cls(embedding, ReferenceScene.load(model_dir, expected_dim=embedding.embed_dim))

    def neighbours(self, points_list: list[np.ndarray], k: int) -> tuple[np.ndarray, np.ndarray]:
        """Embed (N_i, 6) centred observations as one batch; the k nearest bank entries (ids, distances)."""
        if not points_list:
            return np.zeros((0, k), np.int64), np.zeros((0, k), np.float32)
        return self.bank.query(self.embedding.embed(points_list, batch_size=max(1, len(points_list))), k)
