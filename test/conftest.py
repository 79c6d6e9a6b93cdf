"""Shared fixtures: synthetic frames of a known scene (boxes seen by a pinhole camera), one colcon build."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from byenc_ros.frames import Frame

REPO = Path(__file__).resolve().parents[1]
STAMP0_NS = 1_700_000_000_000_000_000


def plane_frame(index: int, width: int = 64, height: int = 48, seed: int = 0) -> Frame:
    """A frame looking at a fronto-parallel wall 2 m away that carries two rectangular instances."""
    rng = np.random.default_rng(seed + index)
    K = np.array([[60.0, 0.0, width / 2], [0.0, 60.0, height / 2], [0.0, 0.0, 1.0]])
    depth = np.full((height, width), 2.0, np.float32)
    instances = np.zeros((height, width), np.int32)
    instances[5:25, 5:25] = 7
    instances[20:45, 35:60] = 300
    rgb = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    T = np.eye(4)
    T[:3, 3] = [0.05 * index, 0.0, 0.0]
    return Frame(STAMP0_NS + index * 100_000_000, rgb, depth, instances, K, T)


@pytest.fixture
def plane_frames() -> list[Frame]:
    return [plane_frame(i) for i in range(4)]


@pytest.fixture(scope="session")
def colcon_install(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`colcon build` of this checkout, once per test session; returns the install base (source its setup.bash).
    Its parent holds the build base `build/` and the log base `log/`."""
    work = tmp_path_factory.mktemp("colcon")
    colcon = Path(sys.executable).with_name("colcon")
    result = subprocess.run([str(colcon), "--log-base", str(work / "log"), "build", "--base-paths", str(REPO),
                             "--build-base", str(work / "build"), "--install-base", str(work / "install")],
                            cwd=work, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, f"colcon build failed:\n{result.stdout}\n{result.stderr}"
    return work / "install"
