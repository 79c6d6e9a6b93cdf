"""`pipeline`: the mapper, encoder and association nodes started, watched and stopped together, for a robot with
one computer. Each node runs in its own process behind the usual topics, with the same names, parameters and
arguments as the separate executables (`pipeline --ros-args ...` passes its arguments to all three).

Why processes: the three nodes in one process (a MultiThreadedExecutor) share one interpreter lock, and the
mapper's and association's Python work kept the encoder waiting. At 1x on a 640x480 10 Hz trial (2 cores) that
process counted 72 of 300 frames (p95 3.4 s from frame to tally); the same nodes as processes counted all 300.

Ctrl-C (SIGINT) or SIGTERM is passed on to the nodes, each stops cleanly, and `pipeline` returns once all have;
when one node ends on its own (it could not start, or crashed), the others are stopped and `pipeline` returns that
node's exit status. The nodes get SIGTERM if `pipeline` itself is killed.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from types import FrameType

NODE_MODULES = ("byenc_ros.nodes.mapper_node", "byenc_ros.nodes.encoder_node", "byenc_ros.nodes.association_node")
PR_SET_PDEATHSIG = 1
POLL_PERIOD_S = 0.1


def _exit_with_parent() -> None:
    """In a node's process before it starts: SIGTERM when the pipeline process dies (Linux)."""
    name = ctypes.util.find_library("c")
    if name:
        ctypes.CDLL(name).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def run_nodes(modules: Sequence[str], arguments: Sequence[str]) -> int:
    """Start `python -m module *arguments` for each module, wait until all have ended; the exit status of the
    first to end on its own, or after a forwarded signal the first non-zero one (0 when all stopped cleanly)."""
    nodes = [subprocess.Popen([sys.executable, "-m", module, *arguments], process_group=0,
                              preexec_fn=_exit_with_parent) for module in modules]
    stopping = False

    def stop(signum: int, frame: FrameType | None = None) -> None:
        nonlocal stopping
        stopping = True
        for node in nodes:
            if node.poll() is None:
                node.send_signal(signum)

    handlers = {signum: signal.signal(signum, stop) for signum in (signal.SIGINT, signal.SIGTERM)}
    first_ended: int | None = None
    try:
        while not all([node.poll() is not None for node in nodes]):  # a list: poll every node each time
            ended = [node.returncode for node in nodes if node.returncode is not None]
            if ended and not stopping:  # a node ended on its own: stop the others
                first_ended = ended[0]
                stop(signal.SIGINT)
            time.sleep(POLL_PERIOD_S)
    finally:
        for signum, handler in handlers.items():
            signal.signal(signum, handler)
    status = first_ended if first_ended is not None else next((n.returncode for n in nodes if n.returncode), 0)
    return status if status >= 0 else 128 - status  # killed by signal N: 128 + N, as a shell says it


def main(args: list[str] | None = None) -> int:
    return run_nodes(NODE_MODULES, (sys.argv if args is None else args)[1:])


if __name__ == "__main__":
    sys.exit(main())
