"""`play --bag BAG`: publish a bag's messages with their recorded stamps, paced by log time (no `ros2 bag play`
needed). The recorded serialised messages go out unchanged; stamps stay as recorded (no /clock). Topics are
published relative to play's namespace: as recorded in the root namespace, under /robot1 with
`--ros-args -r __ns:=/robot1`."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.utilities import remove_ros_args
from tqdm import tqdm

from byenc_ros.bag_io import BagError, bag_topics, iter_bag_messages
from byenc_ros.nodes.common import reliable_qos, use_fastdds_profile
from byenc_ros.ros_messages import message_class

DISCOVERY_GRACE_S = 2.0  # 0.5 s lost the first frames now and then on a loaded 2-core machine


def wait_for_subscribers(node: Node, publishers: dict, timeout_s: float,
                         downstream: Sequence[str] = ()) -> list[str]:
    """Wait until every published topic and every `downstream` topic has a subscriber, or the timeout passes;
    the topics still without one.

    A publisher sees its subscriber a moment before that subscriber has matched the publisher, so a
    short grace period follows (without it the first frames can be lost on best-effort readers).
    """
    deadline = time.monotonic() + timeout_s
    downstream = [node.resolve_topic_name(topic) for topic in downstream]
    missing = [*publishers, *downstream]
    while node.context.ok():  # until Ctrl-C
        missing = [topic for topic, publisher in publishers.items() if publisher.get_subscription_count() == 0]
        missing += [topic for topic in downstream if node.count_subscribers(topic) == 0]
        if not missing or time.monotonic() >= deadline:
            break
        time.sleep(0.05)
    if not missing:
        time.sleep(DISCOVERY_GRACE_S)
    return missing


def play(node: Node, bag: Path, topics: list[str] | None, rate: float, start_s: float, wait_s: float,
         qos_depth: int, downstream: Sequence[str] = (), progress: bool = False) -> int:
    """Publish the bag (until Ctrl-C; with progress, a count on stderr); returns the number of messages published."""
    available = bag_topics(bag)
    wanted = topics or sorted(available)
    unknown = [topic for topic in wanted if topic not in available]
    if unknown:
        raise BagError(f"{bag}: no topic {', '.join(unknown)}; it has {', '.join(sorted(available))}")
    publishers = {topic: node.create_publisher(message_class(available[topic]), topic.lstrip("/"),
                                               reliable_qos(qos_depth)) for topic in wanted}
    if wait_s > 0:
        missing = wait_for_subscribers(node, publishers, wait_s, downstream)
        if missing and node.context.ok():
            node.get_logger().warning(f"no subscriber after {wait_s:.1f} s on {', '.join(missing)}; playing anyway")
    first_ns: int | None = None
    started = time.monotonic()
    count = 0
    cut_offs: list[str] = []
    messages = iter_bag_messages(bag, wanted, cut_offs)
    for message in tqdm(messages, desc=f"play {bag.name}", unit="msg", disable=not progress):
        if first_ns is None:
            first_ns = message.log_time_ns
        offset_s = (message.log_time_ns - first_ns) / 1e9 - start_s
        if offset_s < 0:
            continue
        delay = started + offset_s / rate - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        if not node.context.ok():  # Ctrl-C: rclpy's signal handler shut the context down
            break
        publishers[message.topic].publish(message.data)
        count += 1
    if cut_offs:
        node.get_logger().warning(f"{bag.name}: {'; '.join(cut_offs)}; {count} messages played")
    return count


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(prog="play", description=__doc__)
    parser.add_argument("--bag", type=Path, required=True, help="rosbag2 directory or .mcap file")
    parser.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default 1)")
    parser.add_argument("--start", type=float, default=0.0, help="skip the first S seconds of the bag")
    parser.add_argument("--topics", nargs="+", help="topics to publish (default: all in the bag)")
    parser.add_argument("--wait-subscribers", type=float, default=0.0, metavar="S",
                        help="wait up to S seconds until every topic has a subscriber (default: do not wait)")
    parser.add_argument("--downstream", nargs="+", default=[], metavar="TOPIC",
                        help="with --wait-subscribers, also wait until these topics have a subscriber (e.g. "
                             "byenc/observations byenc/votes: the encoder and association nodes are up)")
    parser.add_argument("--linger", type=float, default=1.0, metavar="S",
                        help="keep running S seconds after the last message so reliable readers get it all")
    parser.add_argument("--qos-depth", type=int, default=10, help="publisher history depth (reliable QoS)")
    parser.add_argument("--no-progress", action="store_true", help="no progress count")
    args = parser.parse_args(remove_ros_args(["play", *argv])[1:])
    if args.rate <= 0:
        parser.error("--rate must be positive")
    use_fastdds_profile()
    rclpy.init(args=["play", *argv])
    node = Node("play")
    try:
        started = time.monotonic()
        count = play(node, args.bag, args.topics, args.rate, args.start, args.wait_subscribers, args.qos_depth,
                     args.downstream, progress=not args.no_progress)
        if not node.context.ok():
            print(f"play: interrupted after {count} messages", file=sys.stderr)
            return 130
        node.get_logger().info(f"published {count} messages in {time.monotonic() - started:.1f} s")
        time.sleep(args.linger)
    except BagError as error:
        print(f"play: {error}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        return 130
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
