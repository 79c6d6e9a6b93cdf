#!/usr/bin/env python3
"""Open world over simulated scenes: scenes with objects added and removed (--open-seeds, `--add 3 --remove 3`)
and scenes without (--closed-seeds, `--add 0 --remove 0`), both with simulate's default covers (one object hidden
in each trial); simulate -> trainer (PointNet) -> the open-world evaluation, beside the same scene, model and votes
run closed-world (no novelty rejection, as in the paper).

Prints per scene and pooled: success on the objects present in both trials (open vs closed world, per method),
added, removed and unseen precision / recall / F1, moved-vs-unchanged accuracy, median displacement error, median
RTE / RRE and recall at (10 cm, 10 deg) over the moved objects.
Example: .venv/bin/python scripts/benchmark_open_world.py --open-seeds 5101 5102 --closed-seeds 5201 5202
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from byenc_ros.association import Assignment  # noqa: E402
from byenc_ros.bag_io import TrialReader  # noqa: E402
from byenc_ros.evaluation import (  # noqa: E402
    OpenWorldReport,
    SuccessReport,
    load_gt,
    open_world_scores,
    open_world_table,
    success,
    success_table,
)
from byenc_ros.novelty import NoveltyThreshold, calibrate_novelty  # noqa: E402
from byenc_ros.offline import (  # noqa: E402
    TrialAssociation,
    assign,
    associate_trial,
    trial_changes,
    trial_registrations,
)
from byenc_ros.open_world import PairRegistrations  # noqa: E402
from byenc_ros.scene_model import SceneModel  # noqa: E402

METHODS = ("bye-majority", "bye", "bye+appearance")


def run(*command: str) -> None:
    subprocess.run([sys.executable, "-m", *command], cwd=REPO, check=True)


def prepare_scene(scene: Path, seed: int, simulate_args: list[str]) -> None:
    """Simulate the scene and train its default model, unless a previous run left them in `scene`."""
    if not (scene / "gt.json").exists():
        run("byenc_ros.cli.simulate", "--out", str(scene), "--seed", str(seed), *simulate_args, "--no-progress")
    if not (scene / "model" / "bank.npz").exists():
        run("byenc_ros.cli.trainer", "--bag", str(scene / "reference"), "--out", str(scene / "model"),
            "--no-progress")


@dataclass
class SceneRun:
    """What every evaluation of a scene starts from: its model, gt, the new trial's votes, the novelty threshold
    calibrated on the bank, and the registrations of the candidate pairs."""

    model: SceneModel
    gt: dict
    trial: TrialAssociation
    novelty: NoveltyThreshold | None
    registrations: PairRegistrations

    @classmethod
    def load(cls, scene: Path) -> SceneRun:
        model = SceneModel.load(scene / "model", "cpu")
        trial = associate_trial(model, TrialReader(scene / "new"))
        return cls(model, load_gt(scene / "gt.json"), trial, calibrate_novelty(model.bank),
                   trial_registrations(trial, model.reference_clouds))

    def assignment(self, method: str, open_world: bool = True) -> Assignment:
        """The method's assignment as `evaluate` makes it; closed world: no novelty, no geometric check (the
        paper's)."""
        if not open_world:
            return assign(method, self.trial, self.model.reference_clouds)
        return assign(method, self.trial, self.model.reference_clouds, novelty=self.novelty,
                      registrations=self.registrations)


def evaluate_scene(scene: Path) -> tuple[list[SuccessReport], list[OpenWorldReport], float]:
    """Success (open and closed world) and open-world reports of one scene's model; seconds of evaluation."""
    started = time.perf_counter()
    scene_run = SceneRun.load(scene)
    successes, open_world = [], []
    for method in METHODS:
        for world in ("open", "closed"):
            assignment = scene_run.assignment(method, open_world=world == "open")
            successes.append(success(scene_run.gt, assignment, f"{method} {world}"))
            if world == "open":
                changes = trial_changes(scene_run.trial, assignment, scene_run.registrations)
                open_world.append(open_world_scores(scene_run.gt, assignment, changes, method))
    return successes, open_world, time.perf_counter() - started


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--open-seeds", type=int, nargs="+", default=[])
    parser.add_argument("--closed-seeds", type=int, nargs="+", default=[])
    parser.add_argument("--out", type=Path, default=REPO / "runs" / "open_world")
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    args = parser.parse_args()
    pooled_success: dict[str, dict[str, SuccessReport]] = {}
    pooled_open: dict[str, dict[str, OpenWorldReport]] = {}
    for kind, seeds, changes in (("open", args.open_seeds, "3"), ("closed", args.closed_seeds, "0")):
        for seed in seeds:
            scene = args.out / f"{kind}_{seed}"
            prepare_scene(scene, seed, ["--frames", str(args.frames), "--width", str(args.width),
                                        "--height", str(args.height), "--add", changes, "--remove", changes])
            successes, open_world, seconds = evaluate_scene(scene)
            print(f"\n== {kind} scene {seed} (evaluated in {seconds:.0f} s)")
            print(success_table(successes).split("\n")[0])
            print(success_table(successes).split("\n")[1])
            print(open_world_table(open_world))
            for report in successes:
                pooled_success.setdefault(kind, {}).setdefault(report.method, SuccessReport(report.method)).add(report)
            for report in open_world:
                pooled_open.setdefault(kind, {}).setdefault(report.method, OpenWorldReport(report.method)).merge(report)
    for kind, seeds in (("open", args.open_seeds), ("closed", args.closed_seeds)):
        if kind in pooled_success:
            print(f"\n== pooled over the {kind} scenes {seeds}")
            print(success_table(list(pooled_success[kind].values())))
            print(open_world_table(list(pooled_open[kind].values())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
