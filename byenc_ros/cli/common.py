"""Arguments and logging shared by the command-line tools."""

from __future__ import annotations

import argparse
import logging

from byenc_ros.bag_io import TrialTopics
from byenc_ros.mapping import MapConfig


def configure_logging(verbose: bool = False) -> None:
    """One line per message: 'LEVEL name: text'."""
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")


def add_trial_arguments(parser: argparse.ArgumentParser) -> None:
    """Topic names, sync slop and back-projection limits of the trial contract."""
    defaults, map_defaults = TrialTopics(), MapConfig()
    group = parser.add_argument_group("trial contract")
    for key, topic in defaults.by_key().items():
        group.add_argument(f"--{key.replace('_', '-')}-topic", default=topic, help=f"default {topic}")
    group.add_argument("--slop", type=float, default=0.02, help="approximate-time sync slop [s] (default 0.02)")
    group.add_argument("--min-points", type=int, default=map_defaults.min_points,
                       help=f"minimum valid points of a mask observation (default {map_defaults.min_points})")
    group.add_argument("--depth-min", type=float, default=map_defaults.depth_min_m, help="nearest depth used [m]")
    group.add_argument("--depth-max", type=float, default=map_defaults.depth_max_m, help="farthest depth used [m]")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")


def topics_from_args(args: argparse.Namespace) -> TrialTopics:
    return TrialTopics(**{key: getattr(args, f"{key}_topic") for key in TrialTopics().by_key()})


def map_config_from_args(args: argparse.Namespace) -> MapConfig:
    return MapConfig(min_points=args.min_points, depth_min_m=args.depth_min, depth_max_m=args.depth_max)
