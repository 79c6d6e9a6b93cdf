"""What the live nodes share: declared parameters, QoS profiles, per-kind throttled warnings, main()."""

from __future__ import annotations

import array
import gc
import os
import signal
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter as RclpyParameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rclpy.signals import SignalHandlerOptions

from byenc_ros.live import WarningThrottle
from byenc_ros.resources import resource_path


@dataclass(frozen=True)
class ParameterSpec:
    """A node parameter: default (which fixes its type), description, and an inclusive numeric range or a
    set of allowed strings, carried in its descriptor (`ros2 param describe`) and checked at start."""

    default: Any
    description: str
    range: tuple[float, float] | None = None
    choices: tuple[str, ...] | None = None

    def checked(self, value: Any) -> Any:
        """The value as the parameter's type; ValueError saying what is allowed."""
        kind = type(self.default)
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)  # `-p rate:=5` reads as an integer
        if kind is list:  # a list of numbers (rclpy gives arrays as array.array, or ints where all are whole)
            if not isinstance(value, list | tuple | array.array) or not all(
                    isinstance(v, int | float) and not isinstance(v, bool) for v in value):
                raise ValueError("is not a list of numbers")
            if len(value) != len(self.default):
                raise ValueError(f"has {len(value)} numbers, expected {len(self.default)}")
            value = [float(v) for v in value]
        if type(value) is not kind:
            raise ValueError(f"is a {type(value).__name__}, expected a {kind.__name__}")
        if self.range is not None and not self.range[0] <= value <= self.range[1]:
            raise ValueError(f"is outside its range [{self.range[0]}, {self.range[1]}]")
        if self.choices is not None and value not in self.choices:
            raise ValueError(f"is not one of {', '.join(self.choices)}")
        return value

    def descriptor(self) -> ParameterDescriptor:
        """Read-only descriptor with the type, range and allowed values."""
        descriptor = ParameterDescriptor(description=self.description, read_only=True,
                                         type=RclpyParameter.Type.from_parameter_value(self.default).value)
        if self.range is not None and isinstance(self.default, int):
            descriptor.integer_range = [IntegerRange(from_value=int(self.range[0]), to_value=int(self.range[1]))]
        elif self.range is not None:
            descriptor.floating_point_range = [FloatingPointRange(from_value=float(self.range[0]),
                                                                  to_value=float(self.range[1]))]
        if self.choices is not None:
            descriptor.additional_constraints = f"one of: {', '.join(self.choices)}"
        return descriptor


ParameterTable = Mapping[str, ParameterSpec]
QOS_DEPTH_RANGE = (1, 1000)  # history depths

# the parameter of every node's ProblemLog
WARNING_PERIOD_PARAMETER: ParameterTable = {
    "warning_period_s": ParameterSpec(5.0, "bad-input warnings of one kind are shown at most once per this "
                                           "period [s]", (0.0, 86400.0)),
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
    """Declare every parameter (read-only: nodes read them once at start) and return their values; a value
    of the wrong type or outside its range is a StartupError naming the parameter and what is allowed."""
    values = {}
    for name, spec in table.items():
        given = node.declare_parameter(
            name, spec.default, ParameterDescriptor(description=spec.description, dynamic_typing=True)).value
        try:
            value = spec.checked(given)
        except ValueError as error:
            raise StartupError(f"{node.get_name()}: parameter {name} {given!r} {error}") from None
        node.set_parameters([RclpyParameter(name, value=value)])
        node.set_descriptor(name, spec.descriptor())
        values[name] = value
    return SimpleNamespace(**values)


def sensor_qos(depth: int) -> QoSProfile:
    """Sensor-data QoS (best effort, volatile) with the given history depth."""
    return QoSProfile(history=qos_profile_sensor_data.history, depth=depth,
                      reliability=qos_profile_sensor_data.reliability, durability=qos_profile_sensor_data.durability)


def reliable_qos(depth: int) -> QoSProfile:
    """Reliable, volatile, keep last `depth`: the pipeline's per-frame topics, so no frame is lost."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def latched_qos(depth: int = 1) -> QoSProfile:
    """Reliable + transient-local, keep last `depth` (1: latched): a subscriber that joins late still gets the
    latest `depth` messages."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE,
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


# The executor wakes at least this often. With executor.spin() (an unbounded wait), an encoder at rest after a
# trial now and then did not stop on Ctrl-C: its main thread stayed in rcl_wait (3 of 6 full test runs). Waking
# up lets a stop request or a shut-down context end the loop.
WAKE_PERIOD_S = 0.25
SHUTDOWN_WAIT_S = 5.0  # for callbacks still running when the loop ends


class StopRequest:
    """The signal handler for SIGINT and SIGTERM: it notes the signal, and the main loop ends between callbacks.

    Not rclpy's signal handlers, which shut the context down from a thread of their own: a node destroyed while
    that thread was still in rcl_shutdown died of a segmentation fault (1 in 33 Ctrl-C of a mapper, in rclpy's
    destroy_node). Nor a KeyboardInterrupt raised in the handler: raised while rclpy converted a message, it came
    out of spin_once as a RuntimeError (1 in 80)."""

    def __init__(self) -> None:
        self.signal: int | None = None
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, self._note)

    def _note(self, signum: int, frame: object) -> None:
        self.signal = signum


def spin_nodes(factories: Sequence[Callable[[], Node]], args: list[str] | None = None) -> int:
    """Create the nodes, spin until Ctrl-C, SIGTERM or shutdown, clean up; 1 when a node cannot start."""
    stop = StopRequest()
    use_fastdds_profile()
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    nodes: list[Node] = []
    executor: SingleThreadedExecutor | None = None
    try:
        for factory in factories:
            nodes.append(factory())
        executor = SingleThreadedExecutor()
        for node in nodes:
            executor.add_node(node)
        while executor.context.ok() and stop.signal is None:  # not executor.spin(): see WAKE_PERIOD_S
            executor.spin_once(timeout_sec=WAKE_PERIOD_S)
    except ExternalShutdownException:
        pass
    except StartupError as error:
        rclpy.logging.get_logger("byenc_ros").fatal(str(error))
        return 1
    finally:
        if executor is not None:
            # drops the executor's suspended wait (its ExitStack holds the nodes' handles "in use"): without it, a
            # node stopped while callbacks were ready spun at 90 % CPU in destroy_node, never returning
            executor.shutdown(timeout_sec=SHUTDOWN_WAIT_S)
        for node in nodes:
            node.destroy_node()
        # a node whose constructor raised StartupError lives on in reference cycles: free its handles now, while
        # the context is up, not in interpreter teardown (a CI run once hung there for 120 s after the message)
        gc.collect()
        rclpy.try_shutdown()
    return 0
