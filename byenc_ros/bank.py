"""Object memory bank (paper Sec. IV-D): reference embeddings, their instance ids, instance centroids.

Exact Euclidean k-nearest-neighbour retrieval: one matrix multiply per chunk of queries
(|q|^2 - 2 q.b + |b|^2), torch.topk for the k smallest, then the k distances are recomputed
exactly. Stored as a plain npz (no pickle) with a format name, a version and the embedding dimension.
"""

from __future__ import annotations

import os
import tempfile
import zipfile
import zlib
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch

BANK_FORMAT = "byenc_ros/memory_bank"
BANK_VERSION = 1
DEFAULT_K = 10
# Bytes of the (queries x entries) float32 distance block computed at once.
_CHUNK_BYTES = 64 * 1024 * 1024
_KEYS = ("format", "version", "dim", "embeddings", "instance_ids", "centroid_ids", "centroids")


class BankError(Exception):
    """A memory bank file that cannot be used; the message names the file and the problem."""


class MemoryBank:
    """Embeddings (L, D) float32 of reference observations, their instance ids (L,) int64, and
    per-instance world centroids {id: (3,) float64}."""

    def __init__(
        self,
        embeddings: np.ndarray,
        instance_ids: np.ndarray,
        centroids: Mapping[int, np.ndarray],
    ) -> None:
        embeddings = np.array(embeddings, dtype=np.float32, copy=True)
        instance_ids = np.array(instance_ids, copy=True)
        if embeddings.ndim != 2 or embeddings.shape[0] == 0 or embeddings.shape[1] == 0:
            raise ValueError(f"embeddings must be a non-empty (L, D) array, got shape {embeddings.shape}")
        if not np.isfinite(embeddings).all():
            raise ValueError("embeddings contain NaN or inf")
        if instance_ids.shape != (embeddings.shape[0],) or not np.issubdtype(instance_ids.dtype, np.integer):
            raise ValueError(
                f"instance_ids must be ({embeddings.shape[0]},) integers, "
                f"got shape {instance_ids.shape} dtype {instance_ids.dtype}"
            )
        self._centroids: dict[int, np.ndarray] = {}
        for instance_id, centroid in centroids.items():
            xyz = np.array(centroid, dtype=np.float64, copy=True)
            if xyz.shape != (3,) or not np.isfinite(xyz).all():
                raise ValueError(f"centroid of instance {instance_id} must be 3 finite values, got {centroid!r}")
            self._centroids[int(instance_id)] = xyz
        self._embeddings = embeddings
        self._instance_ids = instance_ids.astype(np.int64)
        self._bank = torch.from_numpy(self._embeddings)
        self._squared_norms = (self._bank * self._bank).sum(dim=1)

    @property
    def embeddings(self) -> np.ndarray:
        """(L, D) float32, read-only view."""
        view = self._embeddings.view()
        view.flags.writeable = False
        return view

    @property
    def instance_ids(self) -> np.ndarray:
        """(L,) int64, read-only view."""
        view = self._instance_ids.view()
        view.flags.writeable = False
        return view

    @property
    def centroids(self) -> dict[int, np.ndarray]:
        """{instance id: (3,) float64 world centroid} (a copy)."""
        return {instance_id: xyz.copy() for instance_id, xyz in self._centroids.items()}

    @property
    def dim(self) -> int:
        return int(self._embeddings.shape[1])

    @property
    def reference_ids(self) -> tuple[int, ...]:
        """Sorted ids of all reference instances: those with embeddings and those with a centroid."""
        return tuple(sorted(set(np.unique(self._instance_ids).tolist()) | set(self._centroids)))

    def __len__(self) -> int:
        return int(self._embeddings.shape[0])

    def query(self, embeddings: np.ndarray, k: int = DEFAULT_K) -> tuple[np.ndarray, np.ndarray]:
        """Exact kNN: instance ids (Q, k) int64 and Euclidean distances (Q, k) float32 of the k nearest
        bank entries of each query, nearest first (equal distances: lower bank index first).
        k is capped at len(self)."""
        queries = np.asarray(embeddings, dtype=np.float32)
        if queries.ndim != 2 or queries.shape[1] != self.dim:
            raise ValueError(f"queries must be (Q, {self.dim}), got shape {queries.shape}")
        if not np.isfinite(queries).all():
            raise ValueError("queries contain NaN or inf")
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}")
        k = min(int(k), len(self))
        indices = np.empty((queries.shape[0], k), dtype=np.int64)
        distances = np.empty((queries.shape[0], k), dtype=np.float32)
        chunk = max(1, _CHUNK_BYTES // (4 * len(self)))
        with torch.no_grad():
            for start in range(0, queries.shape[0], chunk):
                stop = min(start + chunk, queries.shape[0])
                block = torch.from_numpy(np.ascontiguousarray(queries[start:stop]))
                squared = torch.addmm(self._squared_norms.unsqueeze(0), block, self._bank.T, alpha=-2.0)
                candidates = torch.topk(squared, k, dim=1, largest=False, sorted=False).indices
                exact = torch.linalg.vector_norm(block.unsqueeze(1) - self._bank[candidates], dim=2)
                cand = candidates.numpy()
                dist = exact.numpy()
                order = np.lexsort((cand, dist), axis=1)
                indices[start:stop] = np.take_along_axis(cand, order, axis=1)
                distances[start:stop] = np.take_along_axis(dist, order, axis=1)
        return self._instance_ids[indices], distances

    def save(self, path: str | Path) -> None:
        """Write the bank atomically as an uncompressed npz."""
        path = Path(path)
        centroid_ids = np.array(sorted(self._centroids), dtype=np.int64)
        centroids = np.array([self._centroids[i] for i in centroid_ids.tolist()], dtype=np.float64).reshape(-1, 3)
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as handle:
                np.savez(
                    handle,
                    format=np.array(BANK_FORMAT),
                    version=np.array(BANK_VERSION, dtype=np.int64),
                    dim=np.array(self.dim, dtype=np.int64),
                    embeddings=self._embeddings,
                    instance_ids=self._instance_ids,
                    centroid_ids=centroid_ids,
                    centroids=centroids,
                )
            os.replace(tmp_name, path)
        except BaseException:
            Path(tmp_name).unlink(missing_ok=True)
            raise

    @classmethod
    def load(cls, path: str | Path, expected_dim: int | None = None) -> MemoryBank:
        """Read a bank written by save(); expected_dim is the encoder's embedding dimension, if known.

        Raises BankError for a missing, corrupt, truncated, foreign or dimension-mismatched file."""
        path = Path(path)
        if not path.is_file():
            raise BankError(f"memory bank {path}: no such file")
        try:
            data = np.load(path, allow_pickle=False)
            if not isinstance(data, np.lib.npyio.NpzFile):
                raise BankError(f"memory bank {path}: not an npz archive")
            with data:
                missing = [key for key in _KEYS if key not in data.files]
                if missing:
                    raise BankError(f"memory bank {path}: not a byenc_ros memory bank (missing {missing})")
                arrays = {key: data[key] for key in _KEYS}
        except BankError:
            raise
        except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
            raise BankError(f"memory bank {path}: corrupt or unreadable ({exc})") from exc
        if arrays["format"].shape != () or str(arrays["format"]) != BANK_FORMAT:
            raise BankError(f"memory bank {path}: format is {arrays['format']!s}, expected {BANK_FORMAT}")
        if arrays["version"].shape != () or int(arrays["version"]) != BANK_VERSION:
            raise BankError(
                f"memory bank {path}: version {arrays['version']!s} is not supported (expected {BANK_VERSION})"
            )
        embeddings = arrays["embeddings"]
        dim = int(arrays["dim"])
        if embeddings.ndim != 2 or embeddings.shape[1] != dim or embeddings.dtype != np.float32:
            raise BankError(
                f"memory bank {path}: embeddings {embeddings.shape} {embeddings.dtype} do not match "
                f"the stored dimension {dim} (float32)"
            )
        if expected_dim is not None and dim != expected_dim:
            raise BankError(
                f"memory bank {path}: embedding dimension {dim} does not match the encoder's {expected_dim}"
            )
        centroid_ids = arrays["centroid_ids"]
        centroids = arrays["centroids"]
        if centroids.shape != (centroid_ids.shape[0], 3) or len(np.unique(centroid_ids)) != len(centroid_ids):
            raise BankError(f"memory bank {path}: centroid table is inconsistent")
        try:
            return cls(embeddings, arrays["instance_ids"], dict(zip(centroid_ids.tolist(), centroids, strict=True)))
        except ValueError as exc:
            raise BankError(f"memory bank {path}: {exc}") from exc
