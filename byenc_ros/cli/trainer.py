"""`trainer --bag REF --out MODEL_DIR`: map -> observations -> per-scene encoder -> memory bank."""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

from tqdm import tqdm

from byenc_ros.bag_io import BagError
from byenc_ros.checkpoint import CheckpointError
from byenc_ros.cli.common import add_trial_arguments, configure_logging, map_config_from_args, reader_from_args
from byenc_ros.resources import resource_path
from byenc_ros.scene_training import train_scene_model
from byenc_ros.training import TrainConfig


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="trainer", description=__doc__)
    parser.add_argument("--bag", type=Path, required=True, help="reference trial bag")
    parser.add_argument("--out", type=Path, required=True, help="model directory to write")
    parser.add_argument("--config", type=Path, help="training config YAML (default config/train_default.yaml)")
    parser.add_argument("--arch", choices=("pointnet", "dgcnn"), help="override the config's backbone")
    parser.add_argument("--device", help="override the config's device (auto, cpu, cuda)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_trial_arguments(parser)
    args = parser.parse_args(argv)
    configure_logging(args.verbose)
    config = TrainConfig.from_yaml(args.config or resource_path("config", "train_default.yaml"))
    overrides = {"arch": args.arch, "device": args.device, "progress": False if args.no_progress else None}
    config = replace(config, **{k: v for k, v in overrides.items() if v is not None})
    reader = reader_from_args(parser, args, args.bag)
    try:
        frames = tqdm(reader, desc="map reference trial", unit="frame", disable=args.no_progress)
        summary = train_scene_model(frames, args.out, config, map_config_from_args(args))
    except (BagError, CheckpointError, ValueError) as error:
        print(f"trainer: {error}", file=sys.stderr)
        return 2
    print(f"{summary.arch}: {summary.instances} instances, {summary.observations} observations from "
          f"{summary.frames} frames ({reader.stats.skipped_total} skipped)")
    print(f"map {summary.map_s:.1f} s, training {summary.train_s:.1f} s ({summary.iterations} iterations, best "
          f"validation loss {summary.best_val_loss:.4f} at {summary.best_iteration}), bank {summary.bank_s:.1f} s "
          f"on {summary.device}, {summary.threads} thread(s)")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
