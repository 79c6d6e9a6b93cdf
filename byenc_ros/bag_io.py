"""Trial bags: read the five contract topics into Frames, write Frames as a contract bag.

A trial is a rosbag2 directory (metadata.yaml + .mcap files) or a bare .mcap file. Messages are
read with the official mcap reader and deserialised with the rosbags Jazzy typestore; bags are
written with rosbags (MCAP storage, bag format 9).
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from mcap.reader import make_reader
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode
from rosbags.typesys import Stores, get_typestore

from byenc_ros.conversions import (
    ConversionError,
    MessageFields,
    frame_from_messages,
    frame_message_fields,
    stamp_to_ns,
)
from byenc_ros.frames import Frame
from byenc_ros.sync import FRAME_KEYS, FrameSynchronizer

LOGGER = logging.getLogger("byenc_ros.bag_io")
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
WORLD_FRAME = "map"
CAMERA_FRAME = "camera_color_optical_frame"


@dataclass(frozen=True)
class TrialTopics:
    """Topic names of the trial contract (defaults as fixed by the contract)."""

    color: str = "/camera/color/image_raw"
    depth: str = "/camera/depth/image_raw"
    instances: str = "/camera/instances/image_raw"
    camera_info: str = "/camera/color/camera_info"
    pose: str = "/camera/pose"

    def by_key(self) -> dict[str, str]:
        """Synchroniser key -> topic name."""
        return {key: getattr(self, key) for key in FRAME_KEYS}


TOPIC_TYPES = {
    "color": "sensor_msgs/msg/Image",
    "depth": "sensor_msgs/msg/Image",
    "instances": "sensor_msgs/msg/Image",
    "camera_info": "sensor_msgs/msg/CameraInfo",
    "pose": "geometry_msgs/msg/PoseStamped",
}


class BagError(RuntimeError):
    """A bag that cannot be read as a trial."""


@dataclass(frozen=True)
class BagMessage:
    """One serialised message from a bag."""

    topic: str
    msgtype: str
    log_time_ns: int
    data: bytes

    def decode(self) -> Any:
        """Deserialise with the Jazzy typestore."""
        return TYPESTORE.deserialize_cdr(self.data, self.msgtype)


def mcap_files(path: Path) -> list[Path]:
    """The .mcap files of a rosbag2 directory (in metadata order) or the bare file itself."""
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise BagError(f"{path}: no such bag")
    metadata = path / "metadata.yaml"
    if metadata.exists():
        info = yaml.safe_load(metadata.read_text())["rosbag2_bagfile_information"]
        files = [path / name for name in info.get("relative_file_paths", [])]
        if files and all(f.suffix == ".mcap" and f.exists() for f in files):
            return files
    files = sorted(path.glob("*.mcap"))
    if not files:
        raise BagError(f"{path}: no .mcap file in the bag directory")
    return files


def bag_topics(path: Path) -> dict[str, str]:
    """Topic -> message type of every channel in the bag."""
    topics: dict[str, str] = {}
    for file in mcap_files(path):
        with file.open("rb") as stream:
            summary = make_reader(stream).get_summary()
        if summary is None:
            continue
        for channel in summary.channels.values():
            topics[channel.topic] = summary.schemas[channel.schema_id].name
    return topics


def iter_bag_messages(path: Path, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
    """Serialised messages in log-time order, optionally only of some topics."""
    wanted = None if topics is None else list(topics)
    for file in mcap_files(path):
        with file.open("rb") as stream:
            reader = make_reader(stream)
            for schema, channel, message in reader.iter_messages(topics=wanted, log_time_order=True):
                if schema is None:
                    continue
                yield BagMessage(channel.topic, schema.name, message.log_time, message.data)


@dataclass
class ReadStats:
    """What a trial read produced and what it skipped, by reason."""

    frames: int = 0
    skipped: Counter = field(default_factory=Counter)

    @property
    def skipped_total(self) -> int:
        return sum(self.skipped.values())


class TrialReader:
    """Iterates the usable Frames of a trial bag; unusable frames are warned about once and counted."""

    def __init__(self, path: Path, topics: TrialTopics = TrialTopics(), slop_s: float = 0.02):
        self.path = Path(path)
        self.topics = topics
        self.slop_ns = int(round(slop_s * 1e9))
        self.stats = ReadStats()

    def __iter__(self) -> Iterator[Frame]:
        key_of_topic = {topic: key for key, topic in self.topics.by_key().items()}
        present = bag_topics(self.path)
        if not set(key_of_topic) & set(present):
            listing = ", ".join(f"{t} [{m}]" for t, m in sorted(present.items())) or "none"
            raise BagError(
                f"{self.path}: none of the trial topics {sorted(key_of_topic)} are in the bag; it has: {listing}"
            )
        synchronizer = FrameSynchronizer(slop_ns=self.slop_ns, queue_size=1000)
        for bag_message in iter_bag_messages(self.path, key_of_topic):
            message = bag_message.decode()
            result = synchronizer.push(key_of_topic[bag_message.topic], stamp_to_ns(message.header.stamp), message)
            for problem in result.problems:
                self._skip("unsynchronised", problem)
            for matched in result.matched:
                try:
                    frame = frame_from_messages(*(matched[key] for key in FRAME_KEYS))
                except ConversionError as error:
                    stamp = stamp_to_ns(matched["color"].header.stamp)
                    self._skip(str(error), f"frame {stamp}: {error}")
                    continue
                self.stats.frames += 1
                yield frame
        leftover = max(synchronizer.pending().values(), default=0)
        if leftover:
            self._skip("incomplete", f"{leftover} frame(s) at the end of the bag lack some topics")

    def _skip(self, reason: str, detail: str) -> None:
        self.stats.skipped[reason] += 1
        LOGGER.warning("%s: skipped %s", self.path.name, detail)


def bag_message(spec: MessageFields) -> Any:
    """MessageFields -> the rosbags Jazzy typestore message (nested messages built first)."""
    return TYPESTORE.types[spec.type_name](**{
        name: bag_message(value) if isinstance(value, MessageFields) else value for name, value in spec.fields.items()
    })


def frame_messages(frame: Frame) -> dict[str, Any]:
    """Frame -> rosbags messages of the five contract topics (key -> message)."""
    return {key: bag_message(spec) for key, spec in frame_message_fields(frame, CAMERA_FRAME, WORLD_FRAME).items()}


def write_trial(path: Path, frames: Iterable[Frame], topics: TrialTopics = TrialTopics()) -> int:
    """Write Frames as a contract trial bag (rosbag2 directory, MCAP with zstd chunks); returns the frame count."""
    path = Path(path)
    if path.exists():
        raise BagError(f"{path} exists already")
    path.parent.mkdir(parents=True, exist_ok=True)
    count = 0
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    with writer:
        connections = {
            key: writer.add_connection(topic, TOPIC_TYPES[key], typestore=TYPESTORE)
            for key, topic in topics.by_key().items()
        }
        for frame in frames:
            try:
                messages = frame_messages(frame)
            except ConversionError as error:
                raise BagError(str(error)) from error
            for key, message in messages.items():
                data = TYPESTORE.serialize_cdr(message, TOPIC_TYPES[key])
                writer.write(connections[key], frame.stamp_ns, bytes(data))
            count += 1
    return count
