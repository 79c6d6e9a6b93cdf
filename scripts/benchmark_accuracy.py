#!/usr/bin/env python3
"""Association success over fresh default scenes (issue: size-only twins, low-evidence objects, swapped pairs).

simulate (default realistic scene: household palette, near-duplicate groups of both kinds, light change, depth
and mask noise, 2 added and 2 removed objects) -> trainer (default PointNet) -> the default open-world
evaluation of `evaluate --gt`, for bye-majority, bye and bye+appearance. Prints each scene's success per method
(overall and per near-duplicate kind), the scenes where bye is more than one object below bye-majority, and
the pooled table. `--scenes DIR ...` evaluates scenes made before (e.g. by an older simulator) as they are.
Example (the held-out benchmark's size and length):

    .venv/bin/python scripts/benchmark_accuracy.py --seeds 7001 7002 --width 320 --height 240 --frames 160
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmark_open_world import METHODS, SceneRun, prepare_scene  # noqa: E402

from byenc_ros.evaluation import SuccessReport, success, success_table  # noqa: E402

KINDS = ("near_duplicate_part", "near_duplicate_scale")


def evaluate_scene(scene: Path) -> list[SuccessReport]:
    """Success of each method on one scene, as `evaluate --gt` scores it (open world)."""
    scene_run = SceneRun.load(scene)
    return [success(scene_run.gt, scene_run.assignment(method), method) for method in METHODS]


def cell(report: SuccessReport, tag: str | None = None) -> str:
    correct, total = (report.correct, report.total) if tag is None else report.by_tag.get(tag, [0, 0])
    return f"{correct}/{total}" if total else "-"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="*", default=[], help="fresh scenes to simulate and train")
    parser.add_argument("--scenes", type=Path, nargs="*", default=[], help="existing scene directories")
    parser.add_argument("--out", type=Path, default=REPO / "runs" / "accuracy")
    parser.add_argument("--frames", type=int, default=160)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--simulate-args", nargs=argparse.REMAINDER, default=[],
                        help="further simulate options for the fresh scenes (last), e.g. --unrelated-light")
    args = parser.parse_args()
    scenes = list(args.scenes)
    for seed in args.seeds:
        scene = args.out / f"scene_{seed}"
        prepare_scene(scene, seed, ["--frames", str(args.frames), "--width", str(args.width),
                                    "--height", str(args.height), *args.simulate_args])
        scenes.append(scene)
    pooled = {method: SuccessReport(method) for method in METHODS}
    header = f"{'scene':<24}" + "".join(f"{m:>16}" for m in METHODS) + "".join(
        f"{m + ' ' + k.removeprefix('near_duplicate_'):>22}" for k in KINDS for m in METHODS[1:])
    print(header)
    behind = []
    for scene in scenes:
        started = time.perf_counter()
        reports = evaluate_scene(scene)
        by_method = dict(zip(METHODS, reports, strict=True))
        print(f"{scene.name:<24}" + "".join(f"{cell(r):>16}" for r in reports)
              + "".join(f"{cell(by_method[m], k):>22}" for k in KINDS for m in METHODS[1:])
              + f"   ({time.perf_counter() - started:.0f} s)", flush=True)
        for method in METHODS[1:]:
            if by_method[method].correct < by_method["bye-majority"].correct - 1:
                behind.append(f"{scene.name} {method}")
        for report in reports:
            pooled[report.method].add(report)
    print(f"\n== pooled over {len(scenes)} scenes")
    print(success_table(list(pooled.values())))
    print("more than one object below bye-majority: " + (", ".join(behind) or "none"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
