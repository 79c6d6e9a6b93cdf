"""byenc_ros: BYE (Build Your Encoder) object association for ROS 2."""

import os

# torch's OpenMP threads sleep while they wait instead of spinning; read when torch loads, so it holds for the
# processes whose first torch import comes through this package (an explicit OMP_WAIT_POLICY wins). Training on
# the 2 cores took 51 s spinning and 61 s passive when idle, but 301 s spinning and 101 s passive beside one
# CPU-bound process: a robot's computer is busy with other work (scripts/benchmark_training.py, scene 5201).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
