#!/usr/bin/env python3
"""Memory-bank kNN query time (exact, Euclidean) on a synthetic bank, plus save/load time.

Prints the median and p95 milliseconds per call for each query batch size. Example:

    .venv/bin/python scripts/benchmark_bank.py --entries 50000 --dim 128 --batches 1 32 256
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from byenc_ros.bank import MemoryBank  # noqa: E402


def timed_ms(call, repeats: int) -> tuple[float, float]:
    call()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        times.append((time.perf_counter() - start) * 1e3)
    return float(np.median(times)), float(np.percentile(times, 95))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--entries", type=int, default=50_000, help="bank size L")
    parser.add_argument("--dim", type=int, default=128, help="embedding dimension D")
    parser.add_argument("--instances", type=int, default=40, help="reference instances")
    parser.add_argument("--k", type=int, default=10)
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 32, 256], help="query batch sizes Q")
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    args = parser.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)

    rng = np.random.default_rng(0)
    ids = rng.integers(1, args.instances + 1, args.entries)
    centres = rng.normal(size=(args.instances + 1, args.dim)).astype(np.float32)
    embeddings = centres[ids] + 0.5 * rng.normal(size=(args.entries, args.dim)).astype(np.float32)
    centroids = {i: rng.uniform(-3, 3, 3) for i in range(1, args.instances + 1)}
    bank = MemoryBank(embeddings, ids, centroids)
    print(f"bank L={args.entries} D={args.dim} k={args.k} torch threads={torch.get_num_threads()}")
    for batch in args.batches:
        queries = rng.normal(size=(batch, args.dim)).astype(np.float32)
        median, p95 = timed_ms(lambda q=queries: bank.query(q, k=args.k), args.repeats)
        print(f"query Q={batch:4d}: median {median:8.2f} ms  p95 {p95:8.2f} ms  ({median / batch:.3f} ms/query)")
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "bank.npz"
        save_ms, _ = timed_ms(lambda: bank.save(path), 5)
        load_ms, _ = timed_ms(lambda: MemoryBank.load(path, expected_dim=args.dim), 5)
        size_mb = path.stat().st_size / 1e6
    print(f"save {save_ms:.1f} ms, load {load_ms:.1f} ms, file {size_mb:.1f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
