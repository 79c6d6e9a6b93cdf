"""Encoder checkpoint files and the inference wrapper shared by the evaluator and the live nodes.

A checkpoint is a plain dict of tensors, strings and numbers, read back with
`torch.load(..., weights_only=True)`; anything else (missing, truncated, foreign or from another
architecture) raises `CheckpointError` naming the file and the problem.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import torch
from torch import nn

from byenc_ros.allocator import reuse_freed_memory
from byenc_ros.encoders import ProjectionHead, build_encoder, fold_batchnorm
from byenc_ros.preprocess import preprocess_batch

CHECKPOINT_FORMAT = "byenc_ros/encoder-checkpoint/1"
CHECKPOINT_NAME = "encoder.pt"  # file name of the encoder checkpoint in a model directory
ModuleT = TypeVar("ModuleT", bound=nn.Module)


OPTIONAL_FIELDS = ("subsample_factor",)  # added after checkpoints were written: their defaults say what those did


class CheckpointError(RuntimeError):
    """A checkpoint file that is missing, unreadable or does not hold the expected encoder."""


def resolve_device(device: str) -> torch.device:
    """'auto' -> CUDA when available, else CPU; any other string is passed to torch.device."""
    return (
        torch.device("cuda" if torch.cuda.is_available() else "cpu")
        if device == "auto"
        else torch.device(device)
    )


def _plain_state(module: nn.Module) -> dict[str, torch.Tensor]:
    return {name: tensor.detach().cpu().clone() for name, tensor in module.state_dict().items()}


@dataclass
class EncoderCheckpoint:
    """Everything needed to rebuild a trained encoder (and its projection head) and its input pipeline.

    iteration / val_loss: the training iteration the weights come from and their validation loss.
    l2_normalize: whether embeddings are L2-normalised before they go into the memory bank.
    subsample_factor: `preprocess_points`' thinning of large clouds; 0 (the paper's sampling) for checkpoints
    written before it existed, which were trained without it.
    """

    arch: str
    arch_kwargs: dict[str, Any]
    encoder_state: dict[str, torch.Tensor]
    head_state: dict[str, torch.Tensor]
    num_points: int
    voxel_size: float
    l2_normalize: bool
    iteration: int
    val_loss: float
    train_config: dict[str, Any] = field(default_factory=dict)
    subsample_factor: int = 0

    @classmethod
    def from_modules(
        cls, arch: str, arch_kwargs: Mapping[str, Any], encoder: nn.Module, head: nn.Module, **values: Any
    ) -> EncoderCheckpoint:
        """Snapshot of live modules (weights copied to CPU)."""
        return cls(arch, dict(arch_kwargs), _plain_state(encoder), _plain_state(head), **values)

    def save(self, path: str | Path) -> None:
        """Write atomically (temporary file, then rename), so an interrupted save leaves the old file."""
        path = Path(path)
        payload = {"format": CHECKPOINT_FORMAT, **{f.name: getattr(self, f.name) for f in fields(self)}}
        temporary = path.with_name(path.name + ".tmp")
        torch.save(payload, temporary)
        os.replace(temporary, path)

    @classmethod
    def load(cls, path: str | Path, expected_arch: str | None = None) -> EncoderCheckpoint:
        """Read and validate a checkpoint (weights included); raises CheckpointError."""
        path = Path(path)
        if not path.is_file():
            raise CheckpointError(f"{path}: checkpoint file not found")
        try:
            payload = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as error:
            raise CheckpointError(
                f"{path}: not a readable checkpoint (truncated or corrupt?): {error}"
            ) from error
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        if found != CHECKPOINT_FORMAT:
            raise CheckpointError(
                f"{path}: not a byenc_ros encoder checkpoint "
                f"(format {found!r}, expected {CHECKPOINT_FORMAT!r})"
            )
        missing = [f.name for f in fields(cls) if f.name not in payload and f.name not in OPTIONAL_FIELDS]
        if missing:
            raise CheckpointError(f"{path}: checkpoint lacks the fields {missing}")
        checkpoint = cls(**{f.name: payload[f.name] for f in fields(cls) if f.name in payload})
        if expected_arch is not None and checkpoint.arch != expected_arch:
            raise CheckpointError(f"{path}: holds a {checkpoint.arch!r} encoder, expected {expected_arch!r}")
        try:
            checkpoint.build_head()
        except (CheckpointError, ValueError, TypeError) as error:
            raise CheckpointError(f"{path}: {error}") from error
        return checkpoint

    def build_encoder(self) -> nn.Module:
        """The encoder with the stored weights; CheckpointError when they do not fit the architecture."""
        return _load_weights(build_encoder(self.arch, **self.arch_kwargs), self.encoder_state, self.arch)

    def build_head(self) -> ProjectionHead:
        """The projection head (on the stored encoder) with the stored weights."""
        head = ProjectionHead(in_dim=self.build_encoder().embed_dim)
        return _load_weights(head, self.head_state, "projection head")


def _load_weights(module: ModuleT, state: dict[str, torch.Tensor], what: str) -> ModuleT:
    try:
        module.load_state_dict(state, strict=True)
    except RuntimeError as error:
        summary = " ".join(str(error).split())[:400]
        raise CheckpointError(f"weights do not match the {what} architecture: {summary}") from error
    return module


class EmbeddingModel:
    """A trained encoder in eval mode: raw observations in, (n, embed_dim) float32 embeddings out.

    `l2_normalize` (stored in the checkpoint) says whether rows are unit length; the memory bank and
    the queries both come from `embed`, so they always match. Switches the process to `reuse_freed_memory`.
    """

    def __init__(
        self, encoder: nn.Module, num_points: int, voxel_size: float, l2_normalize: bool, device: str = "auto",
        subsample_factor: int = 0,
    ) -> None:
        reuse_freed_memory()
        self.device = resolve_device(device)
        self.encoder = fold_batchnorm(encoder.to(self.device).eval())
        self.num_points = num_points
        self.voxel_size = voxel_size
        self.subsample_factor = subsample_factor
        self.l2_normalize = l2_normalize
        self.embed_dim: int = encoder.embed_dim

    @classmethod
    def load(
        cls, checkpoint_path: str | Path, device: str = "auto", expected_arch: str | None = None
    ) -> EmbeddingModel:
        checkpoint = EncoderCheckpoint.load(checkpoint_path, expected_arch)
        return cls(
            checkpoint.build_encoder(),
            checkpoint.num_points,
            checkpoint.voxel_size,
            checkpoint.l2_normalize,
            device,
            checkpoint.subsample_factor,
        )

    def embed(self, points_list: Sequence[np.ndarray], batch_size: int = 64) -> np.ndarray:
        """Preprocess and encode (N_i, 6) XYZ+RGB clouds -> (n, embed_dim) float32."""
        chunks = [np.zeros((0, self.embed_dim), dtype=np.float32)]
        with torch.inference_mode():
            for start in range(0, len(points_list), batch_size):
                batch = preprocess_batch(
                    points_list[start : start + batch_size], self.num_points, self.voxel_size, self.subsample_factor
                )
                embeddings = self.encoder(torch.from_numpy(batch).to(self.device))
                if self.l2_normalize:
                    embeddings = nn.functional.normalize(embeddings, dim=1)
                chunks.append(embeddings.float().cpu().numpy())
        return np.concatenate(chunks)
