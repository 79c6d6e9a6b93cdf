"""glibc malloc settings for a process that allocates and frees large tensors many times a second."""

from __future__ import annotations

import ctypes
import ctypes.util

M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
KEEP_BYTES = 1 << 30


def reuse_freed_memory() -> bool:
    """Have glibc serve allocations up to 1 GiB from its heap and keep freed heap memory for reuse.

    By default a block of more than 128 KiB-32 MiB is a fresh mmap and goes back to the kernel when freed,
    so every training step's 16-128 MB tensors are page-faulted in and zeroed again: the default PointNet
    step took 162 ms with the defaults and 125 ms with these settings (387 / 265 ms before the fused widest
    layer; 2 cores). Process-wide and not undone; memory freed at a peak stays with the process. Returns
    False where the C library has no mallopt (not glibc)."""
    name = ctypes.util.find_library("c")
    mallopt = getattr(ctypes.CDLL(name), "mallopt", None) if name else None
    if mallopt is None:
        return False
    return bool(mallopt(M_MMAP_THRESHOLD, KEEP_BYTES)) and bool(mallopt(M_TRIM_THRESHOLD, 2 * KEEP_BYTES))
