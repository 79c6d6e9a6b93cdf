"""The compute floor that the speed benchmarks print beside their figures (issue 14).

Floor = the network's matrix-product FLOPs at the rate this machine reaches on a large float32 matmul,
measured in the same run: what the arithmetic alone would take, with no memory traffic, no Python and no
preprocessing. Training counts forward + backward as 3x the forward FLOPs.
"""

from __future__ import annotations

import time

import torch
from torch.utils.flop_counter import FlopCounterMode

from byenc_ros.encoders import build_encoder


def matmul_gflops(size: int = 2048, repeats: int = 10) -> float:
    """GFLOP/s of a size x size float32 matmul with torch's current thread count (best of 3 runs)."""
    a, b = torch.randn(size, size), torch.randn(size, size)
    a @ b
    best = 0.0
    for _ in range(3):
        started = time.perf_counter()
        for _ in range(repeats):
            a @ b
        best = max(best, repeats * 2.0 * size**3 / (time.perf_counter() - started) / 1e9)
    return best


def forward_mflop(arch: str, num_points: int) -> float:
    """Matrix-product MFLOP of one observation through the backbone (paper sizes, eval mode)."""
    model = build_encoder(arch).eval()
    counter = FlopCounterMode(display=False)
    with counter, torch.inference_mode():
        model(torch.randn(1, num_points, 6))
    return counter.get_total_flops() / 1e6
