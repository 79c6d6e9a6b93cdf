"""Arguments and logging shared by the command-line tools."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from byenc_ros.bag_io import WORLD_FRAME, TrialReader, TrialTopics
from byenc_ros.frame_assembly import POSE_SOURCES, PoseSourceConfig
from byenc_ros.mapping import MapConfig
from byenc_ros.mask_tracking import INSTANCE_ID_MODES


def configure_logging(verbose: bool = False) -> None:
    """One line per message: 'LEVEL name: text'."""
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")


def add_trial_arguments(parser: argparse.ArgumentParser) -> None:
    """Topic names, pose source, sync slop and back-projection limits of the trial contract."""
    defaults, map_defaults, pose_defaults = TrialTopics(), MapConfig(), PoseSourceConfig()
    group = parser.add_argument_group("trial contract")
    for key, topic in defaults.by_key().items():
        kind = " (Image or CompressedImage, as the bag says)" if key in ("color", "depth", "instances") else ""
        group.add_argument(f"--{key.replace('_', '-')}-topic", default=topic, help=f"default {topic}{kind}")
    group.add_argument("--pose-source", choices=POSE_SOURCES, default=pose_defaults.source,
                       help="camera poses from PoseStamped on --pose-topic (pose, default), /tf + /tf_static (tf) "
                            "or Odometry on --odometry-topic plus --camera-in-base or /tf_static (odometry)")
    group.add_argument("--world-frame", default=WORLD_FRAME, help=f"tf / odometry: the map's frame (default "
                                                                  f"{WORLD_FRAME})")
    group.add_argument("--camera-frame", default="", help="tf / odometry: the camera frame looked up (default: the "
                                                          "colour image's frame_id)")
    group.add_argument("--camera-in-base", type=float, nargs=7, metavar=("X", "Y", "Z", "QX", "QY", "QZ", "QW"),
                       help="odometry: the camera frame in the odometry's child frame (default: from /tf_static)")
    group.add_argument("--instance-ids", choices=INSTANCE_ID_MODES, default=map_defaults.instance_ids,
                       help="consistent (default): a mask id is one object through the trial (a tracker, the "
                            "simulator); per_frame: a per-frame segmenter's labels, associated in 3D")
    group.add_argument("--slop", type=float, default=0.02, help="approximate-time sync slop [s] (default 0.02)")
    group.add_argument("--min-points", type=int, default=map_defaults.min_points,
                       help=f"minimum valid points of a mask observation (default {map_defaults.min_points})")
    group.add_argument("--depth-min", type=float, default=map_defaults.depth_min_m, help="nearest depth used [m]")
    group.add_argument("--depth-max", type=float, default=map_defaults.depth_max_m, help="farthest depth used [m]")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")


def topics_from_args(args: argparse.Namespace) -> TrialTopics:
    return TrialTopics(**{key: getattr(args, f"{key}_topic") for key in TrialTopics().by_key()})


def reader_from_args(parser: argparse.ArgumentParser, args: argparse.Namespace, bag: Path) -> TrialReader:
    """The TrialReader of a bag with the trial-contract arguments (topics, slop, pose source); a bad
    --camera-in-base is a usage error (exit 2)."""
    try:
        poses = PoseSourceConfig(args.pose_source, args.world_frame, args.camera_frame,
                                 tuple(args.camera_in_base or ()))
    except ValueError as error:
        parser.error(str(error))
    return TrialReader(bag, topics_from_args(args), args.slop, poses)


def map_config_from_args(args: argparse.Namespace) -> MapConfig:
    return MapConfig(min_points=args.min_points, depth_min_m=args.depth_min, depth_max_m=args.depth_max,
                     instance_ids=args.instance_ids)
