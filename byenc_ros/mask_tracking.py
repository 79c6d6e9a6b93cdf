"""Trial-consistent instance ids from a per-frame segmenter (Mask R-CNN, YOLO-seg, SAM...), whose labels mean
nothing from one frame to the next and which misses, splits and merges objects now and then.

Each mask's back-projected world points are reduced to voxels of `voxel_size_m` (coarser than the map's fusion
voxel, so depth noise does not break the overlap) and compared with the voxels of the instances seen so far:
- the mask joins the instance holding the largest share of its voxels when that share is at least `min_overlap`
  (several masks of one frame may join one instance: the halves of a split mask). Only an instance's
  established voxels count: those its masks covered in at least `established_frames` frames (all of them while
  the instance is younger than that). A merged mask that joins an instance while its second object is still
  unknown adds that object's voxels once; they never become established, so when the second object's own mask
  comes it starts an instance of its own instead of following the first;
- a mask of which a second instance holds at least `merged_share` of the voxels, counting those the first does
  not hold, shows two objects at once (a merged mask): it is skipped, so that it does not fuse the two (voxels
  both hold are where two objects touch or one stands in the other, as a can in a bowl);
- any other mask starts a new instance;
- two instances that come to share at least `merge_overlap` of the smaller one's established voxels (voxels
  established in both) are one object seen first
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
    established_frames: int = 2


def voxel_keys(points: np.ndarray, voxel_size_m: float) -> np.ndarray:
    """Unique int64 keys of the voxels that (N, 3) world points fall in."""
    cells = np.floor(np.asarray(points[:, :3], np.float64) / voxel_size_m).astype(np.int64) + (1 << 20)
    return np.unique((cells[:, 0] << 42) | (cells[:, 1] << 21) | cells[:, 2])


class MaskTracker:
    """Assigns each frame's masks to trial-consistent instance ids (1, 2, ...)."""

    def __init__(self, config: TrackingConfig = TrackingConfig()):
        self.config = config
        self._support: dict[int, Counter[int]] = {}  # instance -> {voxel key: frames its masks covered it in}
        self._frames: Counter[int] = Counter()  # instance -> frames it was seen in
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
            holders = [{owner for owner in self._owners.get(key, ()) if self._established(owner, key)}
                       for key in mask_keys.tolist()]
            best = Counter(owner for owners in holders for owner in owners).most_common(1)
            if best and best[0][1] >= self.config.min_overlap * len(mask_keys):
                instance = best[0][0]
                second = Counter(owner for owners in holders if instance not in owners for owner in owners)
                if second and second.most_common(1)[0][1] >= self.config.merged_share * len(mask_keys):
                    self.skipped_merged_masks += 1
                    continue
                assigned[label] = instance
            else:
                assigned[label] = self._next_id
                self._next_id += 1
        for instance in set(assigned.values()):
            frame_keys = np.unique(np.concatenate([keys[label] for label, i in assigned.items() if i == instance]))
            self._add(instance, frame_keys)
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

    def _established(self, instance_id: int, key: int) -> bool:
        needed = min(self.config.established_frames, self._frames[instance_id])
        return self._support[instance_id][key] >= needed

    def _established_voxels(self, instance_id: int) -> list[int]:
        return [key for key in self._support[instance_id] if self._established(instance_id, key)]

    def _add(self, instance_id: int, keys: np.ndarray) -> None:
        """One frame's voxels of an instance (the union of its masks in that frame)."""
        support = self._support.setdefault(instance_id, Counter())
        for key in keys.tolist():
            if key not in support:
                self._owners.setdefault(key, set()).add(instance_id)
            support[key] += 1
        self._frames[instance_id] += 1

    def _merge_overlapping(self, touched: set[int]) -> None:
        for instance in sorted(touched):
            instance = self.resolve(instance)
            voxels = self._established_voxels(instance)
            shared = Counter(other for key in voxels for other in self._owners[key]
                             if other != instance and self._established(other, key))
            for other, count in shared.most_common():
                if (min(instance, other), max(instance, other)) in self._apart:
                    continue
                if count >= self.config.merge_overlap * min(len(voxels), len(self._established_voxels(other))):
                    older, younger = min(instance, other), max(instance, other)
                    self._absorb(older, younger)
                    instance = older
                    voxels = self._established_voxels(older)

    def _absorb(self, older: int, younger: int) -> None:
        self._apart |= {(min(older, b if a == younger else a), max(older, b if a == younger else a))
                        for a, b in self._apart if younger in (a, b)}
        for key, count in self._support.pop(younger).items():
            owners = self._owners[key]
            owners.discard(younger)
            owners.add(older)
            self._support[older][key] += count
        self._frames[older] += self._frames.pop(younger)
        self._merged[younger] = older
