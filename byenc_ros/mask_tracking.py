"""Trial-consistent instance ids from a per-frame segmenter (Mask R-CNN, YOLO-seg, SAM...), whose labels mean
nothing from one frame to the next and which misses, splits and merges objects now and then.

Each mask's back-projected world points are reduced to voxels of `voxel_size_m` (coarser than the map's fusion
voxel, so depth noise does not break the overlap) and compared with the voxels of the instances seen so far:
- the mask joins the instance holding the largest share of its voxels when that share is at least `min_overlap`
  (several masks of one frame may join one instance: the halves of a split mask);
- a mask with a second instance holding at least `merged_share` of its voxels shows two objects at once (a merged
  mask): it is skipped, so that it does not fuse the two;
- any other mask starts a new instance;
- two instances that come to share at least `merge_overlap` of the smaller one's voxels are one object seen first
  from two sides: the younger is merged into the older (`merges()` says which), unless a frame ever showed them
  as two masks (then they are two objects side by side, sharing the voxels along where they touch);
- an instance seen in fewer than `min_observations` frames is a ghost (a spurious or broken mask): the map leaves
  it out (`InstanceMap.instance_ids`).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np

INSTANCE_ID_MODES = ("consistent", "per_frame")


@dataclass(frozen=True)
class TrackingConfig:
    """Thresholds of the per-frame mask association (see the module docstring)."""

    voxel_size_m: float = 0.03
    min_overlap: float = 0.2
    merged_share: float = 0.2
    merge_overlap: float = 0.5
    min_observations: int = 3


def voxel_keys(points: np.ndarray, voxel_size_m: float) -> np.ndarray:
    """Unique int64 keys of the voxels that (N, 3) world points fall in."""
    cells = np.floor(np.asarray(points[:, :3], np.float64) / voxel_size_m).astype(np.int64) + (1 << 20)
    return np.unique((cells[:, 0] << 42) | (cells[:, 1] << 21) | cells[:, 2])


class MaskTracker:
    """Assigns each frame's masks to trial-consistent instance ids (1, 2, ...)."""

    def __init__(self, config: TrackingConfig = TrackingConfig()):
        self.config = config
        self._voxels: dict[int, set[int]] = {}
        self._owners: dict[int, set[int]] = {}  # voxel key -> instances holding it
        self._next_id = 1
        self._merged: dict[int, int] = {}
        self._apart: set[tuple[int, int]] = set()  # instance pairs one frame showed as two masks
        self.skipped_merged_masks = 0

    def assign(self, masks: dict[int, np.ndarray]) -> dict[int, int]:
        """{frame label: (N, 3) world points} -> {frame label: instance id}; merged masks are left out."""
        keys = {label: voxel_keys(points, self.config.voxel_size_m) for label, points in masks.items()}
        assigned: dict[int, int] = {}
        touched: set[int] = set()
        for label, mask_keys in keys.items():
            shares = Counter(owner for key in mask_keys.tolist() for owner in self._owners.get(key, ()))
            ranked = [(count / len(mask_keys), instance) for instance, count in shares.most_common(2)]
            if len(ranked) == 2 and ranked[1][0] >= self.config.merged_share:
                self.skipped_merged_masks += 1
                continue
            if ranked and ranked[0][0] >= self.config.min_overlap:
                assigned[label] = ranked[0][1]
            else:
                assigned[label] = self._next_id
                self._next_id += 1
        for label, instance in assigned.items():
            self._add(instance, keys[label])
            touched.add(instance)
        self._apart |= {(a, b) for a in touched for b in touched if a < b}
        self._merge_overlapping(touched)
        return {label: self.resolve(instance) for label, instance in assigned.items()}

    def resolve(self, instance_id: int) -> int:
        """The id an instance goes by now (itself, or the one it was merged into)."""
        while instance_id in self._merged:
            instance_id = self._merged[instance_id]
        return instance_id

    def merges(self) -> dict[int, int]:
        """{merged-away id: surviving id} of every merge so far."""
        return {old: self.resolve(old) for old in self._merged}

    def _add(self, instance_id: int, keys: np.ndarray) -> None:
        voxels = self._voxels.setdefault(instance_id, set())
        for key in keys.tolist():
            if key not in voxels:
                voxels.add(key)
                self._owners.setdefault(key, set()).add(instance_id)

    def _merge_overlapping(self, touched: set[int]) -> None:
        for instance in sorted(touched):
            instance = self.resolve(instance)
            voxels = self._voxels.get(instance)
            if not voxels:
                continue
            shared = Counter(other for key in voxels for other in self._owners[key] if other != instance)
            for other, count in shared.most_common():
                if (min(instance, other), max(instance, other)) in self._apart:
                    continue
                if count >= self.config.merge_overlap * min(len(voxels), len(self._voxels[other])):
                    older, younger = min(instance, other), max(instance, other)
                    self._absorb(older, younger)
                    instance = older
                    voxels = self._voxels[older]

    def _absorb(self, older: int, younger: int) -> None:
        self._apart |= {(min(older, b if a == younger else a), max(older, b if a == younger else a))
                        for a, b in self._apart if younger in (a, b)}
        for key in self._voxels.pop(younger):
            owners = self._owners[key]
            owners.discard(younger)
            owners.add(older)
            self._voxels[older].add(key)
        self._merged[younger] = older
