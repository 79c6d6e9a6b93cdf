#!/usr/bin/env python3
"""Association success over several simulated scenes: simulate -> trainer (PointNet, DGCNN) -> evaluate.

Prints per scene and pooled success rates of every method, overall, per hard-case tag and per category.
Example: .venv/bin/python scripts/benchmark_association.py --seeds 2001 2002 2003 2004 2005 --out runs/bench
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from byenc_ros.evaluation import SuccessReport, success_table  # noqa: E402


def run(*command: str) -> float:
    started = time.perf_counter()
    subprocess.run([sys.executable, "-m", *command], cwd=REPO, check=True)
    return time.perf_counter() - started


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", type=int, nargs="+", required=True)
    parser.add_argument("--out", type=Path, default=REPO / "runs" / "benchmark")
    parser.add_argument("--archs", nargs="+", default=["pointnet", "dgcnn"])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--config", type=Path, help="training config (default: the trainer's)")
    args = parser.parse_args()
    pooled: dict[str, SuccessReport] = {}
    timings = []
    for seed in args.seeds:
        scene = args.out / f"scene_{seed}"
        if not (scene / "gt.json").exists():
            run("byenc_ros.cli.simulate", "--out", str(scene), "--seed", str(seed), "--frames", str(args.frames),
                "--width", str(args.width), "--height", str(args.height))
        models = []
        for arch in args.archs:
            model = scene / f"model_{arch}"
            if not (model / "bank.npz").exists():
                extra = ["--config", str(args.config)] if args.config else []
                seconds = run("byenc_ros.cli.trainer", "--bag", str(scene / "reference"), "--out", str(model),
                              "--arch", arch, "--no-progress", *extra)
                summary = json.loads((model / "training_summary.json").read_text())
                timings.append((seed, arch, summary["observations"], summary["train_s"], seconds))
            models.append(str(model))
        report_path = scene / "report.json"
        run("byenc_ros.cli.evaluate", "--model", *models, "--bag", str(scene / "new"), "--gt", str(scene / "gt.json"),
            "--output", str(scene / "associations.json"), "--report", str(report_path),
            "--methods", "bye-majority", "bye", "bye+appearance", "appearance")
        for name, values in json.loads(report_path.read_text()).items():
            method = name.split("[")[0] + (name.split("]")[1] if "]" in name else "")
            total = pooled.setdefault(method, SuccessReport(method))
            part = SuccessReport(method, values["correct"], values["total"])
            part.by_category.update({k: list(v) for k, v in values["by_category"].items()})
            part.by_tag.update({k: list(v) for k, v in values["by_tag"].items()})
            total.add(part)
    print(f"\npooled over scenes {args.seeds}:")
    print(success_table(list(pooled.values())))
    print("\ntraining: seed arch observations train_s trainer_wall_s")
    for row in timings:
        print("  ", *row)
    return 0


if __name__ == "__main__":
    sys.exit(main())
