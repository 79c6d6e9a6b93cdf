"""`build_map --bag BAG --out DIR`: instance map and partial observations of one trial bag."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from byenc_ros.bag_io import BagError, TrialReader
from byenc_ros.cli.common import (
    add_trial_arguments,
    configure_logging,
    map_config_from_args,
    reader_from_args,
)
from byenc_ros.mapping import InstanceMap, draw_top_down


def build_map(reader: TrialReader, out_dir: Path, instance_map: InstanceMap) -> InstanceMap:
    """Integrate every frame of the reader and save map, observations and the top-down PNG."""
    instance_map.integrate_all(reader)
    instance_map.save(out_dir)
    draw_top_down(instance_map.instance_clouds(), out_dir / "instance_map.png", title=reader.path.name)
    return instance_map


def summary_table(instance_map: InstanceMap) -> str:
    rows = instance_map.summary_rows()
    lines = [f"{'instance':>9} {'observations':>13} {'points':>8}"]
    lines += [f"{i:>9} {n:>13} {p:>8}" for i, n, p in rows]
    lines.append(f"{len(rows):>9} {sum(r[1] for r in rows):>13} {sum(r[2] for r in rows):>8}  (total)")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="build_map", description=__doc__)
    parser.add_argument("--bag", type=Path, required=True, help="trial bag (rosbag2 directory or .mcap file)")
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    add_trial_arguments(parser)
    args = parser.parse_args(argv)
    configure_logging(args.verbose)
    reader = reader_from_args(parser, args, args.bag)
    started = time.perf_counter()
    try:
        instance_map = build_map(reader, args.out, InstanceMap(map_config_from_args(args)))
    except BagError as error:
        print(f"build_map: {error}", file=sys.stderr)
        return 2
    print(summary_table(instance_map))
    skipped = ", ".join(f"{n} {reason}" for reason, n in reader.stats.skipped.items()) or "none"
    print(f"frames used: {reader.stats.frames}, skipped: {reader.stats.skipped_total} ({skipped}); "
          f"{time.perf_counter() - started:.1f} s")
    print(f"wrote {args.out}/instances.npz, observations.npz, instances/*.ply, instance_map.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
