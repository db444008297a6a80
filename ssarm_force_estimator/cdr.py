"""CDR (the ROS 2 wire format) of JointState and WrenchStamped: fast decoding and encoding.

A bag holds up to millions of these messages, and a 1 kHz node handles one per millisecond;
per-message (de)serialisation through message objects (10-20 us each) would dominate both.
Messages from one publisher share one byte layout (same joint names, same frame), so a layout
is parsed once: a bag's messages with that layout are decoded in one vectorised numpy pass
(only the others one by one), and a node decodes each sample with a few slices. Encoding fills
a template. Little-endian CDR (what every ROS 2 middleware sends on x86 and ARM) is supported;
anything else raises MessageError. Pure Python and numpy: no ROS import.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
import struct

import numpy as np

_U32 = struct.Struct('<I')
_F8 = np.dtype('<f8')   # a dtype object: np.frombuffer parses a dtype string on every call


class MessageError(ValueError):
    """A message that is not the expected CDR (truncated, malformed, big-endian, inconsistent)."""


def _align(offset: int, size: int) -> int:
    """Align a buffer offset for a CDR primitive of `size` bytes (4-byte header excluded)."""
    body = offset - 4
    return 4 + (body + size - 1) // size * size


class _Cursor:
    """Little-endian CDR reader over one message, for the layout parse and the slow path."""

    def __init__(self, raw: bytes) -> None:
        if len(raw) < 12:
            raise MessageError(f'message of {len(raw)} bytes is too short')
        if raw[1] != 1:
            raise MessageError('only little-endian CDR messages are supported')
        self.raw = raw
        self.pos = 4

    def u32(self) -> int:
        self.pos = _align(self.pos, 4)
        if self.pos + 4 > len(self.raw):
            raise MessageError('truncated message')
        (value,) = _U32.unpack_from(self.raw, self.pos)
        self.pos += 4
        return value

    def string(self) -> str:
        size = self.u32()
        end = self.pos + size
        if size == 0 or end > len(self.raw):
            raise MessageError('malformed string in message')
        text = self.raw[self.pos:end - 1].decode('utf-8', errors='replace')
        self.pos = end
        return text

    def doubles(self, count: int | None = None) -> tuple[int, int]:
        """Skip a float64 sequence (or array of `count`); return its data offset and length."""
        if count is None:
            count = self.u32()
        if count:
            self.pos = _align(self.pos, 8)
        start = self.pos
        self.pos += 8 * count
        if self.pos > len(self.raw):
            raise MessageError('truncated message')
        return start, count


@dataclass(frozen=True)
class JointStateLayout:
    """Where one JointState's fields sit in its CDR bytes."""

    size: int
    names: tuple[str, ...]
    fixed_end: int  # bytes 12..fixed_end (frame, names, position count) identify the layout
    position: tuple[int, int]
    velocity: tuple[int, int]
    effort: tuple[int, int]
    counts: tuple[int, int]  # offsets of the velocity and effort counts


def joint_state_layout(raw: bytes) -> JointStateLayout:
    """Parse one JointState message's layout."""
    cur = _Cursor(raw)
    cur.pos = 12
    cur.string()  # frame_id
    names = tuple(cur.string() for _ in range(cur.u32()))
    cur.pos = _align(cur.pos, 4)
    fixed_end = cur.pos + 4
    position = cur.doubles()
    velocity_count = _align(cur.pos, 4)
    velocity = cur.doubles()
    effort_count = _align(cur.pos, 4)
    effort = cur.doubles()
    return JointStateLayout(len(raw), names, fixed_end, position, velocity, effort,
                            (velocity_count, effort_count))


def _block(raws: list[bytes], rows: np.ndarray, size: int) -> np.ndarray:
    """Stack the messages `rows` (all `size` bytes long) into a (len(rows), size) array."""
    joined = b''.join(raws) if rows.size == len(raws) else b''.join([raws[i] for i in rows])
    return np.frombuffer(joined, dtype=np.uint8).reshape(rows.size, size)


def _same_prefix(raws: list[bytes], size: int, end: int) -> np.ndarray:
    """Mark the messages of `size` bytes whose bytes 12..end equal the first message's."""
    lengths = np.fromiter(map(len, raws), dtype=np.int64, count=len(raws))
    same = lengths == size
    rows = np.flatnonzero(same)
    if rows.size:
        block = _block(raws, rows, size)
        same[rows] = (block[:, 12:end] == block[0, 12:end]).all(axis=1)
    return same


