"""Pure helpers of the live nodes (no rclpy): warnings throttled per problem kind, frame checks, the count
of the frames an input stream showed, and a worker thread for the newest of a stream of inputs."""

from __future__ import annotations

import bisect
import re
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Generic, TypeVar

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


@dataclass(frozen=True)
class FrameCounts:
    """What the mapper saw of a trial: frames with any message (`seen`), frames it mapped and published, and
    frames missing from the regular stamp sequence (nothing of them arrived)."""

    seen: int
    mapped: int
    missing: int

    @property
    def expected(self) -> int:
        """Frames the trial had, as far as the stamps tell."""
        return self.seen + self.missing


MAX_PERIOD_DIVISOR = 4  # the shortest step between the stamps seen may span this many frame periods
PERIOD_TOLERANCE = 0.25  # of a period: how far a step may lie from a whole number of periods (stamp jitter)
DIVISOR_COST = 0.05  # per divisor above 1: the share of the steps a shorter period must fit beyond a longer one
MAX_MISFIT_SHARE = 0.25  # more steps than this off every period tried: an irregular stream
SINGLE_STEP_RATIO = 1.5  # an irregular stream: steps below this many shortest steps are single periods
PERIOD_WINDOW = 2000  # latest steps the ledger finds the period from (its fit is a Python loop per step)


def fitted_period(ordered_steps: np.ndarray, period: float) -> tuple[float, int]:
    """A period refined from a first guess, step by step, shortest first, as the sum of the steps that lie
    within PERIOD_TOLERANCE of a whole number of periods over those numbers; and how many steps did not."""
    total, periods, misfits = 0.0, 0, 0
    for step in ordered_steps:
        multiple = max(int(round(step / period)), 1)
        if abs(step / period - multiple) > PERIOD_TOLERANCE:
            misfits += 1
            continue
        total, periods = total + step, periods + multiple
        period = total / periods
    return float(period), misfits


def frame_period(steps: np.ndarray) -> float:
    """The frame period of a stream from the steps between the stamps that arrived [same unit]. Candidates are
    the shortest step divided by 1, 2, ... MAX_PERIOD_DIVISOR (`fitted_period`); each costs the share of the
    steps it does not fit, plus DIVISOR_COST per divisor above 1, and the cheapest is taken. Two consecutive
    frames need not have arrived (steps of 2 and 3 periods give the period), and one step off the grid (a frame
    stamped late) in more than 1 / DIVISOR_COST steps does not shorten the period. A stream that no candidate
    fits but for MAX_MISFIT_SHARE of its steps (an irregular rate) takes the median of its steps below
    SINGLE_STEP_RATIO times the shortest."""
    ordered = np.sort(np.asarray(steps, dtype=np.float64))
    candidates = [fitted_period(ordered, ordered[0] / divisor) for divisor in range(1, MAX_PERIOD_DIVISOR + 1)]
    costs = [misfits / len(ordered) + DIVISOR_COST * d for d, (_, misfits) in enumerate(candidates)]
    period, misfits = candidates[int(np.argmin(costs))]
    if misfits > MAX_MISFIT_SHARE * len(ordered):
        return float(np.median(ordered[ordered < SINGLE_STEP_RATIO * ordered[0]]))
    return period


class FrameLedger:
    """Distinct frame stamps (within the slop) seen on any frame topic, and the frames mapped. Frames of which
    nothing arrived are the gaps in the sequence: steps of several frame periods (`frame_period` of the latest
    PERIOD_WINDOW steps, so a counts() call of an hour-long stream costs what one of a few minutes does)."""

    def __init__(self, slop_ns: int):
        self.slop_ns = int(slop_ns)
        self._stamps: list[int] = []
        self.mapped = 0

    def see(self, stamp_ns: int) -> None:
        """A message of a frame arrived."""
        i = bisect.bisect_left(self._stamps, stamp_ns - self.slop_ns)
        if i < len(self._stamps) and self._stamps[i] <= stamp_ns + self.slop_ns:
            return
        self._stamps.insert(i, int(stamp_ns))

    @property
    def span_ns(self) -> tuple[int, int] | None:
        """The first and the last frame stamp seen."""
        return (self._stamps[0], self._stamps[-1]) if self._stamps else None

    def counts(self) -> FrameCounts:
        missing = 0
        if len(self._stamps) >= 3:
            steps = np.diff(np.asarray(self._stamps, dtype=np.int64))
            missing = int(np.maximum(np.rint(steps / frame_period(steps[-PERIOD_WINDOW:])) - 1, 0).sum())
        return FrameCounts(len(self._stamps), self.mapped, missing)


Item = TypeVar("Item")


class LatestOnlyWorker(Generic[Item]):
    """Runs `work(item)` on a thread of its own, one item at a time; an item submitted while an earlier one still
    waits replaces it (only the newest instance map matters). An exception of `work` goes to `on_error`, and the
    worker goes on with the next item."""

    def __init__(self, work: Callable[[Item], None], on_error: Callable[[Exception], None], name: str) -> None:
        self._work, self._on_error = work, on_error
        self._pending: list[Item] = []  # at most one
        self._busy = False
        self._closed = False
        self._condition = threading.Condition()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, item: Item) -> None:
        with self._condition:
            self._pending[:] = [item]
            self._condition.notify_all()

    def wait_idle(self, timeout_s: float) -> bool:
        """Block until nothing waits or runs (True), or timeout_s passed (False)."""
        with self._condition:
            return self._condition.wait_for(lambda: not self._pending and not self._busy, timeout_s)

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop after the item that runs now (a waiting one is dropped)."""
        with self._condition:
            self._closed = True
            self._pending.clear()
            self._condition.notify_all()
        self._thread.join(timeout_s)

    def _run(self) -> None:
        while True:
            with self._condition:
                self._condition.wait_for(lambda: self._pending or self._closed)
                if self._closed:
                    return
                item, self._busy = self._pending.pop(), True
            try:
                self._work(item)
            except Exception as error:  # noqa: BLE001 - reported; the next item still runs
                self._on_error(error)
            finally:
                with self._condition:
                    self._busy = False
                    self._condition.notify_all()
