"""`encoder`: byenc/observations -> embed each frame's observations as one batch -> k nearest memory-bank
entries -> byenc/votes (JSON per msg_schemas/votes.schema.json)."""

from __future__ import annotations

import json
import sys
from typing import Any

import torch
from rclpy.node import Node
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import String

from byenc_ros.bank import DEFAULT_K, BankError
from byenc_ros.checkpoint import CheckpointError
from byenc_ros.conversions import ConversionError, stamp_to_ns
from byenc_ros.nodes.common import (
    QOS_DEPTH_RANGE,
    WARNING_PERIOD_PARAMETER,
    ParameterSpec,
    ParameterTable,
    ProblemLog,
    StartupError,
    declare_parameters,
    latched_qos,
    reliable_qos,
    spin_nodes,
)
from byenc_ros.scene_model import SceneModel
from byenc_ros.wire import (
    OBSERVATIONS_TOPIC,
    VOTES_HISTORY,
    VOTES_TOPIC,
    observations_from_cloud,
    unpack_cloud,
    votes_payload,
)

PARAMETERS: ParameterTable = {
    "model_dir": ParameterSpec("", "trained scene model directory written by `trainer` (checkpoint + memory bank)"),
    "k": ParameterSpec(DEFAULT_K, "memory-bank neighbours per observation", (1, 1000)),
    "device": ParameterSpec("auto", "torch device: auto (CUDA when available), cpu, cuda or cuda:N"),
    "torch_threads": ParameterSpec(1, "torch CPU threads (0: torch's default, one per core); one frame's batch is "
                                      "small, and on a busy CPU more threads were 10x slower (190 vs 15 ms per "
                                      "frame, 2 cores)", (0, 256)),
    "observations_topic": ParameterSpec(OBSERVATIONS_TOPIC, "input: per-frame partial observations"),
    "votes_topic": ParameterSpec(VOTES_TOPIC, "output: per-frame neighbour reference ids and distances (JSON)"),
    "qos_depth": ParameterSpec(50, "history depth of the reliable observations subscription", QOS_DEPTH_RANGE),
    "votes_history": ParameterSpec(VOTES_HISTORY, "votes messages kept (reliable, transient local) for an "
                                                  "association node that starts late or restarts mid-trial",
                                   QOS_DEPTH_RANGE),
    **WARNING_PERIOD_PARAMETER,
}


class EncoderNode(Node):
    """Loads checkpoint + bank once; per observations message one embedding batch and one bank query."""

    def __init__(self, **kwargs: Any):
        super().__init__("encoder", **kwargs)
        self.params = p = declare_parameters(self, PARAMETERS)
        if not p.model_dir:
            raise StartupError("encoder: parameter model_dir is not set (a directory written by `trainer`)")
        if p.torch_threads > 0:
            torch.set_num_threads(p.torch_threads)
        try:
            self.model = SceneModel.load(p.model_dir, p.device)
        except (CheckpointError, BankError, FileNotFoundError, ValueError) as error:
            raise StartupError(f"encoder: cannot load model_dir {p.model_dir}: {error}") from error
        self.problems = ProblemLog(self, p.warning_period_s)
        self.votes_publisher = self.create_publisher(String, p.votes_topic, latched_qos(p.votes_history))
        self.create_subscription(PointCloud2, p.observations_topic, self._on_observations, reliable_qos(p.qos_depth))
        self.get_logger().info(f"{p.observations_topic} -> {p.votes_topic}: {len(self.model.bank)} bank entries, "
                               f"{len(self.model.bank.reference_ids)} reference objects, k={p.k}")

    def _on_observations(self, message: PointCloud2) -> None:
        stamp_ns = stamp_to_ns(message.header.stamp)
        try:
            new_ids, points = observations_from_cloud(*unpack_cloud(message))
            neighbour_ids, distances = self.model.neighbours(points, self.params.k)
        except (ConversionError, ValueError) as error:  # ValueError: e.g. an observation without finite points
            self.problems.warn(f"observations {stamp_ns}: {error}, skipped")
            return
        payload = votes_payload(message.header.stamp.sec, message.header.stamp.nanosec, self.params.k, new_ids,
                                neighbour_ids, distances, [len(p) for p in points])
        self.votes_publisher.publish(String(data=json.dumps(payload)))


def main(args: list[str] | None = None) -> int:
    return spin_nodes([EncoderNode], args)


if __name__ == "__main__":
    sys.exit(main())
