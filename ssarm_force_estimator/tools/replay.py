"""ssarm_replay: publish a rosbag2's messages (mcap or sqlite3) with their recorded timing."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
import signal
import sys
import time
from typing import Any

from ssarm_force_estimator.tools.bag_io import (
    BagError,
    message_class,
    one_line,
    open_reader,
    publisher_qos,
    split_ros_args,
)

CLOCK_TOPIC = '/clock'


@dataclass
class Track:
    """One replayed topic: its publisher and how many messages went out."""

    topic: str
    msgtype: str
    publisher: Any
    count: int = 0


def parse_remaps(items: list[str]) -> dict[str, str]:
    """Parse FROM:=TO topic remappings; ValueError on a malformed one."""
    remaps = {}
    for item in items:
        source, sep, target = item.partition(':=')
        if not sep or not source or not target:
            raise ValueError(f'malformed remap {item!r}, expected FROM:=TO')
        remaps[source] = target
    return remaps


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of ssarm_replay (ros2 bag play's option names)."""
    parser = argparse.ArgumentParser(
        prog='ssarm_replay', description=__doc__,
        epilog='Stop with Ctrl-C or SIGTERM. Arguments after --ros-args go to ROS.')
    parser.add_argument('bag', type=Path, help='bag folder (mcap or sqlite3 rosbag2)')
    parser.add_argument('-r', '--rate', type=float, default=1.0,
                        help='playback speed factor (default 1: recorded timing)')
    parser.add_argument('--clock', type=float, nargs='?', const=100.0, default=None,
                        metavar='HZ', help='publish /clock from bag time at HZ (default 100)')
    parser.add_argument('-l', '--loop', action='store_true', help='play the bag again and again')
    parser.add_argument('--topics', nargs='+', metavar='T', help='replay only these topics')
    parser.add_argument('-m', '--remap', action='append', default=[], metavar='FROM:=TO',
                        help='publish topic FROM under the name TO (repeat for several)')
    parser.add_argument('-d', '--delay', type=float, default=0.0,
                        help='seconds to wait after creating the publishers (default 0)')
    parser.add_argument('--wait-for-subscribers', type=float, default=0.0, metavar='SECONDS',
                        help='wait up to SECONDS until every topic has a subscriber')
    return parser


class Player:
    """Publish a bag's raw (CDR) messages on their topics, paced by their bag timestamps."""

    def __init__(self, node: Any, reader: Any, topics: list[str] | None,
                 remaps: dict[str, str], clock_hz: float | None, log: Any) -> None:
        self.node = node
        self.reader = reader
        self.log = log
        self.tracks: dict[int, Track] = {}
        self.clock_pub = None
        self.clock_hz = clock_hz
        by_topic: dict[str, list[Any]] = {}
        for connection in reader.connections:
            by_topic.setdefault(connection.topic, []).append(connection)
        if topics is not None:
            missing = [t for t in topics if t not in by_topic]
            if missing:
                raise BagError(f'topics not in the bag: {" ".join(missing)}')
        for topic, connections in sorted(by_topic.items()):
            if topics is not None and topic not in topics:
                continue
            if clock_hz is not None and topic == CLOCK_TOPIC:
                log(f'not replaying the recorded {CLOCK_TOPIC}: --clock publishes it')
                continue
            msgtype = connections[0].msgtype
            try:
                cls = message_class(msgtype)
            except BagError as exc:
                log(f'skipping {topic}: {exc}')
                continue
            offers = [q for c in connections if c.msgtype == msgtype
                      for q in getattr(c.ext, 'offered_qos_profiles', [])]
            name = remaps.get(topic, topic)
            publisher = node.create_publisher(cls, name, publisher_qos(offers))
            track = Track(name, msgtype, publisher)
            for connection in connections:
                if connection.msgtype == msgtype:
                    self.tracks[connection.id] = track
                else:
                    log(f'skipping the {connection.msgtype} messages on {topic}')
        if not self.tracks:
            raise BagError('nothing to replay: no selected topic with an installed message type')
        if clock_hz is not None:
            from rosgraph_msgs.msg import Clock

            self.clock_pub = node.create_publisher(Clock, CLOCK_TOPIC, 10)

    def unique_tracks(self) -> list[Track]:
        """Return each replayed topic once."""
        return list({id(t): t for t in self.tracks.values()}.values())

    def wait_for_subscribers(self, timeout: float, stopped: Any) -> bool:
        """Wait until every publisher is matched, at most `timeout` s; True if all are."""
        deadline = time.monotonic() + timeout
        while not stopped():
            if all(t.publisher.get_subscription_count() > 0 for t in self.unique_tracks()):
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.02)
        return False

    def _publish_clock(self, stamp_ns: int) -> None:
        from rosgraph_msgs.msg import Clock

        msg = Clock()
        msg.clock.sec, msg.clock.nanosec = divmod(int(stamp_ns), 1_000_000_000)
        self.clock_pub.publish(msg)

    def play_once(self, rate: float, stopped: Any) -> bool:
        """Play the bag through once; return False if stopped before the end."""
        connections = [c for c in self.reader.connections if c.id in self.tracks]
        start_ns = None
        wall0 = 0.0
        next_clock = None
        clock_step = None if self.clock_hz is None else int(rate * 1e9 / self.clock_hz)
        for connection, stamp, data in self.reader.messages(connections=connections):
            if start_ns is None:
                start_ns = stamp
                next_clock = stamp
                wall0 = time.perf_counter()
            # Clock ticks due before this message, then the message, each at its wall time.
            while next_clock is not None and clock_step and next_clock <= stamp:
                if not self._sleep_until(wall0 + (next_clock - start_ns) * 1e-9 / rate, stopped):
                    return False
                self._publish_clock(next_clock)
                next_clock += clock_step
            if not self._sleep_until(wall0 + (stamp - start_ns) * 1e-9 / rate, stopped):
                return False
            track = self.tracks[connection.id]
            track.publisher.publish(data if isinstance(data, bytes) else bytes(data))
            track.count += 1
        return not stopped()

    @staticmethod
    def _sleep_until(target: float, stopped: Any) -> bool:
        while True:
            if stopped():
                return False
            remaining = target - time.perf_counter()
            if remaining <= 0.0:
                return True
            time.sleep(min(remaining, 0.1))