@dataclass
class JointStates:
    """JointState samples as arrays: header stamps (N,) in ns, names, (N, n) fields or (N, 0)."""

    stamps: np.ndarray
    names: tuple[str, ...]
    position: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray


def _stamps(block: np.ndarray) -> np.ndarray:
    sec = block[:, 4:8].copy().view('<i4')[:, 0].astype(np.int64)
    nsec = block[:, 8:12].copy().view('<u4')[:, 0].astype(np.int64)
    return sec * 1_000_000_000 + nsec


def _stamp(raw: bytes) -> int:
    sec, nsec = struct.unpack_from('<iI', raw, 4)
    return sec * 1_000_000_000 + nsec


def _doubles(block: np.ndarray, span: tuple[int, int]) -> np.ndarray:
    start, count = span
    return np.ascontiguousarray(block[:, start:start + 8 * count]).view('<f8')


def decode_joint_states(raws: list[bytes], joint_names: tuple[str, ...]) -> JointStates:
    """Decode JointState messages into arrays ordered as `joint_names` (MessageError if missing).

    Messages may carry more joints than `joint_names` (e.g. a gripper) and in any order.
    """
    if not raws:
        raise MessageError('no JointState messages')
    first = joint_state_layout(raws[0])
    fast = _same_prefix(raws, first.size, first.fixed_end)
    count = len(raws)
    n = len(joint_names)
    stamps = np.empty(count, dtype=np.int64)
    fields = {name: np.full((count, n), np.nan) for name in ('position', 'velocity', 'effort')}
    present = {'position': True, 'velocity': True, 'effort': True}

    def columns(names: tuple[str, ...]) -> list[int]:
        index = {name: i for i, name in enumerate(names)}
        missing = [name for name in joint_names if name not in index]
        if missing:
            raise MessageError(f'the JointState messages lack joint(s) {", ".join(missing)} of '
                               f'the URDF chain (message joints: {", ".join(names) or "none"})')
        return [index[name] for name in joint_names]

    rows = np.flatnonzero(fast)
    if rows.size:
        block = _block(raws, rows, first.size)
        # Same prefix and size: the sequence lengths must match too for one layout.
        counts = block[:, list(first.counts[0] + np.arange(4)) + list(first.counts[1]
                                                                       + np.arange(4))]
        same = (counts == counts[0]).all(axis=1)
        fast[rows[~same]] = False
        rows, block = rows[same], block[same]
        stamps[rows] = _stamps(block)
        cols = columns(first.names)
        for name, span in (('position', first.position), ('velocity', first.velocity),
                           ('effort', first.effort)):
            if span[1] == 0:
                present[name] = False
                continue
            if span[1] != len(first.names):
                raise MessageError(f'JointState {name} has {span[1]} values for '
                               f'{len(first.names)} joint names')
            fields[name][rows] = _doubles(block, span)[:, cols]
    for i in np.flatnonzero(~fast):
        layout = joint_state_layout(raws[i])
        raw = raws[i]
        stamps[i] = _stamp(raw)
        cols = columns(layout.names)
        for name in ('position', 'velocity', 'effort'):
            start, size = getattr(layout, name)
            if size == 0:
                present[name] = False
                continue
            if size != len(layout.names):
                raise MessageError(f'JointState {name} has {size} values for '
                               f'{len(layout.names)} joint names')
            values = np.frombuffer(raw, dtype='<f8', count=size, offset=start)
            fields[name][i] = values[cols]
    empty = np.empty((count, 0))
    return JointStates(
        stamps=stamps, names=tuple(joint_names),
        position=fields['position'] if present['position'] else empty,
        velocity=fields['velocity'] if present['velocity'] else empty,
        effort=fields['effort'] if present['effort'] else empty)


@dataclass
class Wrenches:
    """WrenchStamped samples: header stamps (N,) ns, wrenches (N, 6) [force; torque], frames."""

    stamps: np.ndarray
    wrench: np.ndarray
    frames: set[str]


def _wrench_layout(raw: bytes) -> tuple[str, int]:
    cur = _Cursor(raw)
    cur.pos = 12
    frame = cur.string()
    start, _ = cur.doubles(6)
    if cur.pos > len(raw):
        raise MessageError('truncated WrenchStamped message')
    return frame, start


