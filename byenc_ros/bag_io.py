"""Trial bags: read a trial's topics into Frames, write Frames as a trial bag.

A trial is a rosbag2 directory (metadata.yaml + .mcap files) or a bare .mcap file. Messages are
read with the official mcap reader and deserialised with the rosbags Jazzy typestore; a file whose recording was
cut off (no summary or footer: the battery died) is read linearly up to its last complete record. Bags are
written with rosbags (MCAP storage, bag format 9). Images may be raw or compressed (each topic's type in
the bag decides), camera poses PoseStamped, /tf or odometry (byenc_ros.frame_assembly).
"""

from __future__ import annotations

import logging
import struct
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Channel, Schema
from mcap.stream_reader import MAGIC_SIZE, StreamReader
from mcap.summary import Summary
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode
from rosbags.typesys import Stores, get_typestore

from byenc_ros.compressed import (
    compressed_colour_data,
    compressed_depth_data,
    compressed_image_message_fields,
    compressed_instances_data,
)
from byenc_ros.conversions import (
    ConversionError,
    MessageFields,
    frame_message_fields,
    odometry_message_fields,
    pose_values_to_matrix,
    tf_message_fields,
)
from byenc_ros.frame_assembly import (
    COMPRESSED_TYPE,
    IMAGE_TYPE,
    MESSAGE_TYPES,
    POSE_SOURCES,
    TRANSFORM_KEYS,
    AssemblyResult,
    FrameAssembler,
    PoseSourceConfig,
)
from byenc_ros.frames import Frame
from byenc_ros.sync import FRAME_KEYS
from byenc_ros.transforms import interpolate

LOGGER = logging.getLogger("byenc_ros.bag_io")
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
WORLD_FRAME = "map"
CAMERA_FRAME = "camera_color_optical_frame"
BASE_FRAME = "base_link"
# where written tf / odometry bags carry the camera on base_link: 10 cm ahead, 5 cm up, optical axes (z forward)
CAMERA_IN_BASE = (0.1, 0.0, 0.05, -0.5, 0.5, -0.5, 0.5)
TRANSFORM_LEAD_NS = 23_000_000  # written transforms are stamped this long before each image (not with it)


@dataclass(frozen=True)
class TrialTopics:
    """Topic names of a trial (defaults as fixed by the contract); tf, tf_static and odometry are read only with
    those pose sources."""

    color: str = "/camera/color/image_raw"
    depth: str = "/camera/depth/image_raw"
    instances: str = "/camera/instances/image_raw"
    camera_info: str = "/camera/color/camera_info"
    pose: str = "/camera/pose"
    tf: str = "/tf"
    tf_static: str = "/tf_static"
    odometry: str = "/odom"

    def by_key(self, keys: Iterable[str] = FRAME_KEYS + TRANSFORM_KEYS) -> dict[str, str]:
        """Stream key -> topic name."""
        return {key: getattr(self, key) for key in keys}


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


MCAP_MAGIC = b"\x89MCAP0\r\n"
READ_ERRORS = (McapError, OSError, struct.error, ValueError)  # what a damaged file raises in the mcap reader


def _summary(file: Path, stream: Any) -> Summary | None:
    """The file's summary section; None when the file was cut off (no readable footer). BagError when the
    file is empty or not MCAP at all."""
    magic = stream.read(MAGIC_SIZE)
    if not magic:
        raise BagError(f"{file}: empty file")
    if magic != MCAP_MAGIC:
        raise BagError(f"{file}: not an MCAP file")
    stream.seek(0)
    try:
        return make_reader(stream).get_summary()
    except READ_ERRORS:
        return None
    finally:
        stream.seek(0)


