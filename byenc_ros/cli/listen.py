"""`listen`: subscribe to byenc/associations as any ROS 2 subscriber does; print each update, then the final
assignment as a table, and exit (exit status 1 when no final message came within --timeout)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.utilities import remove_ros_args
from std_msgs.msg import String

from byenc_ros.nodes.common import latched_qos
from byenc_ros.wire import ASSOCIATIONS_TOPIC, PayloadError, parse_associations


def update_line(payload: dict[str, Any]) -> str:
    """One line per update: stamp, final flag, objects, matched objects, observations counted."""
    objects = payload["objects"]
    matched = sum(item["reference_id"] is not None for item in objects)
    observations = sum(item["observations"] for item in objects)
    stamp = payload["stamp"]
    return (f"{stamp['sec']}.{stamp['nanosec']:09d} {'final' if payload['final'] else 'running'}: "
            f"{len(objects)} new objects, {matched} matched, {observations} observations ({payload['method']})")


def assignment_table(payload: dict[str, Any]) -> str:
    """The final assignment: per new object its reference id, status and displacement (open world), score."""
    lines = [f"{'new id':>8} {'reference id':>13} {'status':>10} {'moved by':>9} {'score':>7} {'majority':>9} "
             f"{'observations':>13}"]
    for item in payload["objects"]:
        reference = "-" if item["reference_id"] is None else str(item["reference_id"])
        majority = "-" if item["majority_id"] is None else str(item["majority_id"])
        moved_by = f"{item['displacement_m']:.2f} m" if item.get("moved") else "-"
        lines.append(f"{item['new_id']:>8} {reference:>13} {item.get('status', '-'):>10} {moved_by:>9} "
                     f"{item['score']:>7.3f} {majority:>9} {item['observations']:>13}")
    if "removed_reference_ids" in payload:
        lines.append(f"removed reference ids: {payload['removed_reference_ids'] or 'none'}; not seen this time: "
                     f"{payload['unseen_reference_ids'] or 'none'}")
    else:
        lines.append(f"unmatched reference ids: {payload['unmatched_reference_ids'] or 'none'}")
    if "frames" in payload:
        lines.append(f"frames voted on: {payload['frames']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(prog="listen", description=__doc__)
    parser.add_argument("--topic", default=ASSOCIATIONS_TOPIC,
                        help=f"associations topic (default {ASSOCIATIONS_TOPIC}: relative, so /{ASSOCIATIONS_TOPIC} "
                             "in the root namespace and moved by `--ros-args -r __ns:=/robot1`)")
    parser.add_argument("--timeout", type=float, default=600.0, help="give up after S seconds (default 600)")
    parser.add_argument("--output", type=Path, help="write the final payload (JSON)")
    parser.add_argument("--record", type=Path,
                        help="append every update as a JSON line {received_ns, payload} (receive time: wall clock)")
    parser.add_argument("--quiet", action="store_true", help="print only the final table")
    args = parser.parse_args(remove_ros_args(["listen", *argv])[1:])
    rclpy.init(args=["listen", *argv])
    node = Node("listen")
    final: list[dict[str, Any]] = []

    def on_message(message: String) -> None:
        received_ns = time.time_ns()
        try:
            payload = parse_associations(message.data)
        except PayloadError as error:
            node.get_logger().warning(f"not an associations payload: {error}")
            return
        if args.record:
            with args.record.open("a") as stream:
                stream.write(json.dumps({"received_ns": received_ns, "payload": payload}) + "\n")
        if not args.quiet:
            print(update_line(payload), flush=True)
        if payload["final"]:
            final.append(payload)

    subscription = node.create_subscription(String, args.topic, on_message, latched_qos())
    topic = subscription.topic_name
    deadline = time.monotonic() + args.timeout
    try:
        while not final and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        return 130
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    if not final:
        print(f"listen: no final message on {topic} within {args.timeout:.0f} s", file=sys.stderr)
        return 1
    print(assignment_table(final[0]))
    if args.output:
        args.output.write_text(json.dumps(final[0], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
