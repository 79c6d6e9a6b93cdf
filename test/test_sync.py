"""FrameSynchronizer: exact and approximate pairing, drops, out-of-order and duplicate stamps."""

from __future__ import annotations

from byenc_ros.sync import FRAME_KEYS, FrameSynchronizer

MS = 1_000_000


def push_frame(sync: FrameSynchronizer, stamp_ns: int, offsets_ms: dict[str, float] | None = None) -> list:
    matched = []
    for key in FRAME_KEYS:
        stamp = stamp_ns + int((offsets_ms or {}).get(key, 0) * MS)
        matched += sync.push(key, stamp, (key, stamp)).matched
    return matched


def test_exact_stamps_pair_in_any_arrival_order():
    sync = FrameSynchronizer()
    assert sync.push("pose", 100 * MS, "p").matched == []
    for key in ("depth", "camera_info", "instances"):
        assert sync.push(key, 100 * MS, key).matched == []
    result = sync.push("color", 100 * MS, "c")
    assert result.matched == [{"color": "c", "depth": "depth", "instances": "instances",
                               "camera_info": "camera_info", "pose": "p"}]
    assert sync.pending() == dict.fromkeys(FRAME_KEYS, 0)


def test_approximate_stamps_within_slop_pair_and_nearest_wins():
    sync = FrameSynchronizer(slop_ns=20 * MS)
    sync.push("depth", 95 * MS, "far")
    matched = push_frame(sync, 100 * MS, {"depth": 3, "pose": -12})
    assert len(matched) == 1
    assert matched[0]["depth"] == ("depth", 103 * MS)
    assert matched[0]["pose"] == ("pose", 88 * MS)


def test_stream_outside_slop_drops_the_frame_and_later_frames_still_pair():
    sync = FrameSynchronizer(slop_ns=5 * MS)
    problems = sync.push("color", 100 * MS, "lonely").problems
    for key in FRAME_KEYS[1:]:
        problems += sync.push(key, 130 * MS, key).problems
    result = sync.push("color", 130 * MS, "c")
    assert problems == ["frame 100000000: no depth, instances, camera_info, pose within slop, dropped"]
    assert sync.dropped == 1
    assert len(result.matched) == 1 and result.matched[0]["color"] == "c"


def test_out_of_order_and_duplicate_stamps_are_reported():
    sync = FrameSynchronizer(slop_ns=10 * MS)
    assert len(push_frame(sync, 200 * MS)) == 1
    result = sync.push("color", 100 * MS, "old")
    assert result.problems and "out-of-order" in result.problems[0]
    sync.push("depth", 300 * MS, "d")
    result = sync.push("depth", 300 * MS, "d again")
    assert result.problems and "duplicate stamp" in result.problems[0]
    assert len(push_frame(sync, 400 * MS)) == 1


def test_queue_limit_bounds_memory():
    sync = FrameSynchronizer(queue_size=3)
    for n in range(10):
        sync.push("color", n * 100 * MS, n)
    assert sync.pending()["color"] == 3


def test_a_repeated_complete_frame_is_a_duplicate():
    sync = FrameSynchronizer(slop_ns=10 * MS)
    assert len(push_frame(sync, 200 * MS)) == 1
    problems = [p for key in FRAME_KEYS for p in sync.push(key, 200 * MS, key).problems]
    assert len(problems) == 5 and all("duplicate stamp" in p for p in problems)
    assert sync.pending() == dict.fromkeys(FRAME_KEYS, 0)
