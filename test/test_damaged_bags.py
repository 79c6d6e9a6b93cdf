"""Cut-off and damaged bags: a recording cut at any byte is read up to its last complete message (a prefix of the
full bag's frames, one warning), by the readers and by build_map / trainer / evaluate / play; an empty, non-MCAP,
topic-less or wrongly typed bag is one error line and exit status 2."""

from __future__ import annotations

import logging
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from ros_helpers import ros_environment
from rosbags.rosbag2 import StoragePlugin, Writer

from byenc_ros.bag_io import TYPESTORE, BagError, TrialReader, iter_bag_messages
from byenc_ros.cli import build_map, evaluate, trainer
from byenc_ros.frames import Frame
from byenc_ros.sim.simulator import simulate

TINY_TRAINING = {"arch": "pointnet", "encoder": {"point_widths": [32, 64, 128], "global_widths": [64]},
                 "num_points": 64, "batch_size": 16, "max_iterations": 10, "val_every": 5, "progress": False,
                 "device": "cpu", "num_threads": 2}
CHUNK_OPCODE = 0x06
PLAY = (sys.executable, "-m", "byenc_ros.cli.play")


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("scene")
    simulate(out, 21, frames=24, width=320, height=240, num_objects=5, add=0, remove=0)
    return out


@pytest.fixture(scope="module")
def full_frames(scene: Path) -> list[Frame]:
    return list(TrialReader(scene / "reference"))


def mcap_of(bag: Path) -> Path:
    return next(bag.glob("*.mcap"))


def chunk_spans(file: Path) -> list[tuple[int, int]]:
    """(start, end) byte offsets of every Chunk record of an MCAP file (after the 8-byte magic: opcode u8,
    length u64, content)."""
    data = file.read_bytes()
    spans, offset = [], 8
    while offset + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, offset)
        if opcode == CHUNK_OPCODE:
            spans.append((offset, offset + 9 + length))
        offset += 9 + length
    return spans


def cut_copy(bag: Path, out: Path, size: int, metadata: bool) -> Path:
    """A copy of the bag whose .mcap ends after `size` bytes, as a battery that died leaves it."""
    out.mkdir()
    source = mcap_of(bag)
    (out / source.name).write_bytes(source.read_bytes()[:size])
    if metadata:
        shutil.copy(bag / "metadata.yaml", out / "metadata.yaml")
    return out


def same_frames(read: list[Frame], full: list[Frame]) -> bool:
    return all(a.stamp_ns == b.stamp_ns and np.array_equal(a.rgb, b.rgb) and np.array_equal(a.depth_m, b.depth_m,
               equal_nan=True) and np.array_equal(a.instances, b.instances) and np.allclose(a.T_world_cam,
               b.T_world_cam) for a, b in zip(read, full, strict=True))


