"""Approximate-time synchronisation of the five per-frame contract messages.

message_filters is not available as a wheel; this is a small, deterministic replacement used by the
offline bag reader and the live mapper alike. Exact stamps always win; otherwise each stream's
message nearest to a pivot stamp within `slop_ns` is taken.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field
from typing import Any

FRAME_KEYS: tuple[str, ...] = ("color", "depth", "instances", "camera_info", "pose")


@dataclass
class SyncResult:
    """What one push produced: complete message sets (key -> message) and problem descriptions."""

    matched: list[dict[str, Any]] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)


class FrameSynchronizer:
    """Groups messages of several streams whose stamps agree within a slop."""

    def __init__(self, keys: tuple[str, ...] = FRAME_KEYS, slop_ns: int = 20_000_000, queue_size: int = 30):
        self.keys = keys
        self.slop_ns = int(slop_ns)
        self.queue_size = int(queue_size)
        self._stamps: dict[str, list[int]] = {key: [] for key in keys}
        self._messages: dict[str, list[Any]] = {key: [] for key in keys}
        self._last_emitted_ns: int | None = None
        self.dropped = 0

    def push(self, key: str, stamp_ns: int, message: Any) -> SyncResult:
        """Add one message; returns the sets it completed and any problems (out of order, duplicate)."""
        result = SyncResult()
        stamps, messages = self._stamps[key], self._messages[key]
        if self._last_emitted_ns is not None and stamp_ns <= self._last_emitted_ns:
            problem = "duplicate stamp" if stamp_ns == self._last_emitted_ns else "out-of-order stamp"
            result.problems.append(f"{key}: {problem} {stamp_ns} (not newer than the last frame), dropped")
            self.dropped += 1
            return result
        position = bisect.bisect_left(stamps, stamp_ns)
        if position < len(stamps) and stamps[position] == stamp_ns:
            result.problems.append(f"{key}: duplicate stamp {stamp_ns}, dropped")
            self.dropped += 1
            return result
        stamps.insert(position, stamp_ns)
        messages.insert(position, message)
        if len(stamps) > self.queue_size:
            del stamps[0], messages[0]
            self.dropped += 1
            result.problems.append(f"{key}: queue full ({self.queue_size}), oldest message dropped")
        self._match(result)
        return result

    def pending(self) -> dict[str, int]:
        """Messages waiting for partners, per key."""
        return {key: len(stamps) for key, stamps in self._stamps.items()}

    def _nearest(self, key: str, pivot_ns: int) -> int | None:
        stamps = self._stamps[key]
        position = bisect.bisect_left(stamps, pivot_ns)
        candidates = [i for i in (position - 1, position) if 0 <= i < len(stamps)]
        best = min(candidates, key=lambda i: abs(stamps[i] - pivot_ns), default=None)
        if best is None or abs(stamps[best] - pivot_ns) > self.slop_ns:
            return None
        return best

    def _match(self, result: SyncResult) -> None:
        pivot_key = self.keys[0]
        while self._stamps[pivot_key]:
            pivot_ns = self._stamps[pivot_key][0]
            chosen = {key: self._nearest(key, pivot_ns) for key in self.keys}
            if all(index is not None for index in chosen.values()):
                matched = {key: self._messages[key][index] for key, index in chosen.items()}
                for key, index in chosen.items():
                    self._discard_through(key, index)
                self._last_emitted_ns = pivot_ns
                result.matched.append(matched)
                continue
            if self._can_never_complete(pivot_ns, chosen):
                missing = [key for key, index in chosen.items() if index is None]
                result.problems.append(f"frame {pivot_ns}: no {', '.join(missing)} within slop, dropped")
                self._discard_through(pivot_key, 0)
                self.dropped += 1
                continue
            break

    def _can_never_complete(self, pivot_ns: int, chosen: dict[str, int | None]) -> bool:
        """A missing stream already moved past pivot + slop, so no partner can still arrive."""
        return any(
            index is None and self._stamps[key] and self._stamps[key][-1] > pivot_ns + self.slop_ns
            for key, index in chosen.items()
        )

    def _discard_through(self, key: str, index: int) -> None:
        self.dropped += index
        del self._stamps[key][: index + 1], self._messages[key][: index + 1]