def main(args: list[str] | None = None) -> int:
    """Replay a bag; with --loop until SIGINT/SIGTERM."""
    import rclpy
    from rclpy.duration import Duration
    from rclpy.node import Node
    from rclpy.qos import ReliabilityPolicy
    from rclpy.signals import SignalHandlerOptions

    argv = sys.argv[1:] if args is None else list(args)
    own, ros_args = split_ros_args(argv)
    ns = build_parser().parse_args(own)

    def log(text: str) -> None:
        print(f'ssarm_replay: {text}', file=sys.stderr, flush=True)

    if not ns.rate > 0.0:
        log('--rate must be positive')
        return 2
    if ns.clock is not None and not ns.clock > 0.0:
        log('--clock frequency must be positive')
        return 2
    try:
        remaps = parse_remaps(ns.remap)
    except ValueError as exc:
        log(str(exc))
        return 2
    try:
        reader = open_reader(ns.bag)
    except BagError as exc:
        log(str(exc))
        return 1

    stop = False

    def request_stop(signum: int, frame: Any) -> None:
        nonlocal stop
        stop = True

    def stopped() -> bool:
        return stop

    previous = {s: signal.signal(s, request_stop) for s in (signal.SIGINT, signal.SIGTERM)}
    context = rclpy.context.Context()
    node = None
    code = 0
    try:
        rclpy.init(args=['ssarm_replay', *ros_args], context=context,
                   signal_handler_options=SignalHandlerOptions.NO)
        node = Node('ssarm_replay', context=context)
        player = Player(node, reader, ns.topics, remaps, ns.clock, log)
        if ns.wait_for_subscribers > 0.0 and not player.wait_for_subscribers(
                ns.wait_for_subscribers, stopped):
            idle = [t.topic for t in player.unique_tracks()
                    if t.publisher.get_subscription_count() == 0]
            if idle:
                log(f'no subscriber after {ns.wait_for_subscribers:g} s on: {" ".join(idle)}')
        if ns.delay > 0.0:
            Player._sleep_until(time.perf_counter() + ns.delay, stopped)
        log(f'playing {ns.bag} ({reader.message_count} messages, '
            f'{reader.duration * 1e-9:.3f} s) at rate {ns.rate:g}')
        while player.play_once(ns.rate, stopped) and ns.loop:
            pass
        # Let reliable subscribers acknowledge the last messages before the publishers go.
        for track in player.unique_tracks():
            if track.publisher.qos_profile.reliability == ReliabilityPolicy.RELIABLE:
                track.publisher.wait_for_all_acked(Duration(seconds=2.0))
        counts = ', '.join(f'{t.topic}: {t.count}' for t in player.unique_tracks())
        log(f'published {counts}')
    except BagError as exc:
        log(str(exc))
        code = 1
    except Exception as exc:
        log(f'cannot replay {ns.bag}: {one_line(exc)}')
        code = 1
    finally:
        reader.close()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return code


if __name__ == '__main__':
    sys.exit(main())