def bag_topics(path: Path) -> dict[str, str]:
    """Topic -> message type of every channel in the bag (of a cut-off file: of the channels it still has)."""
    topics: dict[str, str] = {}
    for file in mcap_files(path):
        with file.open("rb") as stream:
            summary = _summary(file, stream)
            if summary is not None:
                for channel in summary.channels.values():
                    topics[channel.topic] = summary.schemas[channel.schema_id].name
                continue
            schemas: dict[int, str] = {}
            try:
                for record in StreamReader(stream).records:
                    if isinstance(record, Schema):
                        schemas[record.id] = record.name
                    elif isinstance(record, Channel) and record.schema_id in schemas:
                        topics[record.topic] = schemas[record.schema_id]
            except READ_ERRORS:
                pass
    return topics


def iter_bag_messages(path: Path, topics: Iterable[str] | None = None,
                      cut_offs: list[str] | None = None) -> Iterator[BagMessage]:
    """Serialised messages in log-time order, optionally only of some topics. A cut-off file gives its messages
    in recorded order up to its last complete record, and a note on `cut_offs`."""
    wanted = None if topics is None else list(topics)
    for file in mcap_files(path):
        with file.open("rb") as stream:
            whole = _summary(file, stream) is not None  # else cut off: read linearly, in recorded order
            reader = make_reader(stream) if whole else NonSeekingReader(stream)
            try:
                for schema, channel, message in reader.iter_messages(topics=wanted, log_time_order=whole):
                    if schema is not None:
                        yield BagMessage(channel.topic, schema.name, message.log_time, message.data)
            except READ_ERRORS as error:  # a cut-off file ends here; a whole one is damaged
                if whole:
                    raise BagError(f"{file}: damaged ({type(error).__name__}: {error})") from None
            if not whole and cut_offs is not None:
                cut_offs.append(f"{file.name} ({file.stat().st_size} bytes) is cut off (no summary or footer): "
                                "read up to its last complete record")


@dataclass
class ReadStats:
    """What a trial read produced and what it skipped, by reason."""

    frames: int = 0
    skipped: Counter = field(default_factory=Counter)
    cut_offs: list[str] = field(default_factory=list)  # the bag's files that were cut off

    @property
    def skipped_total(self) -> int:
        return sum(self.skipped.values())


class TrialReader:
    """Iterates the usable Frames of a trial bag; unusable frames are warned about once and counted."""

    def __init__(self, path: Path, topics: TrialTopics = TrialTopics(), slop_s: float = 0.02,
                 poses: PoseSourceConfig = PoseSourceConfig()):
        self.path = Path(path)
        self.topics = topics
        self.slop_ns = int(round(slop_s * 1e9))
        self.poses = poses
        self.stats = ReadStats()

    def _key_of_topic(self) -> dict[str, str]:
        """Topic -> stream key of the topics this pose source reads, checked against the bag's topics and types."""
        by_key = self.topics.by_key(self.poses.keys)
        key_of_topic = {topic: key for key, topic in by_key.items()}
        if len(key_of_topic) < len(by_key):
            shared = sorted({t for t in by_key.values() if list(by_key.values()).count(t) > 1})
            raise BagError(f"{self.path}: one topic for several streams: {', '.join(shared)}")
        present = bag_topics(self.path)
        listing = ", ".join(f"{t} [{m}]" for t, m in sorted(present.items())) or "none"
        if not set(key_of_topic) & set(present):
            raise BagError(f"{self.path}: none of the trial topics {sorted(key_of_topic)} are in the bag; it has: "
                           f"{listing}")
        for topic, key in key_of_topic.items():
            if topic in present and present[topic] not in MESSAGE_TYPES[key]:
                raise BagError(f"{self.path}: {topic} ({key}) is {present[topic]}, expected "
                               f"{' or '.join(MESSAGE_TYPES[key])}")
        missing = [f"{topic} ({key})" for topic, key in key_of_topic.items()
                   if topic not in present and key != "tf_static"]  # static transforms may come from an option
        if missing:
            raise BagError(f"{self.path}: no {', '.join(missing)} in the bag (pose source {self.poses.source}); "
                           f"it has: {listing}")
        if self.poses.source != "pose" and self.topics.pose in present and self.topics.pose not in key_of_topic:
            LOGGER.info("%s: %s is not read (pose source %s)", self.path.name, self.topics.pose, self.poses.source)
        return key_of_topic

    def __iter__(self) -> Iterator[Frame]:
        self.stats = ReadStats()
        key_of_topic = self._key_of_topic()
        assembler = FrameAssembler(self.poses, self.slop_ns, queue_size=1000)
        for bag_message in iter_bag_messages(self.path, key_of_topic, self.stats.cut_offs):
            yield from self._frames(assembler.push(key_of_topic[bag_message.topic], bag_message.decode()))
        yield from self._frames(assembler.finish())
        leftover = max(assembler.synchronizer.pending().values(), default=0)
        if self.stats.cut_offs:  # one warning: what was cut and what was used
            self.stats.skipped["incomplete"] += leftover
            LOGGER.warning("%s: %s; %d frames used%s", self.path.name, "; ".join(self.stats.cut_offs),
                           self.stats.frames, f", {leftover} incomplete at the end left out" if leftover else "")
        elif leftover:
            self._skip("incomplete", f"{leftover} frame(s) at the end of the bag lack some topics")

    def _frames(self, result: AssemblyResult) -> Iterator[Frame]:
        for reason, detail in result.problems:
            self._skip(reason, detail)
        self.stats.frames += len(result.frames)
        yield from result.frames

    def _skip(self, reason: str, detail: str) -> None:
        self.stats.skipped[reason] += 1
        LOGGER.warning("%s: skipped %s", self.path.name, detail)