def decode_wrenches(raws: list[bytes]) -> Wrenches:
    """Decode WrenchStamped messages into arrays."""
    if not raws:
        raise MessageError('no WrenchStamped messages')
    frame, start = _wrench_layout(raws[0])
    size = len(raws[0])
    fast = _same_prefix(raws, size, start)
    count = len(raws)
    stamps = np.empty(count, dtype=np.int64)
    wrench = np.empty((count, 6))
    frames = {frame}
    rows = np.flatnonzero(fast)
    block = _block(raws, rows, size)
    stamps[rows] = _stamps(block)
    wrench[rows] = _doubles(block, (start, 6))
    for i in np.flatnonzero(~fast):
        raw = raws[i]
        frame_i, start_i = _wrench_layout(raw)
        frames.add(frame_i)
        stamps[i] = _stamp(raw)
        wrench[i] = np.frombuffer(raw, dtype='<f8', count=6, offset=start_i)
    return Wrenches(stamps, wrench, frames)


def wrench_template(frame_id: str) -> tuple[bytes, int]:
    """Return a WrenchStamped message of zeros with `frame_id`, and the offset of its wrench."""
    frame = frame_id.encode('utf-8') + b'\x00'
    raw = bytearray(b'\x00\x01\x00\x00')                  # CDR little-endian header
    raw += struct.pack('<iII', 0, 0, len(frame)) + frame
    raw += b'\x00' * (_align(len(raw), 8) - len(raw))       # doubles are 8-byte aligned
    start = len(raw)
    raw += b'\x00' * 48
    return bytes(raw), start


def encode_wrenches(stamps_ns: np.ndarray, wrench: np.ndarray, frame_id: str) -> list[bytes]:
    """Serialise WrenchStamped messages (CDR, little-endian) in one vectorised pass."""
    template, start = wrench_template(frame_id)
    count = len(stamps_ns)
    block = np.tile(np.frombuffer(template, dtype=np.uint8), (count, 1))
    sec, nsec = np.divmod(np.asarray(stamps_ns, dtype=np.int64), 1_000_000_000)
    block[:, 4:8] = sec.astype('<i4').view(np.uint8).reshape(count, 4)
    block[:, 8:12] = nsec.astype('<u4').view(np.uint8).reshape(count, 4)
    block[:, start:start + 48] = np.ascontiguousarray(wrench, dtype='<f8').view(
        np.uint8).reshape(count, 48)
    return [row.tobytes() for row in block]


class WrenchEncoder:
    """Serialise one WrenchStamped at a time (a node's output) from a template of its frame."""

    _HEAD = struct.Struct('<iI')
    _BODY = struct.Struct('<6d')

    def __init__(self, frame_id: str) -> None:
        self.frame_id = frame_id
        template, self._start = wrench_template(frame_id)
        self._buffer = bytearray(template)

    def encode(self, sec: int, nanosec: int, wrench: Sequence[float] | np.ndarray) -> bytes:
        """Return the message bytes for stamp (sec, nanosec) and wrench [force; torque].

        A list of floats (`ndarray.tolist()`) packs faster than the array itself.
        """
        self._HEAD.pack_into(self._buffer, 4, sec, nanosec)
        self._BODY.pack_into(self._buffer, self._start, *wrench)
        return bytes(self._buffer)


def _put_string(raw: bytearray, text: str) -> None:
    data = text.encode('utf-8') + b'\x00'
    raw += b'\x00' * (_align(len(raw), 4) - len(raw))
    raw += struct.pack('<I', len(data)) + data


def _put_doubles(raw: bytearray, count: int) -> int:
    """Append a float64 sequence of `count` zeros; return the offset of its data."""
    raw += b'\x00' * (_align(len(raw), 4) - len(raw))
    raw += struct.pack('<I', count)
    if count:
        raw += b'\x00' * (_align(len(raw), 8) - len(raw))
    start = len(raw)
    raw += b'\x00' * (8 * count)
    return start


class JointStateEncoder:
    """Serialise JointStates of fixed joint names (a simulator's output) from a template."""

    _HEAD = struct.Struct('<iI')

    def __init__(self, names: tuple[str, ...], frame_id: str = '', fields: int = 3) -> None:
        """`fields`: 3 for position, velocity and effort; 1 for positions only (a command)."""
        raw = bytearray(b'\x00\x01\x00\x00') + struct.pack('<iI', 0, 0)
        _put_string(raw, frame_id)
        raw += b'\x00' * (_align(len(raw), 4) - len(raw))
        raw += struct.pack('<I', len(names))
        for name in names:
            _put_string(raw, name)
        n = len(names)
        self._starts = [_put_doubles(raw, n if k < fields else 0) for k in range(3)][:fields]
        self._buffer = raw
        self._values = struct.Struct(f'<{n}d')

    def encode(self, sec: int, nanosec: int, *values: np.ndarray) -> bytes:
        """Return the message bytes for one sample: `fields` arrays of one value per name."""
        buffer = self._buffer
        self._HEAD.pack_into(buffer, 4, sec, nanosec)
        for start, field in zip(self._starts, values, strict=True):
            self._values.pack_into(buffer, start, *field)
        return bytes(buffer)


