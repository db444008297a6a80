"""Shared rosbag2 helpers of the bag tools: typestore, storage plugins, QoS and type lookup."""

from __future__ import annotations

from functools import cache
import importlib
from pathlib import Path
import shutil
from typing import TYPE_CHECKING, Any

from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import StoragePlugin

if TYPE_CHECKING:
    from rclpy.qos import QoSProfile
    from rosbags.highlevel import AnyReader
    from rosbags.typesys.store import Typestore

STORAGES = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}
DEFAULT_STORAGE = 'mcap'
# Files a rosbag2 folder may hold: what --force is allowed to delete.
BAG_FILE_SUFFIXES = ('.mcap', '.db3', '.db3-shm', '.db3-wal', '.zstd', '.yaml', '.tmp')
INFINITE_NS = 2**63 - 1
# Depth of the recorder's subscriptions and the player's publishers: a few seconds at 1 kHz.
QUEUE_DEPTH = 5000


class BagError(Exception):
    """A bag cannot be opened, read or written; the message says why in one line."""


@cache
def typestore() -> Typestore:
    """Return the ROS 2 Jazzy typestore (message definitions and hashes for the bag's schema)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def message_class(msgtype: str) -> Any:
    """Return the rclpy message class of a type name such as 'sensor_msgs/msg/JointState'."""
    parts = msgtype.split('/')
    if len(parts) != 3:
        raise BagError(f'malformed message type name {msgtype!r}')
    package, kind, name = parts
    try:
        module = importlib.import_module(f'{package}.{kind}')
        return getattr(module, name)
    except (ImportError, AttributeError):
        raise BagError(f'message type {msgtype} is not installed in this Python') from None


def _time_from_duration(nanoseconds: int) -> QosTime:
    nanoseconds = min(int(nanoseconds), INFINITE_NS)
    return QosTime(nanoseconds // 1_000_000_000, nanoseconds % 1_000_000_000)


def qos_from_rclpy(profile: QoSProfile) -> Qos:
    """Convert an rclpy QoS profile (e.g. a publisher's offer) into the rosbags metadata form."""
    return Qos(
        history=QosHistory(int(profile.history)),
        depth=int(profile.depth),
        reliability=QosReliability(int(profile.reliability)),
        durability=QosDurability(int(profile.durability)),
        deadline=_time_from_duration(profile.deadline.nanoseconds),
        lifespan=_time_from_duration(profile.lifespan.nanoseconds),
        liveliness=QosLiveliness(int(profile.liveliness)),
        liveliness_lease_duration=_time_from_duration(
            profile.liveliness_lease_duration.nanoseconds),
        avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions),
    )


def adapted_qos(reliable: list[bool], transient_local: list[bool],
                depth: int = QUEUE_DEPTH) -> QoSProfile:
    """Return a KEEP_LAST profile compatible with every offer, as `ros2 bag` adapts its QoS.

    Reliable only if every offer is reliable (a reliable reader does not match a best-effort
    writer), transient-local only if every offer is; no offers at all gives reliable, volatile.
    """
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=(ReliabilityPolicy.RELIABLE if all(reliable)
                     else ReliabilityPolicy.BEST_EFFORT),
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if transient_local and all(transient_local)
                    else DurabilityPolicy.VOLATILE),
    )


def subscription_qos(offers: list[QoSProfile]) -> QoSProfile:
    """Return the recorder's QoS for a topic with these publisher offers."""
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    return adapted_qos([o.reliability == ReliabilityPolicy.RELIABLE for o in offers],
                       [o.durability == DurabilityPolicy.TRANSIENT_LOCAL for o in offers])


def publisher_qos(offers: list[Qos]) -> QoSProfile:
    """Return the player's QoS for a topic recorded with these offered profiles."""
    return adapted_qos([o.reliability != QosReliability.BEST_EFFORT for o in offers],
                       [o.durability == QosDurability.TRANSIENT_LOCAL for o in offers])


def is_bag_folder(path: Path) -> bool:
    """Tell whether a folder holds only rosbag2 files (so that --force may delete it)."""
    return path.is_dir() and all(child.is_file() and child.name.endswith(BAG_FILE_SUFFIXES)
                                 for child in path.iterdir())


def prepare_output(path: Path, force: bool) -> None:
    """Make room for a bag at `path`: refuse an existing one unless `force`, never a non-bag."""
    if not path.exists() and not path.is_symlink():
        return
    if not force:
        raise BagError(f'{path} exists; pass --force to overwrite it')
    if not is_bag_folder(path):
        raise BagError(f'{path} exists and is not a bag folder; refusing to delete it')
    shutil.rmtree(path)


def open_reader(path: Path) -> AnyReader:
    """Open a rosbag2 (mcap or sqlite3, any version) for reading; BagError if it cannot be read."""
    from rosbags.highlevel import AnyReader

    if not path.exists():
        raise BagError(f'bag {path} does not exist')
    try:
        reader = AnyReader([path], default_typestore=typestore())
        reader.open()
    except Exception as exc:
        raise BagError(f'cannot read bag {path}: {one_line(exc)}') from None
    return reader


def one_line(exc: BaseException) -> str:
    """Return an exception's message on one line (its type name if it has none)."""
    text = ' '.join(str(exc).split())
    return text or type(exc).__name__


def split_ros_args(argv: list[str]) -> tuple[list[str], list[str]]:
    """Split a command line into the tool's own arguments and the `--ros-args ... [--]` parts.

    rclpy's remove_ros_args would also swallow bare FROM:=TO words (legacy remaps), which are
    the tools' own --remap values, so the split is done here.
    """
    own: list[str] = []
    ros: list[str] = []
    inside = False
    for arg in argv:
        if arg == '--ros-args':
            inside = True
            ros.append(arg)
        elif inside and arg == '--':
            inside = False
        elif inside:
            ros.append(arg)
        else:
            own.append(arg)
    return own, ros