def bag_message(spec: MessageFields) -> Any:
    """MessageFields -> the rosbags Jazzy typestore message (nested messages, also in lists, built first)."""

    def built(value: Any) -> Any:
        if isinstance(value, MessageFields):
            return bag_message(value)
        return [built(item) for item in value] if isinstance(value, list) else value

    return TYPESTORE.types[spec.type_name](**{name: built(value) for name, value in spec.fields.items()})


@dataclass(frozen=True)
class TrialFormat:
    """How write_trial records a trial. pose_source: the camera pose as PoseStamped ("pose"), as /tf
    (world -> base_link, stamped TRANSFORM_LEAD_NS before each image but the first and last, interpolated along
    the path) + /tf_static (base_link -> camera, CAMERA_IN_BASE) ("tf"), or as nav_msgs/Odometry of base_link at
    the same stamps, no /tf_static ("odometry"; the reader needs camera_in_base = CAMERA_IN_BASE). colour: raw |
    jpeg | png; depth: raw | png (compressedDepth 16UC1); masks: raw | png; a compressed stream goes on
    image_transport's sub-topic."""

    pose_source: str = "pose"
    colour: str = "raw"
    depth: str = "raw"
    masks: str = "raw"

    def __post_init__(self) -> None:
        for name, value, allowed in (("pose_source", self.pose_source, POSE_SOURCES),
                                     ("colour", self.colour, ("raw", "jpeg", "png")),
                                     ("depth", self.depth, ("raw", "png")), ("masks", self.masks, ("raw", "png"))):
            if value not in allowed:
                raise ValueError(f"trial format {name} '{value}' is not one of {', '.join(allowed)}")

    def topics(self, topics: TrialTopics) -> TrialTopics:
        """The topic names written: compressed streams on <topic>/compressed (depth: /compressedDepth)."""
        return replace(topics, **{key: f"{getattr(topics, key)}/{suffix}" for key, value, suffix in (
            ("color", self.colour, "compressed"), ("depth", self.depth, "compressedDepth"),
            ("instances", self.masks, "compressed")) if value != "raw"})

    def types(self) -> dict[str, str]:
        """Stream key -> message type of every stream written."""
        images = {key: IMAGE_TYPE if value == "raw" else COMPRESSED_TYPE
                  for key, value in (("color", self.colour), ("depth", self.depth), ("instances", self.masks))}
        poses = {"pose": ("pose",), "tf": ("tf", "tf_static"), "odometry": ("odometry",)}[self.pose_source]
        return {**images, **{key: MESSAGE_TYPES[key][0] for key in ("camera_info", *poses)}}


