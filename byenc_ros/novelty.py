"""Is a new instance one of the reference objects at all? Open-set rejection calibrated on the reference trial.

Score of a new instance: the median over its observations of the mean distance to their k nearest memory-bank
entries. Calibration needs no label of the new trial: for sampled reference observations of each object, the
same score is computed against the bank itself with that object's observations from nearby frames left out
("a known object seen again from elsewhere"). The threshold is `margin` times the `known_quantile` of these
per-object scores: above it, an instance is new. Leaving each object out entirely ("never seen") was tried as
the other side of the threshold and dropped: near-duplicate twins make unseen objects look known, which pulled
the threshold below the new-trial scores of known objects (dev scenes 7001 and 5101: 7 of 22 known objects
rejected). The margin is 3: the threshold only rejects what is clearly none of the reference objects, and the
geometric check of each match (byenc_ros.open_world.verified_assignment) decides the rest; on the dev scenes
5102-5106 and 5201-5205, margins 1.5 and 2 rejected 1-3 known objects (known objects in a new trial score up
to 1.4x the 90th percentile of their calibration scores) and 3 and 4 none, with the same added objects caught.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from byenc_ros.bank import DEFAULT_K, MemoryBank


@dataclass(frozen=True)
class NoveltyThreshold:
    """threshold on the novelty score; known: the calibration's per-reference-object scores."""

    threshold: float
    known: tuple[float, ...]

    def is_new(self, score: float | None) -> bool:
        return score is not None and score > self.threshold


def novelty_score(observation_distances: Sequence[float]) -> float | None:
    """Median of the observations' mean kNN distances; None without observations."""
    return float(np.median(observation_distances)) if len(observation_distances) else None


def calibrate_novelty(bank: MemoryBank, k: int = DEFAULT_K, window: int = 15, per_object: int = 30,
                      known_quantile: float = 0.9, margin: float = 3.0, seed: int = 0) -> NoveltyThreshold | None:
    """Threshold from the bank alone (see the module docstring); None when the bank is too small to calibrate
    one (fewer than 2 objects with more than 2 window + k observations). window: observations of the same
    object within this many positions of the query (in bank order, i.e. time order) are left out as nearby."""
    embeddings, ids = np.asarray(bank.embeddings, np.float64), np.asarray(bank.instance_ids)
    squared_norms = (embeddings**2).sum(axis=1)
    rng = np.random.default_rng(seed)
    known = []
    for instance_id in np.unique(ids):
        members = np.flatnonzero(ids == instance_id)
        if len(members) <= 2 * window + k:
            continue
        queries = np.sort(rng.choice(len(members), min(per_object, len(members)), replace=False))
        query = embeddings[members[queries]]
        squared = (query**2).sum(axis=1)[:, None] - 2.0 * query @ embeddings.T + squared_norms[None]
        distances = np.sqrt(np.maximum(squared, 0.0))
        same = distances[:, members]
        same[np.abs(np.arange(len(members))[None, :] - queries[:, None]) <= window] = np.inf
        distances[:, members] = same
        known.append(float(np.median(np.sort(distances, axis=1)[:, :k].mean(axis=1))))
    if len(known) < 2:
        return None
    return NoveltyThreshold(float(margin * np.quantile(known, known_quantile)), tuple(known))
