"""Fields read straight from serialized bytes (ROS1 or CDR), without rosbags' deserializer.

PERF: the reader's two hot paths over raw messages: LaserScans of the standard layout for
``LogReader.events()`` and the leading std_msgs/Header for ``LogReader.scan_topics()``.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import Any

import numpy as np
from rosbags.interfaces import Nodetype
from rosbags.typesys.store import Typestore


def header_first(store: Typestore, msgtype: str) -> bool:
    fd = store.fielddefs.get(msgtype)
    if not fd or not fd[1]:
        return False
    name, (node, desc) = fd[1][0]
    return name == "header" and node == Nodetype.NAME and desc == "std_msgs/msg/Header"


def peek_header(raw: bytes | memoryview, encoding: str) -> tuple[int, str]:
    """(stamp_ns, frame_id) of a message starting with std_msgs/Header, without decoding it."""
    if encoding == "ros1":
        _seq, sec, nsec, n = struct.unpack_from("<IIII", raw, 0)
        fid = bytes(raw[16 : 16 + n])
    else:
        little = raw[1] == 1
        sec, nsec, n = struct.unpack_from("<iII" if little else ">iII", raw, 4)
        fid = bytes(raw[16 : 16 + max(n - 1, 0)])
    return sec * 1_000_000_000 + nsec, fid.decode("utf-8", "replace")


_U32 = struct.Struct("<I")
_ROS1_STAMP = struct.Struct("<III")
_SCAN_FLOATS = {"<": struct.Struct("<7fI"), ">": struct.Struct(">7fI")}  # 7 floats, ranges count
_CDR_STAMP = {"<": struct.Struct("<iII"), ">": struct.Struct(">iII")}
_CDR_U32 = {"<": struct.Struct("<I"), ">": struct.Struct(">I")}

# (stamp_ns, frame_id, angle_min, angle_increment, range_min, range_max, ranges, time_increment,
#  scan_time, angle_max)
ScanFields = tuple[int, str, float, float, float, float, Any, float, float, float]


#: The types whose standard field layout :func:`scan_parser` assumes
#: (checked with :func:`tagloc_cli.logs.fastmsg.standard_layout`).
SCAN_NAMES = ("sensor_msgs/msg/LaserScan", "std_msgs/msg/Header", "builtin_interfaces/msg/Time")


def _parse_scan_ros1(raw: bytes | memoryview) -> ScanFields | None:
    """LaserScan fields straight from ROS1 bytes (None: not the standard layout)."""
    try:
        sec, nsec, n = _ROS1_STAMP.unpack_from(raw, 4)
        p = 16 + n
        fid = bytes(raw[16:p]).decode()
        amin, amax, inc, ti, st, rmin, rmax, count = _SCAN_FLOATS["<"].unpack_from(raw, p)
        ranges = np.frombuffer(raw, "<f4", count, p + 32)
        p += 32 + 4 * count
        (icount,) = _U32.unpack_from(raw, p)
    except (struct.error, ValueError, UnicodeDecodeError):
        return None
    if p + 4 + 4 * icount != len(raw):
        return None
    return sec * 1_000_000_000 + nsec, fid, amin, inc, rmin, rmax, ranges, ti, st, amax


def _parse_scan_cdr(raw: bytes | memoryview) -> ScanFields | None:
    """LaserScan fields straight from CDR bytes (None: not the standard layout)."""
    try:
        e = "<" if raw[1] == 1 else ">"
        sec, nsec, n = _CDR_STAMP[e].unpack_from(raw, 4)
        fid = bytes(raw[16 : 16 + n - 1]).decode() if n else ""
        p = 4 + ((12 + n + 3) & ~3)  # CDR aligns the floats to 4 bytes from the payload start
        amin, amax, inc, ti, st, rmin, rmax, count = _SCAN_FLOATS[e].unpack_from(raw, p)
        ranges = np.frombuffer(raw, e + "f4", count, p + 32)
        p += 32 + 4 * count
        (icount,) = _CDR_U32[e].unpack_from(raw, p)
    except (struct.error, ValueError, UnicodeDecodeError, IndexError):
        return None
    end = p + 4 + 4 * icount
    if not end <= len(raw) <= end + 3:
        return None
    return sec * 1_000_000_000 + nsec, fid, amin, inc, rmin, rmax, ranges, ti, st, amax


ScanParser = Callable[[bytes | memoryview], ScanFields | None]


def scan_parser(encoding: str) -> ScanParser:
    """A per-topic LaserScan parser that learns the topic's frame_id layout.

    PERF: a topic's frame_id rarely changes, so once its length is known the stamp, frame_id
    and the seven floats plus the ranges count are read by one precompiled struct; any other
    layout goes through the general parser.
    """
    general = _parse_scan_ros1 if encoding == "ros1" else _parse_scan_cdr
    names: dict[bytes, str] = {}
    last: list[Any] = [None]  # (key, struct, offset of the ranges, byte order)

    def learn(raw: bytes | memoryview) -> ScanFields | None:
        out = general(raw)
        if out is None:
            return None
        if encoding == "ros1":
            (n,) = _U32.unpack_from(raw, 12)
            e, fmt, p = "<", f"<4xIII{n}s7fI", 16 + n
        else:
            e = "<" if raw[1] == 1 else ">"
            (n,) = _CDR_U32[e].unpack_from(raw, 12)
            pad = ((12 + n + 3) & ~3) - (12 + n)
            fmt, p = f"{e}4xiII{n}s{pad}x7fI", 4 + ((12 + n + 3) & ~3)
        st = struct.Struct(fmt)
        last[0] = (n, st, p + 32, e + "f4", e)
        return out

    frombuffer = np.frombuffer

    def frame_of(fidb: bytes) -> str | None:
        try:
            fid = (fidb[:-1] if encoding != "ros1" and fidb.endswith(b"\0") else fidb).decode()
        except UnicodeDecodeError:
            return None
        names[fidb] = fid
        return fid

    # PERF: one closure per encoding, so the hot path tests no encoding string.
    def parse_ros1(raw: bytes | memoryview) -> ScanFields | None:
        lay = last[0]
        if lay is None:
            return learn(raw)
        n, st, off, dt, _e = lay
        try:
            sec, nsec, nn, fidb, amin, amax, inc, ti, sc, rmin, rmax, count = st.unpack_from(raw, 0)
        except struct.error:
            return general(raw)
        if nn != n:
            return learn(raw)
        fid = names.get(fidb)
        if fid is None:
            fid = frame_of(fidb)
            if fid is None:
                return None
        end = off + 4 * count
        size = len(raw)
        if end + 4 > size:
            return None
        (icount,) = _U32.unpack_from(raw, end)
        if end + 4 + 4 * icount != size:
            return None
        return (sec * 1_000_000_000 + nsec, fid, amin, inc, rmin, rmax, frombuffer(raw, dt, count, off),
                ti, sc, amax)

    def parse_cdr(raw: bytes | memoryview) -> ScanFields | None:
        lay = last[0]
        if lay is None:
            return learn(raw)
        n, st, off, dt, e = lay
        if (raw[1] == 1) != (e == "<"):
            return learn(raw)
        try:
            sec, nsec, nn, fidb, amin, amax, inc, ti, sc, rmin, rmax, count = st.unpack_from(raw, 0)
        except struct.error:
            return general(raw)
        if nn != n:
            return learn(raw)
        fid = names.get(fidb)
        if fid is None:
            fid = frame_of(fidb)
            if fid is None:
                return None
        end = off + 4 * count
        size = len(raw)
        if end + 4 > size:
            return None
        (icount,) = _CDR_U32[e].unpack_from(raw, end)
        end += 4 + 4 * icount
        if not end <= size <= end + 3:
            return None
        return (sec * 1_000_000_000 + nsec, fid, amin, inc, rmin, rmax, frombuffer(raw, dt, count, off),
                ti, sc, amax)

    return parse_ros1 if encoding == "ros1" else parse_cdr
