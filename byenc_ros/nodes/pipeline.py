"""`pipeline`: mapper, encoder and association nodes in one process (MultiThreadedExecutor), for a robot with
one computer. Same node classes, names and parameters as the separate executables."""

from __future__ import annotations

import sys

from rclpy.executors import MultiThreadedExecutor

from byenc_ros.nodes.association_node import AssociationNode
from byenc_ros.nodes.common import spin_nodes
from byenc_ros.nodes.encoder_node import EncoderNode
from byenc_ros.nodes.mapper_node import MapperNode


def main(args: list[str] | None = None) -> int:
    # A thread per callback group: the three nodes' default groups and the association's instance-map group.
    return spin_nodes([MapperNode, EncoderNode, AssociationNode], args, lambda: MultiThreadedExecutor(num_threads=4))


if __name__ == "__main__":
    sys.exit(main())
