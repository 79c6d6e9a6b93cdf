"""What the live nodes share: declared parameters, QoS profiles, per-kind throttled warnings, main()."""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Mapping, Sequence
from types import SimpleNamespace
from typing import Any

import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

from byenc_ros.live import WarningThrottle
from byenc_ros.resources import resource_path

# name -> (default, description); the default fixes the parameter's type.
ParameterTable = Mapping[str, tuple[Any, str]]

# the parameter of every node's ProblemLog
WARNING_PERIOD_PARAMETER: ParameterTable = {
    "warning_period_s": (5.0, "bad-input warnings of one kind are shown at most once per this period [s]"),
}


FASTDDS_PROFILE_VARIABLE = "FASTRTPS_DEFAULT_PROFILES_FILE"


def use_fastdds_profile() -> None:
    """Before rclpy.init: unless the user chose a Fast DDS profile, use config/fastdds.xml (a shared-memory
    segment large enough for 640x480 images; see the comment in that file). Other RMWs are left alone."""
    if os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp") != "rmw_fastrtps_cpp":
        return
    try:
        os.environ.setdefault(FASTDDS_PROFILE_VARIABLE, str(resource_path("config", "fastdds.xml")))
    except FileNotFoundError:  # an install without the package's data files: Fast DDS defaults
        pass


class StartupError(RuntimeError):
    """A node cannot start (bad parameter, model directory that does not load); the text says why."""


def declare_parameters(node: Node, table: ParameterTable) -> SimpleNamespace:
    """Declare every parameter (read-only: nodes read them once at start) and return their values."""
    values = {}
    for name, (default, description) in table.items():
        descriptor = ParameterDescriptor(description=description, read_only=True)
        values[name] = node.declare_parameter(name, default, descriptor).value
    return SimpleNamespace(**values)


def sensor_qos(depth: int) -> QoSProfile:
    """Sensor-data QoS (best effort, volatile) with the given history depth."""
    return QoSProfile(history=qos_profile_sensor_data.history, depth=depth,
                      reliability=qos_profile_sensor_data.reliability, durability=qos_profile_sensor_data.durability)


def reliable_qos(depth: int) -> QoSProfile:
    """Reliable, volatile, keep last `depth`: the pipeline's per-frame topics, so no frame is lost."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def latched_qos() -> QoSProfile:
    """Reliable + transient-local, depth 1: a subscriber that joins late still gets the latest message."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


class ProblemLog:
    """Warnings about bad input, throttled per problem kind (rclpy's own throttle is per call site)."""

    def __init__(self, node: Node, period_s: float):
        self._logger = node.get_logger()
        self._throttle = WarningThrottle(period_s)
        self.count = 0

    def warn(self, message: str) -> None:
        self.count += 1
        held = self._throttle.admit(message, time.monotonic())
        if held is not None:
            self._logger.warning(message + (f" ({held} more like this not shown)" if held else ""))


def spin_nodes(factories: Sequence[Callable[[], Node]], args: list[str] | None = None,
               executor_factory: Callable[[], Executor] = SingleThreadedExecutor) -> int:
    """Create the nodes, spin until Ctrl-C or shutdown, clean up; 1 when a node cannot start."""
    use_fastdds_profile()
    rclpy.init(args=args)
    nodes: list[Node] = []
    try:
        for factory in factories:
            nodes.append(factory())
        executor = executor_factory()
        for node in nodes:
            executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except StartupError as error:
        rclpy.logging.get_logger("byenc_ros").fatal(str(error))
        return 1
    finally:
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
