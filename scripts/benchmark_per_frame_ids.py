#!/usr/bin/env python3
"""Masks from a per-frame segmenter vs trial-consistent ids, over simulated scenes: each seed simulated twice
(identical images), once with consistent mask ids and once with `--per-frame-ids` and segmenter noise, each
trained and evaluated (`--instance-ids consistent` / `per_frame`).

Prints per scene and pooled: how the objects came out as instances (exactly one, duplicates, merges, ghosts; both
trials) and the association success of each method with per-frame ids beside consistent ones.
Example: .venv/bin/python scripts/benchmark_per_frame_ids.py --seeds 6101 6102 --missed 0.1 --split 0.03 --merge 0.03
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from byenc_ros.bag_io import TrialReader  # noqa: E402
from byenc_ros.evaluation import (  # noqa: E402
    InstanceReport,
    SuccessReport,
    load_gt,
    per_frame_gt,
    success,
    success_table,
)
from byenc_ros.mapping import MapConfig  # noqa: E402
from byenc_ros.novelty import calibrate_novelty  # noqa: E402
from byenc_ros.offline import assign, associate_trial, trial_registrations  # noqa: E402
from byenc_ros.scene_model import SceneModel  # noqa: E402

METHODS = ("bye-majority", "bye", "bye+appearance")


def run(*command: str) -> None:
    subprocess.run([sys.executable, "-m", *command], cwd=REPO, check=True)


def prepare(scene: Path, seed: int, args: argparse.Namespace, per_frame: bool) -> None:
    """Simulate and train one recording of the seed's scene (kept when already there)."""
    noise = (["--per-frame-ids", "--missed-masks", str(args.missed), "--split-masks", str(args.split),
              "--merge-masks", str(args.merge)] if per_frame else [])
    if not (scene / "gt.json").exists():
        run("byenc_ros.cli.simulate", "--out", str(scene), "--seed", str(seed), "--frames", str(args.frames),
            "--width", str(args.width), "--height", str(args.height), "--no-progress", *noise)
    if not (scene / "model" / "bank.npz").exists():
        run("byenc_ros.cli.trainer", "--bag", str(scene / "reference"), "--out", str(scene / "model"),
            "--instance-ids", "per_frame" if per_frame else "consistent", "--no-progress")


def evaluate_scene(scene: Path, per_frame: bool, label: str) -> tuple[list[SuccessReport], dict[str, InstanceReport]]:
    model = SceneModel.load(scene / "model", "cpu")
    gt = load_gt(scene / "gt.json")
    map_config = replace(MapConfig(), instance_ids="per_frame" if per_frame else "consistent")
    trial = associate_trial(model, TrialReader(scene / "new"), map_config=map_config)
    instances: dict[str, InstanceReport] = {}
    if per_frame:
        gt, instances = per_frame_gt(gt, scene / "model", trial.instance_map)
    novelty, registrations = calibrate_novelty(model.bank), trial_registrations(trial, model.reference_clouds)
    reports = [success(gt, assign(method, trial, model.reference_clouds, novelty=novelty,
                                  registrations=registrations), f"{method} {label}") for method in METHODS]
    return reports, instances


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", type=int, nargs="+", required=True)
    parser.add_argument("--missed", type=float, default=0.1)
    parser.add_argument("--split", type=float, default=0.03)
    parser.add_argument("--merge", type=float, default=0.03)
    parser.add_argument("--out", type=Path, default=REPO / "runs" / "per_frame_ids")
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    args = parser.parse_args()
    pooled: dict[str, SuccessReport] = {}
    totals = dict.fromkeys(("objects", "exactly_one", "duplicates", "merges", "ghosts"), 0)
    for seed in args.seeds:
        reports = []
        for per_frame, label in ((False, "consistent"), (True, "per-frame")):
            scene = args.out / f"{label}_{seed}"
            prepare(scene, seed, args, per_frame)
            scene_reports, instances = evaluate_scene(scene, per_frame, label)
            reports += scene_reports
            for trial, report in instances.items():
                print(f"scene {seed} {report.row(trial)}")
                for key in totals:
                    totals[key] += getattr(report, key)
        print(f"\n== scene {seed}\n{success_table(reports).splitlines()[0]}\n{success_table(reports).splitlines()[1]}")
        for report in reports:
            pooled.setdefault(report.method, SuccessReport(report.method)).add(report)
    share = totals["exactly_one"] / totals["objects"] if totals["objects"] else 0.0
    print(f"\n== pooled over {args.seeds} (missed {args.missed}, split {args.split}, merge {args.merge})")
    print(f"objects of both trials: {totals['objects']}, exactly one instance {totals['exactly_one']} "
          f"({100 * share:.1f} %), duplicates {totals['duplicates']}, merges {totals['merges']}, "
          f"ghosts {totals['ghosts']}")
    print(success_table(list(pooled.values())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
