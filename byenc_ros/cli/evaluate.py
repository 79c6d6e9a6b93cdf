"""`evaluate --model MODEL_DIR --bag NEW`: associate a new trial offline; with --gt, success rates."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from tqdm import tqdm

from byenc_ros.bag_io import BagError
from byenc_ros.bank import BankError
from byenc_ros.checkpoint import CheckpointError
from byenc_ros.cli.common import add_trial_arguments, configure_logging, map_config_from_args, reader_from_args
from byenc_ros.evaluation import (
    draw_changes_map,
    draw_success_chart,
    load_gt,
    open_world_scores,
    open_world_table,
    per_frame_gt,
    success,
    success_table,
)
from byenc_ros.methods import DEFAULT_METHOD, DEFAULT_WEIGHT, METHODS
from byenc_ros.novelty import calibrate_novelty
from byenc_ros.offline import assign, associate_trial, trial_changes, trial_payload, trial_registrations
from byenc_ros.open_world import DEFAULT_MOVED_THRESHOLD_M
from byenc_ros.scene_model import SceneModel
from byenc_ros.scores import ScoreProviderError
from byenc_ros.wire import validate

GT_METHODS = ("bye-majority", "bye", "bye+appearance", "appearance")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="evaluate", description=__doc__)
    parser.add_argument("--model", type=Path, nargs="+", required=True,
                        help="model directory (several: compared in one run; the first writes --output)")
    parser.add_argument("--bag", type=Path, required=True, help="new trial bag")
    parser.add_argument("--gt", type=Path, help="gt.json of a simulated scene: print success rates")
    parser.add_argument("--output", type=Path, help="write the final associations payload (JSON)")
    parser.add_argument("--method", choices=METHODS, default=DEFAULT_METHOD,
                        help=f"method of the --output payload (default {DEFAULT_METHOD})")
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=list(GT_METHODS),
                        help="methods compared with --gt")
    parser.add_argument("--k", type=int, default=10, help="neighbours per observation (default 10)")
    parser.add_argument("--weight", type=float, default=DEFAULT_WEIGHT,
                        help=f"w in A = A_BYE + w * A_other (default {DEFAULT_WEIGHT}; 1 = the paper's plain sum)")
    parser.add_argument("--clip-weights", type=Path, help="open_clip weights on disk for the clip methods")
    parser.add_argument("--chart", type=Path, help="success bar chart PNG (default next to --output or ./)")
    parser.add_argument("--report", type=Path, help="write success rates as JSON")
    parser.add_argument("--map-png", type=Path,
                        help="top-down picture of both trials: moved objects with arrows, added and removed marked")
    parser.add_argument("--device", default="auto", help="torch device (auto, cpu, cuda)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--closed-world", action="store_true",
                        help="the paper's closed world: every new instance may take a reference id (no novelty "
                             "rejection, no geometric check of the matches); moved / removed are still reported")
    parser.add_argument("--moved-threshold", type=float, default=DEFAULT_MOVED_THRESHOLD_M, metavar="M",
                        help=f"a matched object moved when its motion carries its centroid farther than M metres "
                             f"(default {DEFAULT_MOVED_THRESHOLD_M})")
    add_trial_arguments(parser)
    args = parser.parse_args(argv)
    configure_logging(args.verbose)
    try:
        gt = load_gt(args.gt) if args.gt else None
        reports, open_world, payload = [], [], None
        reported_model_free: set[str] = set()  # appearance/clip alone do not depend on the model
        for n, model_dir in enumerate(args.model):
            model = SceneModel.load(model_dir, args.device)
            reader = reader_from_args(parser, args, args.bag)
            frames = tqdm(reader, desc=f"associate {args.bag.name}", unit="frame", disable=args.no_progress)
            trial = associate_trial(model, frames, args.k, map_config_from_args(args))
            trial.frames_dropped = reader.stats.skipped_total
            novelty = None if args.closed_world else calibrate_novelty(model.bank, args.k)
            registrations = trial_registrations(trial, model.reference_clouds)
            if novelty is None and not args.closed_world:
                print(f"{model_dir}: the memory bank is too small to calibrate novelty: closed world", file=sys.stderr)
            scored_gt = gt
            if gt is not None and trial.instance_map.tracker is not None:
                scored_gt, instance_reports = per_frame_gt(gt, model_dir, trial.instance_map)
                for trial_name, instance_summary in instance_reports.items():
                    print(instance_summary.row(trial_name))
            arch = model.embedding.encoder.__class__.__name__
            label = arch if len(args.model) == 1 else f"{arch}[{model_dir.name}]"
            wanted = ([args.method] if n == 0 else []) + (args.methods if gt else [])
            for method in dict.fromkeys(wanted):
                model_free = not method.startswith("bye")
                if model_free and method in reported_model_free:
                    continue
                assignment = assign(method, trial, model.reference_clouds, args.weight, args.clip_weights, novelty,
                                    None if args.closed_world else registrations)
                changes = trial_changes(trial, assignment, registrations, args.moved_threshold)
                if n == 0 and method == args.method:
                    payload = trial_payload(trial, method, assignment, changes)
                    if args.map_png:
                        args.map_png.parent.mkdir(parents=True, exist_ok=True)
                        draw_changes_map(model.reference_clouds, registrations.new_clouds, changes, args.map_png,
                                         f"{args.bag.name}: {method}")
                        print(f"wrote {args.map_png}")
                if gt and method in args.methods:
                    name = method if model_free else f"{label} {method}"
                    reports.append(success(scored_gt, assignment, name))
                    open_world.append(open_world_scores(scored_gt, assignment, changes, name))
                    if model_free:
                        reported_model_free.add(method)
            hidden = ("" if model.reference_views is None else
                      f"; {len(trial.hidden_in_reference)} where the reference trial saw something no mask claimed")
            print(f"{label}: {len(trial.state.new_ids)} new instances from {trial.frames} frames "
                  f"({reader.stats.skipped_total} skipped){hidden}")
    except (BagError, CheckpointError, BankError, ScoreProviderError, ValueError, FileNotFoundError) as error:
        print(f"evaluate: {error}", file=sys.stderr)
        return 2
    if args.output:
        validate(payload, "associations")
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(json.dumps(payload, indent=1))
        print(f"wrote {args.output} ({args.method})")
    if gt:
        print(success_table(reports))
        print(open_world_table(open_world))
        chart = args.chart or (args.output.parent if args.output else Path(".")) / "success.png"
        draw_success_chart(reports, chart, f"scene {gt.get('scene_seed')}: association success")
        print(f"wrote {chart}")
        if args.report:
            args.report.write_text(json.dumps({r.method: {
                "correct": r.correct, "total": r.total, "by_category": dict(r.by_category),
                "by_tag": dict(r.by_tag)} for r in reports}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