def frame_messages(frame: Frame, trial_format: TrialFormat = TrialFormat()) -> dict[str, Any]:
    """Frame -> rosbags messages of its image topics and CameraInfo (and PoseStamped with the pose source)."""
    fields = frame_message_fields(frame, CAMERA_FRAME, WORLD_FRAME)
    stamp = frame.stamp_ns
    if trial_format.colour != "raw":
        fields["color"] = compressed_image_message_fields(
            *compressed_colour_data(frame.rgb, trial_format.colour), stamp, CAMERA_FRAME)
    if trial_format.depth != "raw":
        fields["depth"] = compressed_image_message_fields(*compressed_depth_data(frame.depth_m), stamp, CAMERA_FRAME)
    if trial_format.masks != "raw":
        fields["instances"] = compressed_image_message_fields(*compressed_instances_data(frame.instances), stamp,
                                                              CAMERA_FRAME)
    if trial_format.pose_source != "pose":
        del fields["pose"]
    return {key: bag_message(spec) for key, spec in fields.items()}


def _transform_messages(trial_format: TrialFormat, T_world_base: np.ndarray, stamp_ns: int) -> dict[str, Any]:
    """The dynamic pose stream's message at one stamp (/tf or Odometry of base_link)."""
    if trial_format.pose_source == "tf":
        return {"tf": bag_message(tf_message_fields([(T_world_base, stamp_ns, WORLD_FRAME, BASE_FRAME)]))}
    return {"odometry": bag_message(odometry_message_fields(T_world_base, stamp_ns, WORLD_FRAME, BASE_FRAME))}


def write_trial(path: Path, frames: Iterable[Frame], topics: TrialTopics = TrialTopics(),
                trial_format: TrialFormat = TrialFormat()) -> int:
    """Write Frames as a trial bag (rosbag2 directory, MCAP with zstd chunks); returns the frame count."""
    path = Path(path)
    if path.exists():
        raise BagError(f"{path} exists already")
    path.parent.mkdir(parents=True, exist_ok=True)
    count = 0
    types = trial_format.types()
    base_in_camera = np.linalg.inv(pose_values_to_matrix(CAMERA_IN_BASE))
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    with writer:
        connections = {key: writer.add_connection(topic, types[key], typestore=TYPESTORE)
                       for key, topic in trial_format.topics(topics).by_key(types).items()}

        def write(messages: dict[str, Any], log_time_ns: int) -> None:
            for key, message in messages.items():
                writer.write(connections[key], log_time_ns, bytes(TYPESTORE.serialize_cdr(message, types[key])))

        previous: Frame | None = None
        for frame in frames:
            try:
                messages = frame_messages(frame, trial_format)
            except ConversionError as error:
                raise BagError(str(error)) from error
            if trial_format.pose_source != "pose":
                base = frame.T_world_cam @ base_in_camera
                if previous is None:  # the first sample at the first image, the static camera transform with it
                    stamp = frame.stamp_ns
                    if "tf_static" in connections:
                        write({"tf_static": bag_message(tf_message_fields([(np.linalg.inv(base_in_camera), stamp,
                                                                            BASE_FRAME, CAMERA_FRAME)]))}, stamp)
                else:  # where the base was TRANSFORM_LEAD_NS before this image, on the way from the previous one
                    stamp = frame.stamp_ns - TRANSFORM_LEAD_NS
                    fraction = 1.0 - TRANSFORM_LEAD_NS / (frame.stamp_ns - previous.stamp_ns)
                    base = interpolate(previous.T_world_cam @ base_in_camera, base, max(fraction, 0.0))
                write(_transform_messages(trial_format, base, stamp), stamp)
            write(messages, frame.stamp_ns)
            previous = frame
            count += 1
        if previous is not None and trial_format.pose_source != "pose":  # and the last at the last image
            write(_transform_messages(trial_format, previous.T_world_cam @ base_in_camera, previous.stamp_ns),
                  previous.stamp_ns)
    return count
