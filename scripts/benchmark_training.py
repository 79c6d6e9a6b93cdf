#!/usr/bin/env python3
"""Training wall time and association quality of a training config on one scene.

Scene: a simulated scene directory (`simulate --out DIR`: DIR/reference, DIR/new, DIR/gt.json) whose
trials are mapped into observations, or (no --scene) synthetic partial views of random shapes, a new
trial being fresh views of the same objects. Trains on the reference observations with
`train_encoder`, embeds both trials with the kept checkpoint and reports, with raw and L2-normalised
embeddings: k-NN (k = 10) vote accuracy per new observation (all, and of near-duplicate objects),
and association success (Hungarian on the per-object vote shares, as BYE does). Example:

    .venv/bin/python scripts/benchmark_training.py --scene /tmp/scene7 --set temperature=0.2

`--profile` also prints where the training time goes: the torch operators by self CPU time.
The floor printed beside the training time is forward + backward (3x the forward's matmul FLOPs) of every
iteration's 2 x batch_size clouds at the float32 matmul rate measured just before training (`compute_floor`).
Threads: the config's `num_threads`, else what the trainer would pick (`training.free_cpus`), for both.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml
from scipy.optimize import linear_sum_assignment

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "test"))  # synthetic_shapes

import byenc_ros  # noqa: E402, F401  (before torch loads: the package's OMP_WAIT_POLICY)

# isort: split
import torch  # noqa: E402
from compute_floor import forward_mflop, matmul_gflops  # noqa: E402
from synthetic_shapes import make_scene, views_of  # noqa: E402
from torch.profiler import ProfilerActivity, profile  # noqa: E402

from byenc_ros.bag_io import TrialReader  # noqa: E402
from byenc_ros.checkpoint import EmbeddingModel  # noqa: E402
from byenc_ros.mapping import InstanceMap  # noqa: E402
from byenc_ros.training import TrainConfig, free_cpus, train_encoder  # noqa: E402


def simulated_scene(
    scene: Path,
) -> tuple[list[np.ndarray], np.ndarray, list[np.ndarray], np.ndarray, set[int]]:
    """Reference clouds + ids, new clouds + the gt reference id of each (-1: none), near-duplicate new ids."""
    trials = {}
    for trial in ("reference", "new"):
        observations = InstanceMap().integrate_all(TrialReader(scene / trial)).observations
        trials[trial] = ([o.points for o in observations], np.array([o.instance_id for o in observations]))
    gt = json.loads((scene / "gt.json").read_text())
    new_to_reference = {
        o["new_id"]: o["reference_id"] for o in gt["objects"] if o["reference_id"] is not None
    }
    near_duplicates = {o["new_id"] for o in gt["objects"] if "near_duplicate" in o.get("tags", [])}
    new_ids = trials["new"][1]
    truth = np.array([new_to_reference.get(int(i), -1) for i in new_ids])
    return *trials["reference"], trials["new"][0], np.stack([new_ids, truth], axis=1), near_duplicates


def synthetic_scene(
    args: argparse.Namespace,
) -> tuple[list[np.ndarray], np.ndarray, list[np.ndarray], np.ndarray, set[int]]:
    objects, points, labels = make_scene(
        args.objects, args.views, args.seed, near_duplicates=args.near_duplicates
    )
    queries, query_ids = views_of(objects, args.query_views, np.random.default_rng(args.seed + 1000))
    return points, labels, queries, np.stack([query_ids, query_ids], axis=1), set()


def association_scores(
    bank: np.ndarray,
    bank_ids: np.ndarray,
    queries: np.ndarray,
    query_truth: np.ndarray,
    near_duplicates: set[int],
    k: int = 10,
) -> tuple[float, float, float]:
    """Per-observation k-NN vote accuracy (all; near-duplicate objects only: nan if none) and
    Hungarian success over the new objects with a gt match."""
    ids = np.unique(bank_ids)
    distances = (queries**2).sum(1)[:, None] - 2 * queries @ bank.T + (bank**2).sum(1)[None, :]
    neighbours = bank_ids[np.argpartition(distances, k, axis=1)[:, :k]]
    votes = (neighbours[:, :, None] == ids[None, None, :]).sum(axis=1)
    new_ids, truth = query_truth[:, 0], query_truth[:, 1]
    matched = truth >= 0
    correct = ids[votes.argmax(axis=1)] == truth
    per_observation = float(correct[matched].mean())
    near_duplicate = matched & np.isin(new_ids, list(near_duplicates))
    per_near_duplicate = float(correct[near_duplicate].mean()) if near_duplicate.any() else float("nan")
    objects = np.unique(new_ids)
    tally = np.stack([votes[new_ids == o].sum(axis=0) for o in objects]).astype(np.float64)
    rows, cols = linear_sum_assignment(-tally / tally.sum(axis=1, keepdims=True))
    assigned = dict(zip(objects[rows], ids[cols], strict=True))
    expected = {int(o): int(truth[new_ids == o][0]) for o in objects if truth[new_ids == o][0] >= 0}
    success = float(np.mean([assigned.get(o) == r for o, r in expected.items()]))
    return per_observation, per_near_duplicate, success


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--config", type=Path, help="training YAML (default: TrainConfig defaults)")
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key"
    )
    parser.add_argument("--scene", type=Path, help="simulated scene directory (default: synthetic shapes)")
    parser.add_argument("--objects", type=int, default=30, help="synthetic: objects")
    parser.add_argument("--views", type=int, default=100, help="synthetic: reference views per object")
    parser.add_argument("--near-duplicates", type=int, default=8, help="synthetic: near-duplicate objects")
    parser.add_argument("--query-views", type=int, default=20, help="synthetic: new-trial views per object")
    parser.add_argument("--seed", type=int, default=0, help="synthetic: scene seed")
    parser.add_argument("--out", type=Path, help="keep the training outputs here")
    parser.add_argument("--profile", action="store_true", help="print the torch operators by self CPU time")
    args = parser.parse_args(argv)

    values = yaml.safe_load(args.config.read_text()) if args.config else {}
    for item in args.set:
        key, _, text = item.partition("=")
        values[key] = yaml.safe_load(text)
    config = TrainConfig.from_dict({**values, "progress": values.get("progress", False)})

    started = time.perf_counter()
    points, labels, queries, query_truth, near_duplicates = (
        simulated_scene(args.scene) if args.scene else synthetic_scene(args)
    )
    scene_s = time.perf_counter() - started
    config = dataclasses.replace(config, num_threads=config.num_threads or free_cpus())
    torch.set_num_threads(config.num_threads)
    gflops = matmul_gflops()
    load_before = os.getloadavg()[0]
    profiler = profile(activities=[ProfilerActivity.CPU]) if args.profile else contextlib.nullcontext()
    with tempfile.TemporaryDirectory() as scratch, profiler:
        result = train_encoder(points, labels, config, args.out or Path(scratch))
        model = EmbeddingModel.load(result.checkpoint_path)
    if args.profile:
        print(profiler.key_averages().table(sort_by="self_cpu_time_total", row_limit=15))
    model.l2_normalize = False
    floor_s = 3 * forward_mflop(config.arch, config.num_points) * 1e6 * 2 * config.batch_size * result.iterations
    floor_s /= gflops * 1e9
    started = time.perf_counter()
    bank = model.embed(points)
    bank_s = time.perf_counter() - started
    query_embeddings = model.embed(queries)
    scores = []
    for name, normalise in (("raw", False), ("l2", True)):
        b, q = (
            e / np.linalg.norm(e, axis=1, keepdims=True) if normalise else e for e in (bank, query_embeddings)
        )
        per_observation, per_near_duplicate, success = association_scores(
            b, labels, q, query_truth, near_duplicates
        )
        scores.append(
            f"{name}: obs_acc={per_observation:.3f} near_duplicate_obs_acc={per_near_duplicate:.3f} "
            f"success={success:.3f}"
        )
    print(
        f"scene={args.scene or f'synthetic seed {args.seed}'} ({scene_s:.0f} s) reference_obs={len(points)} "
        f"ids={len(np.unique(labels))} new_obs={len(queries)} overrides={values}\n"
        f"train_s={result.elapsed_s:.1f} (preprocess {result.preprocess_s:.1f}) floor_s={floor_s:.1f} "
        f"x_floor={result.elapsed_s / floor_s:.2f} matmul={gflops:.0f}GFLOP/s "
        f"iterations={result.iterations} "
        f"best_it={result.best_iteration} best_val={result.best_val_loss:.4f} bank_embed_s={bank_s:.1f} "
        f"threads={result.threads} "
        f"load1={load_before:.2f}->{os.getloadavg()[0]:.2f} "
        f"peak_rss_mb={resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f}\n" + "  ".join(scores),
        flush=True,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
