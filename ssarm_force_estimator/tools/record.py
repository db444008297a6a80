"""ssarm_record: record ROS 2 topics into a standard rosbag2 (mcap or sqlite3) with rosbags."""

from __future__ import annotations

import argparse
from pathlib import Path
import signal
import sys
import time
from typing import Any

from rclpy.node import Node

from ssarm_force_estimator.tools.bag_io import (
    DEFAULT_STORAGE,
    STORAGES,
    BagError,
    message_class,
    one_line,
    prepare_output,
    qos_from_rclpy,
    split_ros_args,
    subscription_qos,
    typestore,
)

# After a stop signal the recorder takes what is still owed to it until nothing came for
# DRAIN_IDLE s: a sample lost on the way holds back every later one of its topic (reliable,
# in order) until the writer's next heartbeat repairs it, every 3 s in Fast DDS.
DRAIN_IDLE = 3.5
DRAIN_MAX = 20.0   # s the drain may take at most
DEFAULT_TOPICS = ('/joint_states', '/ft_sensor/wrench', '/estimated_wrench', '/joint_commands')


class Recorder(Node):
    """Raw-subscribe to topics as their publishers appear and write every message to a bag.

    The graph is polled every `poll_interval` seconds, so topics that appear after the start are
    picked up. Each topic is subscribed with a QoS compatible with all its publishers' offers,
    and those offers go into the bag's metadata (offered_qos_profiles), as `ros2 bag` does.

    `types` (topic -> type name) are subscribed at once, in their order, before any publisher
    exists (reliable, volatile: they match reliable publishers), so nothing published after
    the recorder is up is lost; their bag connection is added at the first message, with the
    offers known then.
    """

    def __init__(self, writer: Any, topics: list[str] | None, *, poll_interval: float = 0.5,
                 use_sim_time: bool = False, log: Any = None, context: Any = None,
                 types: dict[str, str] | None = None) -> None:
        from rclpy.parameter import Parameter

        super().__init__('ssarm_record', context=context, parameter_overrides=(
            [Parameter('use_sim_time', value=True)] if use_sim_time else []))
        self.writer = writer
        self.topics = topics  # None: every topic
        self.use_sim_time_stamps = use_sim_time
        self.counts: dict[str, int] = {}
        self._recorded: dict[str, Any] = {}
        self._skipped: set[str] = set()
        self._warned: set[str] = set()
        self._log = log or (lambda text: print(f'ssarm_record: {text}', file=sys.stderr,
                                               flush=True))
        for topic, msgtype in (types or {}).items():
            self._subscribe(topic, [msgtype], None)
        self.poll_graph()
        self.create_timer(poll_interval, self.poll_graph)

    def poll_graph(self) -> None:
        """Subscribe to every wanted topic that has a publisher and no subscription yet."""
        wanted = None if self.topics is None else set(self.topics)
        for topic, types in self.get_topic_names_and_types():
            if topic in self._skipped:
                continue
            if topic in self._recorded:
                self._check_late_publishers(topic)
                continue
            if wanted is not None and topic not in wanted:
                continue
            if topic == self.resolve_topic_name('/rosout') and wanted is None:
                continue
            offers = self.get_publishers_info_by_topic(topic)
            if not offers:
                continue
            self._subscribe(topic, types, offers)

    def _check_late_publishers(self, topic: str) -> None:
        """Warn once if a best-effort publisher joined a topic recorded as reliable."""
        from rclpy.qos import ReliabilityPolicy

        subscription = self._recorded[topic]
        if (topic in self._warned
                or subscription.qos_profile.reliability != ReliabilityPolicy.RELIABLE):
            return
        offers = self.get_publishers_info_by_topic(topic)
        if any(o.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT for o in offers):
            self._warned.add(topic)
            self._log(f'a best-effort publisher joined {topic}, which is recorded as reliable: '
                      f'its messages are not received (start the recorder after it, or make '
                      f'it reliable)')

    def _add_connection(self, topic: str, msgtype: str, offers: list[Any]) -> Any:
        return self.writer.add_connection(
            topic, msgtype, typestore=typestore(),
            offered_qos_profiles=[qos_from_rclpy(o.qos_profile) for o in offers
                                  if o.topic_type == msgtype])

    def _subscribe(self, topic: str, types: list[str], offers: list[Any] | None) -> None:
        """Subscribe to `topic`; offers None: before any publisher, the connection comes later."""
        msgtype = types[0]
        if len(types) > 1:
            self._log(f'{topic} has several types {types}; recording {msgtype}')
        try:
            cls = message_class(msgtype)
            # Register the type first: unknown types fail here, before anything is written.
            if offers is None:
                if msgtype not in typestore().fielddefs:
                    raise BagError(f'message type {msgtype} is not in the bag typestore')
                connection = None
            else:
                connection = self._add_connection(topic, msgtype, offers)
        except Exception as exc:  # unknown types raise rosbags' own errors
            self._skipped.add(topic)
            self._log(f'not recording {topic} [{msgtype}]: {one_line(exc)}')
            return
        write = self.writer.write
        counts = self.counts
        counts[topic] = 0
        clock = self.get_clock()

        def connect() -> Any:
            return self._add_connection(topic, msgtype, self.get_publishers_info_by_topic(topic))

        if self.use_sim_time_stamps:
            def callback(data: bytes) -> None:
                nonlocal connection
                if connection is None:
                    connection = connect()
                write(connection, clock.now().nanoseconds, data)
                counts[topic] += 1
        else:
            def callback(data: bytes, info: dict) -> None:  # type: ignore[misc]
                nonlocal connection
                if connection is None:
                    connection = connect()
                write(connection, info['received_timestamp'] or time.time_ns(), data)
                counts[topic] += 1

        qos = subscription_qos([o.qos_profile for o in offers or []])
        self._recorded[topic] = self.create_subscription(cls, topic, callback, qos, raw=True)
        self._log(f'subscribed to {topic} [{msgtype}] ({qos.reliability.name.lower()}, '
                  f'{qos.durability.name.lower()})')


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of ssarm_record (ros2 bag record's option names)."""
    parser = argparse.ArgumentParser(
        prog='ssarm_record', description=__doc__,
        epilog='Stop with Ctrl-C or SIGTERM: the bag is closed with valid metadata. '
               'Arguments after --ros-args go to ROS (e.g. -p use_sim_time:=true).')
    parser.add_argument('topics', nargs='*', metavar='TOPIC',
                        help=f'topics to record (default: {" ".join(DEFAULT_TOPICS)})')
    parser.add_argument('-o', '--output', type=Path, required=True, help='bag folder to create')
    parser.add_argument('-a', '--all', action='store_true', help='record every topic')
    parser.add_argument('-s', '--storage', choices=sorted(STORAGES), default=DEFAULT_STORAGE)
    parser.add_argument('--compression-mode', choices=('none', 'file', 'message'),
                        default='none', help='zstd-compress each message or the whole file')
    parser.add_argument('--compression-format', choices=('zstd',), default='zstd')
    parser.add_argument('--storage-preset-profile', choices=('none', 'zstd'), default='none',
                        help='mcap only: zstd-compressed chunks (readable by any mcap reader)')
    parser.add_argument('-f', '--force', action='store_true',
                        help='overwrite an existing bag at --output')
    parser.add_argument('--poll-interval', type=float, default=0.5,
                        help='seconds between graph polls for new topics (default 0.5)')
    parser.add_argument('--use-sim-time', action='store_true',
                        help='stamp messages with /clock time instead of the receive time')
    parser.add_argument('--drain', type=float, default=DRAIN_IDLE, metavar='S',
                        help='after Ctrl-C/SIGTERM, keep taking messages until none came for S '
                             f'seconds (default {DRAIN_IDLE}: a lost sample is repaired at the '
                             f'writer\'s next heartbeat; at most {DRAIN_MAX:g} s)')
    parser.add_argument('--type', action='append', default=[], metavar='TOPIC=TYPE',
                        dest='types',
                        help='subscribe to TOPIC as TYPE (e.g. sensor_msgs/msg/JointState) at '
                             'once, before it has a publisher (reliable), so nothing published '
                             'after the recorder is up is missed; repeatable, subscribed in '
                             'this order')
    return parser


def parse_types(specs: list[str]) -> dict[str, str]:
    """Return {topic: type} from TOPIC=TYPE strings (BagError naming a malformed one)."""
    types: dict[str, str] = {}
    for spec in specs:
        topic, _, msgtype = spec.partition('=')
        if not topic.startswith('/') or msgtype.count('/') != 2:
            raise BagError(f'--type {spec!r}: expected /TOPIC=package/msg/Type')
        types[topic] = msgtype
    return types


def open_writer(ns: argparse.Namespace) -> Any:
    """Create and open the rosbags Writer described by the parsed options."""
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, Writer

    prepare_output(ns.output, ns.force)
    writer = Writer(ns.output, version=9, storage_plugin=STORAGES[ns.storage])
    if ns.storage_preset_profile == 'zstd':
        if ns.storage != 'mcap':
            raise BagError('--storage-preset-profile zstd needs --storage mcap')
        if ns.compression_mode != 'none':
            raise BagError('use either --storage-preset-profile or --compression-mode')
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    elif ns.compression_mode != 'none':
        writer.set_compression(CompressionMode[ns.compression_mode.upper()],
                               CompressionFormat.ZSTD)
    writer.open()
    return writer


def main(args: list[str] | None = None) -> int:
    """Record until SIGINT/SIGTERM, then close the bag and print the message counts."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    argv = sys.argv[1:] if args is None else list(args)
    own, ros_args = split_ros_args(argv)
    ns = build_parser().parse_args(own)
    if ns.poll_interval <= 0.0:
        print('ssarm_record: --poll-interval must be positive', file=sys.stderr)
        return 2
    if not 0.0 <= ns.drain <= DRAIN_MAX:
        print(f'ssarm_record: --drain must be within [0, {DRAIN_MAX:g}] s', file=sys.stderr)
        return 2
    try:
        types = parse_types(ns.types)
    except BagError as exc:
        print(f'ssarm_record: {exc}', file=sys.stderr)
        return 2
    topics = None if ns.all else (ns.topics or ([] if types else list(DEFAULT_TOPICS)))
    if topics is not None:
        topics += [topic for topic in types if topic not in topics]
    try:
        writer = open_writer(ns)
    except BagError as exc:
        print(f'ssarm_record: {exc}', file=sys.stderr)
        return 1
    except Exception as exc:
        print(f'ssarm_record: cannot create {ns.output}: {one_line(exc)}', file=sys.stderr)
        return 1

    stop = False

    def request_stop(signum: int, frame: Any) -> None:
        nonlocal stop
        stop = True

    previous = {s: signal.signal(s, request_stop) for s in (signal.SIGINT, signal.SIGTERM)}
    context = rclpy.context.Context()
    recorder = None
    try:
        rclpy.init(args=['ssarm_record', *ros_args], context=context,
                   signal_handler_options=SignalHandlerOptions.NO)
        recorder = Recorder(writer, topics, poll_interval=ns.poll_interval,
                            use_sim_time=ns.use_sim_time, context=context, types=types)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(recorder)
        print(f'ssarm_record: recording to {ns.output} ({ns.storage}); '
              f'topics: {"all" if topics is None else " ".join(topics)}',
              file=sys.stderr, flush=True)
        while not stop and context.ok():
            executor.spin_once(timeout_sec=0.1)
        # Take what is queued or still arriving before closing (a busy recorder lags behind
        # its publishers): until nothing came for --drain seconds, at most DRAIN_MAX.
        drained = sum(recorder.counts.values())
        stopped = time.monotonic()
        idle_since = stopped
        while context.ok() and time.monotonic() - stopped < DRAIN_MAX \
                and time.monotonic() - idle_since < ns.drain:
            before = sum(recorder.counts.values())
            executor.spin_once(timeout_sec=0.01)
            if sum(recorder.counts.values()) != before:
                idle_since = time.monotonic()
        drained = sum(recorder.counts.values()) - drained
        if drained:
            print(f'ssarm_record: {drained} messages taken after the stop signal (the last '
                  f'{idle_since - stopped:.3f} s after it)', file=sys.stderr, flush=True)
    finally:
        writer.close()
        counts = dict(recorder.counts) if recorder is not None else {}
        if recorder is not None:
            recorder.destroy_node()
        rclpy.try_shutdown(context=context)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    total = sum(counts.values())
    detail = ', '.join(f'{t}: {c}' for t, c in counts.items()) or 'no topic seen'
    print(f'ssarm_record: wrote {total} messages to {ns.output} ({detail})', file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
