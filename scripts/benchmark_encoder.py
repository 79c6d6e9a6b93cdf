#!/usr/bin/env python3
"""Encoder inference speed: ms per observation of the whole encoder path, batch 1 and 32, beside its floor.

Inputs are synthetic partial views of 2000-8000 points (what a 640x480 instance mask gives) run
through `EmbeddingModel.embed` (voxel 1 cm + farthest point sampling, then an eval-mode forward) and a
k = 10 query of a 3000-entry memory bank. The floor is the network's matmul FLOPs at the float32 matmul
rate measured in the same run (`compute_floor`). The paper reports 11.3 ms/sample at batch 32 on a
desktop GPU. Example:

    .venv/bin/python scripts/benchmark_encoder.py --num-points 256 1024
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "test"))  # synthetic_shapes

import byenc_ros  # noqa: E402, F401  (before torch loads: the package's OMP_WAIT_POLICY)

# isort: split
import torch  # noqa: E402
from compute_floor import forward_mflop, matmul_gflops  # noqa: E402
from synthetic_shapes import make_scene  # noqa: E402

from byenc_ros.bank import MemoryBank  # noqa: E402
from byenc_ros.checkpoint import EmbeddingModel  # noqa: E402
from byenc_ros.encoders import build_encoder  # noqa: E402
from byenc_ros.preprocess import preprocess_batch  # noqa: E402
from byenc_ros.training import TrainConfig  # noqa: E402


def time_per_sample(function, clouds: list[np.ndarray] | np.ndarray, batch: int, repeats: int) -> float:
    """Median over repeats of the ms per item of running function on all clouds (or embeddings), `batch` at a
    time."""
    function(clouds[:batch])
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        for first in range(0, len(clouds), batch):
            function(clouds[first : first + batch])
        times.append((time.perf_counter() - started) * 1000.0 / len(clouds))
    return float(np.median(times))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--archs", nargs="+", default=["pointnet", "dgcnn"])
    parser.add_argument("--num-points", type=int, nargs="+", default=[256, 1024])
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 32])
    parser.add_argument("--repeats", type=int, default=3, help="passes over the 64 clouds")
    parser.add_argument("--threads", type=int, default=len(os.sched_getaffinity(0)))
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--subsample-factor", type=int, default=TrainConfig().subsample_factor,
                        help="preprocess_points' thinning of large clouds (0 = the paper's sampling)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    _, clouds, _ = make_scene(16, 4, seed=0, points_range=(2000, 8000))
    sizes = [len(c) for c in clouds]
    print(
        f"{len(clouds)} clouds of {min(sizes)}-{max(sizes)} points (mean {np.mean(sizes):.0f}); "
        f"device {args.device}, {args.threads} threads, subsample factor {args.subsample_factor}, "
        f"load {os.getloadavg()[0]:.2f}"
    )
    gflops = matmul_gflops()
    print(f"float32 2048x2048 matmul: {gflops:.0f} GFLOP/s")
    rng = np.random.default_rng(0)
    bank = MemoryBank(rng.normal(size=(3000, 128)).astype(np.float32), rng.integers(0, 30, 3000), {})
    print(
        f"{'arch':<9} {'points':>6} {'batch':>5} {'preprocess':>11} {'network':>8} {'query':>6} "
        f"{'total ms/sample':>16} {'floor':>6} {'x floor':>8}"
    )
    for arch in args.archs:
        for num_points in args.num_points:
            model = EmbeddingModel(build_encoder(arch), num_points, 0.01, True, args.device, args.subsample_factor)
            floor = forward_mflop(arch, num_points) / gflops
            for batch in args.batches:
                total = time_per_sample(
                    lambda c, b=batch, f=model.embed: bank.query(f(c, batch_size=b)), clouds, batch, args.repeats
                )
                embedded = time_per_sample(
                    lambda c, b=batch, f=model.embed: f(c, batch_size=b), clouds, batch, args.repeats
                )
                prep = time_per_sample(
                    lambda c, m=model: preprocess_batch(c, m.num_points, m.voxel_size, m.subsample_factor),
                    clouds, batch, args.repeats,
                )
                query = time_per_sample(bank.query, model.embed(clouds, batch_size=batch), batch, args.repeats)
                print(
                    f"{arch:<9} {num_points:>6} {batch:>5} {prep:>11.2f} {embedded - prep:>8.2f} "
                    f"{query:>6.2f} {total:>16.2f} {floor:>6.2f} {total / floor:>8.1f}"
                )
    print(f"load after: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
