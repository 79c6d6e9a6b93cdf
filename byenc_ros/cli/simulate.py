"""`simulate --out DIR --seed S`: simulated exploration trials DIR/reference, DIR/new and DIR/gt.json."""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING

from byenc_ros.bag_io import CAMERA_IN_BASE, TrialFormat
from byenc_ros.frame_assembly import POSE_SOURCES

if TYPE_CHECKING:
    from byenc_ros.sim.simulator import SimulationReport

REALISM_FLAGS = {
    "palette": "distinct saturated colours instead of the household palette",
    "near_duplicates": "no near-duplicate groups (every object has its own mesh)",
    "lighting_change": "same light, exposure and white balance in both trials",
    "depth_noise": "exact depth",
    "mask_noise": "exact mask borders",
}


def summary(report: SimulationReport, out_dir: Path) -> str:
    gt = report.ground_truth
    tags = Counter(tag for obj in gt["objects"] for tag in obj["tags"])
    lines = [f"{trial.name:>9}: {trial.frames} frames, {trial.seconds:.1f} s, {trial.bag_bytes / 1e6:.1f} MB "
             f"-> {trial.path}" for trial in report.trials]
    lines.append(f"objects seen in both trials: {len(gt['objects'])} (moved {report.moved_count}), "
                 f"added {len(gt['added'])}, removed {len(gt['removed'])}, seen in one trial only "
                 f"{len(gt['hidden_in_reference']) + len(gt['hidden_in_new'])} (under a cover "
                 f"{len(gt['covered_in_reference']) + len(gt['covered_in_new'])}); tags: "
                 + (", ".join(f"{tag} {n}" for tag, n in sorted(tags.items())) or "none"))
    lines.append(f"wrote {out_dir / 'gt.json'}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    try:
        from byenc_ros.sim.simulator import (
            DEFAULT_ADDED,
            DEFAULT_COVERED,
            DEFAULT_DEPTH_NOISE_M,
            DEFAULT_REMOVED,
            TRIALS,
            Realism,
            Segmenter,
            simulate,
        )
    except ModuleNotFoundError as error:  # pybullet is the optional "sim" extra
        print(f"simulate: the simulator needs pybullet (pip install pybullet): {error}",
              file=sys.stderr)
        return 2
    parser = argparse.ArgumentParser(prog="simulate", description=__doc__)
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument("--seed", type=int, required=True, help="scene seed (same seed, same output)")
    parser.add_argument("--frames", type=int, default=300, help="frames per trial at 10 Hz (default 300)")
    parser.add_argument("--width", type=int, default=640, help="image width (default 640)")
    parser.add_argument("--height", type=int, default=480, help="image height (default 480)")
    parser.add_argument("--objects", type=int, default=None,
                        help="movable objects (default: 15-30, drawn from the seed)")
    parser.add_argument("--move-fraction", type=float, default=0.5,
                        help="fraction of the objects kept in the new trial that move (default 0.5)")
    parser.add_argument("--add", type=int, default=DEFAULT_ADDED,
                        help=f"objects added in the new trial (default {DEFAULT_ADDED})")
    parser.add_argument("--remove", type=int, default=DEFAULT_REMOVED,
                        help=f"reference objects absent from the new trial (default {DEFAULT_REMOVED})")
    parser.add_argument("--cover", type=int, default=DEFAULT_COVERED,
                        help="objects of both trials hidden in one of them under a cover that no mask shows, "
                             "alternately in the new trial (objects that stay in place) and in the reference "
                             f"(default {DEFAULT_COVERED})")
    parser.add_argument("--depth-noise", type=float, default=DEFAULT_DEPTH_NOISE_M, metavar="SIGMA",
                        help=f"depth noise sigma at 1 m, grows as z^2 [m] (default {DEFAULT_DEPTH_NOISE_M})")
    parser.add_argument("--pose-source", choices=POSE_SOURCES, default="pose",
                        help="camera poses as PoseStamped (pose, default), /tf + /tf_static (tf: map -> base_link "
                             "at the image rate, stamped 23 ms before each image, base_link -> camera static) or "
                             "nav_msgs/Odometry of base_link on /odom (odometry; read it with --camera-in-base "
                             f"{' '.join(str(v) for v in CAMERA_IN_BASE)})")
    parser.add_argument("--color-format", choices=("raw", "jpeg", "png"), default="raw",
                        help="colour as Image (raw, default) or CompressedImage on <topic>/compressed")
    parser.add_argument("--depth-format", choices=("raw", "png"), default="raw",
                        help="depth as Image (raw, default) or compressedDepth png on <topic>/compressedDepth")
    parser.add_argument("--mask-format", choices=("raw", "png"), default="raw",
                        help="instance masks as Image (raw, default) or png CompressedImage on <topic>/compressed")
    parser.add_argument("--unrelated-light", action="store_true",
                        help="the new trial's light unrelated to the reference one: any direction and height down "
                             "to 17 degrees, harder light with deeper shadows, any colour temperature, exposure "
                             "0.65-1.35 (default: a cooler light from another direction, exposure -15..-28 or "
                             "+15..+30 %%)")
    parser.add_argument("--easy", action="store_true", help="turn every realism option off")
    segmenter_group = parser.add_argument_group(
        "segmenter model", "masks as a per-frame segmenter gives them (applied in this order: merge, split, miss, "
        "relabel); with any of these options gt.json has frame_labels (trial -> stamp_ns -> label -> true id -> "
        "pixels) and segmenter")
    segmenter_group.add_argument("--merge-masks", type=float, default=0.0, metavar="P",
                                 help="probability that two touching masks are merged in a frame (default 0)")
    segmenter_group.add_argument("--split-masks", type=float, default=0.0, metavar="P",
                                 help="probability that a mask is split in two in a frame (default 0)")
    segmenter_group.add_argument("--missed-masks", type=float, default=0.0, metavar="P",
                                 help="probability that a mask is missed in a frame (default 0)")
    segmenter_group.add_argument("--per-frame-ids", action="store_true",
                                 help="fresh random mask labels in every frame, unrelated between frames")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    for name, meaning in REALISM_FLAGS.items():
        parser.add_argument(f"--no-{name.replace('_', '-')}", dest=name, action="store_false", help=meaning)
    args = parser.parse_args(argv)
    realism = Realism(**{name: getattr(args, name) for name in REALISM_FLAGS}, unrelated_light=args.unrelated_light)
    if args.easy:
        realism = Realism.easy()
    existing = [str(args.out / trial) for trial in TRIALS if (args.out / trial).exists()]
    if existing:
        print(f"simulate: {', '.join(existing)} exist already; choose another --out", file=sys.stderr)
        return 2
    print(f"simulate: seed {args.seed}, {args.width}x{args.height}, {args.frames} frames per trial "
          f"-> {args.out}")
    try:
        segmenter = Segmenter(per_frame_ids=args.per_frame_ids, missed_masks=args.missed_masks,
                              split_masks=args.split_masks, merge_masks=args.merge_masks)
        report = simulate(args.out, args.seed, frames=args.frames, width=args.width, height=args.height,
                          move_fraction=args.move_fraction, add=args.add, remove=args.remove,
                          depth_noise=args.depth_noise, realism=realism, num_objects=args.objects,
                          progress=not args.no_progress,
                          trial_format=TrialFormat(args.pose_source, args.color_format, args.depth_format,
                                                   args.mask_format),
                          segmenter=segmenter, cover=args.cover)
    except ValueError as error:
        print(f"simulate: {error}", file=sys.stderr)
        return 2
    print(summary(report, args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