@pytest.mark.parametrize("where", ["inside a chunk", "between chunks", "inside a record header", "no footer"])
@pytest.mark.parametrize("metadata", [True, False], ids=["with metadata.yaml", "bare"])
def test_a_bag_cut_at_any_byte_reads_a_prefix_of_its_frames_with_one_warning(
        scene: Path, full_frames: list[Frame], tmp_path: Path, caplog: pytest.LogCaptureFixture, where: str,
        metadata: bool):
    bag = scene / "reference"
    spans = chunk_spans(mcap_of(bag))
    assert len(spans) >= 8
    middle_start, middle_end = spans[len(spans) // 2]
    size = {"inside a chunk": (middle_start + middle_end) // 2, "between chunks": middle_end,
            "inside a record header": middle_start + 5, "no footer": spans[-1][1]}[where]
    cut = cut_copy(bag, tmp_path / "cut", size, metadata)
    caplog.set_level(logging.WARNING, logger="byenc_ros.bag_io")
    reader = TrialReader(cut)
    read = list(reader)
    assert 0 < len(read) <= len(full_frames)
    if where != "no footer":
        assert len(read) < len(full_frames)
    assert same_frames(read, full_frames[:len(read)])
    assert reader.stats.frames == len(read) and reader.stats.cut_offs
    warnings = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1 and "cut off" in warnings[0] and f"{len(read)} frames used" in warnings[0], warnings


def test_every_command_works_on_a_cut_off_bag(scene: Path, full_frames: list[Frame], tmp_path: Path,
                                              capsys: pytest.CaptureFixture):
    spans = chunk_spans(mcap_of(scene / "reference"))
    reference = cut_copy(scene / "reference", tmp_path / "reference", (spans[-5][0] + spans[-5][1]) // 2, True)
    spans = chunk_spans(mcap_of(scene / "new"))
    new = cut_copy(scene / "new", tmp_path / "new", spans[-3][0] + 3, False)
    assert build_map.main(["--bag", str(reference), "--out", str(tmp_path / "map")]) == 0
    used = len(list(TrialReader(reference)))
    assert f"frames used: {used}," in capsys.readouterr().out and used < len(full_frames)
    config = tmp_path / "tiny.yaml"
    config.write_text(yaml.safe_dump(TINY_TRAINING))
    model = tmp_path / "model"
    assert trainer.main(["--bag", str(reference), "--out", str(model), "--config", str(config),
                         "--no-progress"]) == 0
    output = tmp_path / "associations.json"
    assert evaluate.main(["--model", str(model), "--bag", str(new), "--device", "cpu", "--output",
                          str(output)]) == 0
    assert output.exists()
    expected = sum(1 for _ in iter_bag_messages(new, cut_offs=[]))
    played = subprocess.run([*PLAY, "--bag", str(new), "--rate", "50", "--linger", "0", "--no-progress"],
                            env=ros_environment(61), capture_output=True, text=True, timeout=120)
    assert played.returncode == 0, played.stderr
    assert "cut off" in played.stderr and f"{expected} messages played" in played.stderr, played.stderr


def write_bag_of(path: Path, topic: str, msgtype: str, message: object) -> Path:
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    with writer:
        connection = writer.add_connection(topic, msgtype, typestore=TYPESTORE)
        writer.write(connection, 1, bytes(TYPESTORE.serialize_cdr(message, msgtype)))
    return path


def bad_bags(tmp_path: Path, scene: Path) -> dict[str, Path]:
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    text = tmp_path / "notes.mcap"
    text.write_text("this is not a bag\n" * 10)
    String = TYPESTORE.types["std_msgs/msg/String"]
    no_topics = write_bag_of(tmp_path / "chatter", "/chatter", "std_msgs/msg/String", String(data="hi"))
    wrong_type = write_bag_of(tmp_path / "wrong", "/camera/color/image_raw", "std_msgs/msg/String", String(data="x"))
    return {"zero bytes": empty, "not MCAP": text, "none of the topics": no_topics, "a topic of the wrong type":
            wrong_type}


def test_unreadable_bags_are_one_error_line_and_exit_status_2(scene: Path, tmp_path: Path,
                                                              capsys: pytest.CaptureFixture):
    config = tmp_path / "tiny.yaml"
    config.write_text(yaml.safe_dump(TINY_TRAINING))
    model = tmp_path / "model"
    assert trainer.main(["--bag", str(scene / "reference"), "--out", str(model), "--config", str(config),
                         "--no-progress"]) == 0
    capsys.readouterr()
    for kind, bag in bad_bags(tmp_path, scene).items():
        commands = {"build_map": ["--bag", str(bag), "--out", str(tmp_path / "m")],
                    "trainer": ["--bag", str(bag), "--out", str(tmp_path / "t"), "--config", str(config),
                                "--no-progress"],
                    "evaluate": ["--model", str(model), "--bag", str(bag), "--device", "cpu", "--no-progress"]}
        for name, argv in commands.items():
            command = {"build_map": build_map, "trainer": trainer, "evaluate": evaluate}[name]
            assert command.main(argv) == 2, (kind, name)
            error = capsys.readouterr().err.strip().splitlines()
            assert len(error) == 1 and "Traceback" not in error[0] and str(bag) in error[0], (kind, name, error)
        if kind in ("zero bytes", "not MCAP"):
            with pytest.raises(BagError):
                list(iter_bag_messages(bag))
            played = subprocess.run([*PLAY, "--bag", str(bag), "--no-progress"],
                                    env=ros_environment(62), capture_output=True, text=True, timeout=60)
            assert played.returncode == 2 and "Traceback" not in played.stderr, played.stderr
            assert len(played.stderr.strip().splitlines()) == 1, played.stderr
