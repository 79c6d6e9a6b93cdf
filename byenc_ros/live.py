"""Pure helpers of the live nodes (no rclpy): warnings throttled per problem kind, and frame checks."""

from __future__ import annotations

import re

import numpy as np

from byenc_ros.frames import Frame

_NUMBER = re.compile(r"[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?")


def problem_kind(message: str) -> str:
    """The message with its numbers masked: 'frame 12: pose quaternion ... (norm 1.2)' -> one kind."""
    return _NUMBER.sub("#", message)


class WarningThrottle:
    """At most one warning per problem kind and period; counts what it held back."""

    def __init__(self, period_s: float):
        self.period_s = float(period_s)
        self._last_s: dict[str, float] = {}
        self._held: dict[str, int] = {}

    def admit(self, message: str, now_s: float) -> int | None:
        """None: hold this one back. Otherwise log it; the number held back since the last one of its kind."""
        kind = problem_kind(message)
        last = self._last_s.get(kind)
        if last is not None and now_s - last < self.period_s:
            self._held[kind] = self._held.get(kind, 0) + 1
            return None
        self._last_s[kind] = now_s
        return self._held.pop(kind, 0)


def frame_problems(frame: Frame) -> list[str]:
    """What makes a converted frame useless for the map (empty mask, no valid depth under the masks)."""
    masked = frame.instances > 0
    if not masked.any():
        return ["instance mask is empty (all zero): no objects in this frame"]
    depth = frame.depth_m[masked]
    if not (np.isfinite(depth) & (depth > 0)).any():
        return [f"depth is invalid (NaN, inf or 0) at all {int(masked.sum())} masked pixels"]
    return []