class WrenchDecoder:
    """Decode one WrenchStamped at a time: (sec, nanosec, frame_id, wrench (6,))."""

    _STAMP = struct.Struct('<iI')

    def __init__(self) -> None:
        self._key = b''
        self._layout: tuple[str, int] = ('', 0)

    def decode(self, raw: bytes) -> tuple[int, int, str, np.ndarray]:
        """Decode one message (MessageError if it is not a little-endian WrenchStamped)."""
        if len(raw) < 16 or raw[1] != 1:
            raise MessageError('not a little-endian CDR message')
        frame_size = _U32.unpack_from(raw, 12)[0]
        key = raw[12:16 + frame_size]
        if key != self._key:
            self._layout = _wrench_layout(raw)
            self._key = key
        frame, start = self._layout
        if len(raw) < start + 48:
            raise MessageError('truncated WrenchStamped message')
        sec, nanosec = self._STAMP.unpack_from(raw, 4)
        return sec, nanosec, frame, np.frombuffer(raw, _F8, 6, start)


def decode_stamp(raw: bytes) -> tuple[int, int]:
    """Return (sec, nanosec) of a message that starts with a stamp (any Header'd one, Clock)."""
    if len(raw) < 12 or raw[1] != 1:
        raise MessageError('not a little-endian CDR message with a stamp')
    return _STAMP.unpack_from(raw, 4)


def encode_clock(sec: int, nanosec: int) -> bytes:
    """Return a rosgraph_msgs/Clock message's bytes."""
    return _CLOCK.pack(0x100, 0, sec, nanosec)


_CLOCK = struct.Struct('<HHiI')
_STAMP = struct.Struct('<iI')


class JointStateDecoder:
    """Decode one JointState at a time, reusing the layout of the previous message.

    `decode` returns (stamp sec, nanosec, names, position, velocity, effort); a field the
    message leaves empty comes back as an empty array, and one whose length differs from the
    names raises MessageError. A message of another layout (other names) is parsed afresh.
    """

    _STAMP = struct.Struct('<iI')

    def __init__(self) -> None:
        self._layout: JointStateLayout | None = None
        self._prefix = b''
        self._counts = (b'', b'')

    def decode(self, raw: bytes) -> tuple[int, int, tuple[str, ...], np.ndarray, np.ndarray,
                                          np.ndarray]:
        """Decode one message (bytes as a raw subscription or a bag gives them)."""
        layout = self._layout
        if layout is None or len(raw) != layout.size or not raw.startswith(self._prefix, 12) \
                or not raw.startswith(self._counts[0], layout.counts[0]) \
                or not raw.startswith(self._counts[1], layout.counts[1]):
            layout = self._parse(raw)
        sec, nanosec = self._STAMP.unpack_from(raw, 4)
        (p, n_p), (v, n_v), (e, n_e) = layout.position, layout.velocity, layout.effort
        return (sec, nanosec, layout.names, np.frombuffer(raw, _F8, n_p, p),
                np.frombuffer(raw, _F8, n_v, v), np.frombuffer(raw, _F8, n_e, e))

    def _parse(self, raw: bytes) -> JointStateLayout:
        """Parse and keep the layout of a message unlike the previous one."""
        if len(raw) < 12 or raw[1] != 1:
            raise MessageError('not a little-endian CDR message')
        layout = joint_state_layout(raw)
        names = len(layout.names)
        for field in ('position', 'velocity', 'effort'):
            size = getattr(layout, field)[1]
            if size not in (0, names):
                raise MessageError(f'JointState {field} has {size} values for {names} '
                                   f'joint names')
        self._layout = layout
        self._prefix = raw[12:layout.fixed_end]
        v, e = layout.counts   # the velocity and effort sequence lengths: part of the layout
        self._counts = (raw[v:v + 4], raw[e:e + 4])
        return layout
