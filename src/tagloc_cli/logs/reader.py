"""Open any supported ROS log and stream typed events in header-stamp order.

See :mod:`tagloc_cli.logs` for the formats, the ordering guarantee and the corrupt-log policy.

Two sources sit under :class:`LogReader`:

- rosbags' low-level readers (ROS1 ``.bag``; rosbag2 folders with sqlite3 or mcap storage,
  split or not; standalone ``.db3``; standalone ``.mcap`` with the ``ros2`` profile);
- the mcap library's reader for any other ``.mcap`` (``ros1`` profile: ``ros1msg`` schemas,
  ``ros1`` encoding; channels with ``cdr`` encoding are read too).

The typestore is built per log: the log's own definitions, completed with the default
typestore (ROS1 noetic + tf2_msgs, or ROS2 humble) for types the log does not define. So a
log without definitions, or with some missing, still reads. Messages are deserialized with
the typestore's compiled functions directly (the same functions rosbags' AnyReader calls).
"""

from __future__ import annotations

import heapq
import struct
from collections.abc import Callable, Collection, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import numpy as np
import yaml
from mcap.reader import NonSeekingReader, make_reader
from rosbags.interfaces import Connection, MessageDefinitionFormat, Nodetype
from rosbags.rosbag1 import Reader as Bag1Reader
from rosbags.rosbag2 import Reader as Bag2Reader
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from tagloc_cli.errors import LogError
from tagloc_cli.logs import events as ev
from tagloc_cli.logs.roles import ROLE_OPTIONS, ROLE_TYPES, ROLES, detect_roles
from tagloc_cli.logs.tf import TfBuffer
from tagloc_cli.logs.typestores import ros1_typestore, ros2_name, ros2_typestore

__all__ = ["LogReader", "ReaderStats", "TopicInfo", "open_log"]

ROS1_MAGIC = b"#ROSBAG V2.0\n"
MCAP_MAGIC = b"\x89MCAP0\r\n"
SQLITE_MAGIC = b"SQLite format 3\x00"

DEFAULT_REORDER_WINDOW_NS = 500_000_000
DEFAULT_MAX_REORDER_WINDOW_NS = 5_000_000_000
DEFAULT_MISMATCH_NS = 500_000_000
# Record-time margin around [start_ns, end_ns) when reading a header-stamp range.
_RANGE_MARGIN_NS = 10_000_000_000

_REPAIR = {
    "ros1": "rosbag reindex",
    "ros2-sqlite3": "ros2 bag reindex",
    "ros2-mcap": "ros2 bag reindex / mcap recover",
    "mcap": "mcap recover",
    "mcap-ros1": "mcap recover",
}


@dataclass
class TopicInfo:
    """One topic. ``count`` from the log's index; stamps and frames after ``scan_topics()``."""

    name: str
    msgtype: str  # ROS2 spelling ("pkg/msg/Name"); "" when the log names no type
    count: int | None
    has_definition: bool
    encoding: str = ""  # "ros1" or "cdr"
    first_stamp_ns: int | None = None  # header stamps (record time for headerless types)
    last_stamp_ns: int | None = None
    first_record_ns: int | None = None
    last_record_ns: int | None = None
    frame_ids: tuple[str, ...] = ()
    has_header: bool = False


@dataclass
class ReaderStats:
    """Counts per topic of the anomalies met while reading; ``warnings`` holds one line each."""

    messages: dict[str, int] = field(default_factory=dict)
    stamp_mismatch: dict[str, int] = field(default_factory=dict)
    backwards: dict[str, int] = field(default_factory=dict)
    late_dropped: dict[str, int] = field(default_factory=dict)
    zero_stamp: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    _warned: set[tuple[str, str]] = field(default_factory=set, repr=False)

    def count(self, kind: dict[str, int], topic: str) -> int:
        kind[topic] = kind.get(topic, 0) + 1
        return kind[topic]

    def warn_once(self, key: str, topic: str, text: str) -> None:
        if (key, topic) not in self._warned:
            self._warned.add((key, topic))
            self.warnings.append(text)


def _why(exc: BaseException) -> str:
    """An exception as one short line (library messages can span many lines)."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    text = lines[0] if lines else ""
    if len(text) > 160:
        text = text[:157] + "..."
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


# --------------------------------------------------------------------------- typestores


def _closure(fielddefs: dict[str, Any], names: Iterable[str]) -> dict[str, Any]:
    """``names`` and every type they contain, from ``fielddefs``."""
    out: dict[str, Any] = {}
    stack = list(names)
    while stack:
        name = stack.pop()
        if name in out or name not in fielddefs:
            continue
        out[name] = fielddefs[name]
        for _fname, (node, desc) in fielddefs[name][1]:
            if node == Nodetype.NAME:
                stack.append(desc)
            elif node in (Nodetype.ARRAY, Nodetype.SEQUENCE) and desc[0][0] == Nodetype.NAME:
                stack.append(desc[0][1])
    return out


def _compose_store(own: dict[str, Any], needed: Iterable[str], default: Typestore, path: Path) -> Typestore:
    typs = dict(own)
    missing = [n for n in needed if n not in typs]
    if missing:
        for name, fd in _closure(dict(default.fielddefs), missing).items():
            typs.setdefault(name, fd)
    store = get_typestore(Stores.EMPTY)
    try:
        store.register(typs)
    except Exception as exc:  # conflicting or malformed definitions
        raise LogError(f"{str(path)!r}: message definitions cannot be used ({_why(exc)})") from None
    return store


def _parse_msgdef(fmt: str, data: str, msgtype: str) -> dict[str, Any]:
    if fmt == "idl":
        sep = "=" * 80 + "\n"
        typs: dict[str, Any] = {}
        if data.startswith(f"{sep}IDL: "):
            for part in data.split(sep)[1:]:
                _hdr, idl = part.split("\n", 1)
                typs.update(get_types_from_idl(idl))
        else:
            typs.update(get_types_from_idl(data))
        return typs
    return dict(get_types_from_msg(data, msgtype))


Decoder = Callable[[bytes | memoryview], Any]


def _make_decoder(store: Typestore, msgtype: str, encoding: str, where: str) -> Decoder:
    try:
        msgdef = store.get_msgdef(msgtype)
    except Exception as exc:  # a definition naming a type that is defined nowhere
        raise LogError(f"{where}: message definition of {msgtype!r} is incomplete ({_why(exc)})") from None
    cls = msgdef.cls
    errors = (SerdeError, struct.error, UnicodeDecodeError, ValueError, IndexError, KeyError)
    if encoding == "ros1":
        func = msgdef.deserialize_ros1

        def decode_ros1(raw: bytes | memoryview) -> Any:
            try:
                msg, pos = func(raw, 0, cls, store)
            except errors as exc:
                raise LogError(f"{where}: corrupt message ({_why(exc)})") from None
            if pos != len(raw):
                raise LogError(f"{where}: corrupt message (size {len(raw)}, decoded {pos})")
            return msg

        return decode_ros1

    le, be = msgdef.deserialize_cdr_le, msgdef.deserialize_cdr_be

    def decode_cdr(raw: bytes | memoryview) -> Any:
        if len(raw) < 4 or raw[0] != 0 or raw[1] > 1:
            raise LogError(f"{where}: corrupt message (bad CDR encapsulation header)")
        try:
            msg, pos = (le if raw[1] else be)(memoryview(raw)[4:], 0, cls, store)
        except errors as exc:
            raise LogError(f"{where}: corrupt message ({_why(exc)})") from None
        if pos + 4 + 3 < len(raw):
            raise LogError(f"{where}: corrupt message (size {len(raw)}, decoded {pos + 4})")
        return msg

    return decode_cdr


def _header_first(store: Typestore, msgtype: str) -> bool:
    fd = store.fielddefs.get(msgtype)
    if not fd or not fd[1]:
        return False
    name, (node, desc) = fd[1][0]
    return name == "header" and node == Nodetype.NAME and desc == "std_msgs/msg/Header"


def _peek_header(raw: bytes | memoryview, encoding: str) -> tuple[int, str]:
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

ScanFields = tuple[int, str, float, float, float, float, Any]


def _standard_scan(store: Typestore, encoding: str) -> bool:
    """True when the log's LaserScan (and Header, Time) has the standard field layout."""
    default = ros1_typestore() if encoding == "ros1" else ros2_typestore()
    names = ("sensor_msgs/msg/LaserScan", "std_msgs/msg/Header", "builtin_interfaces/msg/Time")
    return all(n in store.fielddefs and store.fielddefs[n][1] == default.fielddefs[n][1] for n in names)


def _parse_scan_ros1(raw: bytes | memoryview) -> ScanFields | None:
    """LaserScan fields straight from ROS1 bytes (None: not the standard layout)."""
    try:
        sec, nsec, n = _ROS1_STAMP.unpack_from(raw, 4)
        p = 16 + n
        fid = bytes(raw[16:p]).decode()
        amin, _amax, inc, _ti, _st, rmin, rmax, count = _SCAN_FLOATS["<"].unpack_from(raw, p)
        ranges = np.frombuffer(raw, "<f4", count, p + 32)
        p += 32 + 4 * count
        (icount,) = _U32.unpack_from(raw, p)
    except (struct.error, ValueError, UnicodeDecodeError):
        return None
    if p + 4 + 4 * icount != len(raw):
        return None
    return sec * 1_000_000_000 + nsec, fid, amin, inc, rmin, rmax, ranges


def _parse_scan_cdr(raw: bytes | memoryview) -> ScanFields | None:
    """LaserScan fields straight from CDR bytes (None: not the standard layout)."""
    try:
        e = "<" if raw[1] == 1 else ">"
        sec, nsec, n = _CDR_STAMP[e].unpack_from(raw, 4)
        fid = bytes(raw[16 : 16 + n - 1]).decode() if n else ""
        p = 4 + ((12 + n + 3) & ~3)  # CDR aligns the floats to 4 bytes from the payload start
        amin, _amax, inc, _ti, _st, rmin, rmax, count = _SCAN_FLOATS[e].unpack_from(raw, p)
        ranges = np.frombuffer(raw, e + "f4", count, p + 32)
        p += 32 + 4 * count
        (icount,) = _CDR_U32[e].unpack_from(raw, p)
    except (struct.error, ValueError, UnicodeDecodeError, IndexError):
        return None
    end = p + 4 + 4 * icount
    if not end <= len(raw) <= end + 3:
        return None
    return sec * 1_000_000_000 + nsec, fid, amin, inc, rmin, rmax, ranges


ScanParser = Callable[[bytes | memoryview], ScanFields | None]


def _scan_parser(encoding: str) -> ScanParser:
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
            sec, nsec, nn, fidb, amin, _amax, inc, _ti, _sc, rmin, rmax, count = st.unpack_from(raw, 0)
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
        return sec * 1_000_000_000 + nsec, fid, amin, inc, rmin, rmax, frombuffer(raw, dt, count, off)

    def parse_cdr(raw: bytes | memoryview) -> ScanFields | None:
        lay = last[0]
        if lay is None:
            return learn(raw)
        n, st, off, dt, e = lay
        if (raw[1] == 1) != (e == "<"):
            return learn(raw)
        try:
            sec, nsec, nn, fidb, amin, _amax, inc, _ti, _sc, rmin, rmax, count = st.unpack_from(raw, 0)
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
        return sec * 1_000_000_000 + nsec, fid, amin, inc, rmin, rmax, frombuffer(raw, dt, count, off)

    return parse_ros1 if encoding == "ros1" else parse_cdr


# --------------------------------------------------------------------------- sources


class _Source:
    format: str
    store: Typestore
    topics: dict[str, TopicInfo]

    def raw_conn(
        self, topics: Collection[str], start: int | None, stop: int | None
    ) -> Iterator[tuple[Any, int, bytes | memoryview]]:
        """``(conn, record_ns, data)``; ``conn.topic`` is the topic (no per-message tuple)."""
        raise NotImplementedError

    def raw(
        self, topics: Collection[str], start: int | None, stop: int | None
    ) -> Iterator[tuple[str, int, bytes | memoryview]]:
        for conn, t_ns, data in self.raw_conn(topics, start, stop):
            yield conn.topic, t_ns, data

    def close(self) -> None:
        raise NotImplementedError


class _RosbagsSource(_Source):
    def __init__(self, path: Path, fmt: str) -> None:
        self.path = path
        self.format = fmt
        ros1 = fmt == "ros1"
        self.reader: Bag1Reader | Bag2Reader = Bag1Reader(path) if ros1 else Bag2Reader(path)
        self.reader.open()
        conns: list[Connection] = list(self.reader.connections)
        self.conns: dict[str, list[Connection]] = {}
        for c in conns:
            self.conns.setdefault(c.topic, []).append(c)
        own: dict[str, Any] = {}
        for c in conns:
            if c.msgdef.format == MessageDefinitionFormat.NONE or not c.msgdef.data:
                continue
            fmtname = "idl" if c.msgdef.format == MessageDefinitionFormat.IDL else "msg"
            try:
                own.update(_parse_msgdef(fmtname, c.msgdef.data, c.msgtype))
            except Exception as exc:  # rosbags' parsers raise several kinds on bad text
                raise LogError(
                    f"{path}: message definition of {c.msgtype!r} on topic {c.topic!r} "
                    f"cannot be parsed ({_why(exc)})"
                ) from None
        self.store = _compose_store(
            own,
            {c.msgtype for c in conns},
            ros1_typestore() if ros1 else ros2_typestore(),
            path,
        )
        self.topics = {}
        for topic, cs in sorted(self.conns.items()):
            msgtype = ros2_name(cs[0].msgtype)
            info = TopicInfo(
                topic,
                msgtype,
                sum(c.msgcount for c in cs),
                msgtype in self.store.fielddefs,
                "ros1" if ros1 else "cdr",
            )
            if ros1 and isinstance(self.reader, Bag1Reader):
                # The ROS1 index gives each connection's record times without reading data.
                idx = [self.reader.indexes[c.id] for c in cs if self.reader.indexes.get(c.id)]
                if idx:
                    info.first_record_ns = min(i[0].time for i in idx)
                    info.last_record_ns = max(i[-1].time for i in idx)
            self.topics[topic] = info

    def raw_conn(
        self, topics: Collection[str], start: int | None, stop: int | None
    ) -> Iterator[tuple[Any, int, bytes | memoryview]]:
        conns = [c for t in topics for c in self.conns.get(t, [])]
        if not conns:  # rosbags yields everything for an empty list
            return iter(())
        return self.reader.messages(connections=conns, start=start, stop=stop)

    def close(self) -> None:
        self.reader.close()


class _McapSource(_Source):
    def __init__(self, path: Path, profile: str) -> None:
        self.path = path
        self.file: IO[bytes] = path.open("rb")
        self.reader = make_reader(self.file)
        summary = self.reader.get_summary()
        counts: dict[int, int] = {}
        if summary is None:
            # No summary section (a streamed file): one pass finds channels and counts.
            schemas: dict[int, Any] = {}
            channels: dict[int, Any] = {}
            self.file.seek(0)
            for schema, channel, _msg in NonSeekingReader(self.file).iter_messages():
                channels[channel.id] = channel
                if schema is not None:
                    schemas[schema.id] = schema
                counts[channel.id] = counts.get(channel.id, 0) + 1
            self.file.seek(0)
            self.reader = make_reader(self.file)
            self.indexed = False
        else:
            schemas, channels = dict(summary.schemas), dict(summary.channels)
            if summary.statistics is not None:
                counts = dict(summary.statistics.channel_message_counts)
            self.indexed = True
        encodings = {c.message_encoding for c in channels.values()}
        ros1 = profile == "ros1" or ("ros1" in encodings and "cdr" not in encodings)
        self.format = "mcap-ros1" if ros1 else "mcap"
        own: dict[str, Any] = {}
        types: dict[str, str] = {}
        for cid, ch in channels.items():
            sch = schemas.get(ch.schema_id)
            msgtype = ros2_name(sch.name) if sch is not None and sch.name else ""
            types[ch.topic] = types.get(ch.topic) or msgtype
            if sch is None or not sch.data:
                continue
            kind = {"ros1msg": "msg", "ros2msg": "msg", "ros2idl": "idl"}.get(sch.encoding)
            if kind is None:
                continue
            try:
                own.update(_parse_msgdef(kind, bytes(sch.data).decode(), msgtype))
            except Exception as exc:  # rosbags' parsers raise several kinds on bad text
                raise LogError(
                    f"{path}: schema {sch.name!r} of channel {cid} ({ch.topic!r}) cannot be "
                    f"parsed ({_why(exc)})"
                ) from None
        self.store = _compose_store(
            own,
            {t for t in types.values() if t},
            ros1_typestore() if ros1 else ros2_typestore(),
            path,
        )
        self.topics = {}
        for topic in sorted(types):
            chans = [c for c in channels.values() if c.topic == topic]
            enc = chans[0].message_encoding
            msgtype = types[topic]
            decodable = enc in {"ros1", "cdr"} and msgtype in self.store.fielddefs
            self.topics[topic] = TopicInfo(
                topic,
                msgtype,
                sum(counts.get(c.id, 0) for c in chans) if counts or not self.indexed else None,
                decodable,
                enc,
            )

    def iter_native(
        self, topics: Collection[str], start: int | None, stop: int | None
    ) -> Iterator[tuple[Any, Any, Any]]:
        """The mcap library's own ``(schema, channel, message)`` stream."""
        if not topics:
            return iter(())
        return self.reader.iter_messages(
            topics=list(topics), starting_at=start, ending_before=stop, log_time_order=True
        )

    def raw_conn(
        self, topics: Collection[str], start: int | None, stop: int | None
    ) -> Iterator[tuple[Any, int, bytes | memoryview]]:
        for _schema, channel, message in self.iter_native(topics, start, stop):
            yield channel, message.log_time, message.data

    def close(self) -> None:
        self.file.close()


# --------------------------------------------------------------------------- the reader


def _detect(path: Path) -> tuple[str, str]:
    """(kind, detail): kind in ros1, ros2-dir, db3, mcap; detail = storage id or profile."""
    if not path.exists():
        raise LogError(f"log {str(path)!r} does not exist")
    if path.is_dir():
        meta = path / "metadata.yaml"
        if not meta.is_file():
            data = sorted(p.name for p in path.iterdir() if p.suffix in {".db3", ".mcap"})
            hint = f" (data files {data}: run 'ros2 bag reindex')" if data else ""
            raise LogError(f"{str(path)!r} is a folder without metadata.yaml, not a rosbag2 bag{hint}")
        try:
            info = yaml.safe_load(meta.read_text(encoding="utf-8"))
            storage = str(info["rosbag2_bagfile_information"]["storage_identifier"])
        except Exception as exc:  # any YAML or layout problem is a bad metadata file
            raise LogError(f"{str(meta)!r}: unreadable rosbag2 metadata ({_why(exc)})") from None
        return "ros2-dir", storage
    with path.open("rb") as f:
        head = f.read(16)
    if head.startswith(ROS1_MAGIC):
        return "ros1", ""
    if head.startswith(b"#ROSBAG V"):
        version = head[9:12].decode("ascii", "replace")
        raise LogError(f"{str(path)!r}: ROS1 bag version {version} not supported; expected 2.0")
    if head.startswith(MCAP_MAGIC):
        try:
            with path.open("rb") as f:
                f.seek(len(MCAP_MAGIC))
                # Header record: opcode 0x01, u64 length, then profile string (u32 length).
                opcode, _length, n = struct.unpack("<BQI", f.read(13))
                profile = f.read(n).decode("utf-8", "replace") if opcode == 1 else ""
        except struct.error:
            raise LogError(f"{str(path)!r}: truncated MCAP file (no header record)") from None
        return "mcap", profile
    if head.startswith(SQLITE_MAGIC):
        if path.suffix != ".db3":
            raise LogError(f"{str(path)!r}: SQLite file is read as a rosbag2 storage only as .db3")
        return "db3", ""
    raise LogError(
        f"{str(path)!r} is not a ROS log: expected a ROS1 .bag, an .mcap file, a rosbag2 "
        f"folder or a .db3 (first bytes {head[:8]!r})"
    )


def open_log(
    path: Path | str,
    *,
    topics: dict[str, str] | None = None,
    mismatch_threshold_ns: int = DEFAULT_MISMATCH_NS,
) -> LogReader:
    """Open a log; ``topics`` chooses topics for roles (``{"scan": "/front/scan"}``)."""
    path = Path(path)
    kind, detail = _detect(path)
    if kind == "ros2-dir":
        fmt = {"sqlite3": "ros2-sqlite3", "mcap": "ros2-mcap"}.get(detail)
        if fmt is None:
            raise LogError(
                f"{str(path)!r}: rosbag2 storage {detail!r} not supported; expected sqlite3 or mcap"
            )
    elif kind == "db3":
        fmt = "ros2-sqlite3"
    elif kind == "mcap":
        fmt = "mcap" if detail == "ros2" and path.suffix == ".mcap" else "mcap-ros1"
    else:
        fmt = "ros1"
    source: _Source
    try:
        source = _McapSource(path, detail) if kind == "mcap" and fmt == "mcap-ros1" else _RosbagsSource(path, fmt)
    except LogError:
        raise
    except Exception as exc:
        # rosbags, mcap, sqlite and the decompressors each raise their own kinds on a
        # damaged file; all of them mean the same thing to the user.
        raise LogError(
            f"{str(path)!r}: cannot read {fmt} log, truncated or corrupted? "
            f"({_why(exc)}; "
            f"try '{_REPAIR[fmt]}')"
        ) from None
    try:
        return LogReader(path, source, topics or {}, mismatch_threshold_ns)
    except BaseException:
        source.close()
        raise


# Equal header stamps: transforms and odometry before the sensors that need them, then
# arrival order. Makes the stream identical whatever order the format stores ties in.
_TIE_ORDER = {
    "tf_static": 0,
    "tf": 1,
    "odom": 2,
    "ground_truth": 3,
    "camera_info": 4,
    "scan": 5,
    "image": 6,
}

_CONVERT: dict[str, Callable[[Any, str, int], ev.Event]] = {
    "odom": ev.odom_event,
    "ground_truth": ev.ground_truth_event,
    "image": ev.image_event,
    "camera_info": ev.camera_info_event,
}


class LogReader:
    """An open log. Use :func:`open_log`; close it (or use ``with``)."""

    def __init__(
        self, path: Path, source: _Source, chosen: dict[str, str], mismatch_threshold_ns: int
    ) -> None:
        self.path = path
        self._src = source
        self.format = source.format
        self.topics: dict[str, TopicInfo] = source.topics
        self.mismatch_threshold_ns = int(mismatch_threshold_ns)
        self.stats = ReaderStats()
        self._decoders: dict[str, Decoder] = {}
        self._tf: TfBuffer | None = None
        self._angles = ev.AngleCache()
        for role, topic in chosen.items():
            self._check_choice(role, topic)
        known = {t: i.msgtype for t, i in self.topics.items() if i.has_definition}
        self.roles, self.ambiguous = detect_roles(known, chosen)
        self.chosen = dict(chosen)

    # ------------------------------------------------------------------ topics and roles

    def _check_choice(self, role: str, topic: str) -> None:
        if role not in ROLES:
            raise LogError(f"unknown role {role!r}; expected one of {list(ROLES)}")
        info = self.topics.get(topic)
        if info is None:
            raise LogError(
                f"topic {topic!r} ({role}) not in {str(self.path)!r}; available: {sorted(self.topics)}"
            )
        self._require_definition(topic)
        if info.msgtype not in ROLE_TYPES[role]:
            raise LogError(
                f"topic {topic!r} in {str(self.path)!r} is {info.msgtype!r}; role {role!r} "
                f"needs one of {sorted(ROLE_TYPES[role])}"
            )

    def _require_definition(self, topic: str) -> None:
        info = self.topics[topic]
        if info.has_definition:
            return
        if info.encoding not in {"ros1", "cdr"}:
            raise LogError(
                f"topic {topic!r} in {str(self.path)!r} has message encoding "
                f"{info.encoding!r}; expected ros1 or cdr"
            )
        default = "ROS1 noetic" if info.encoding == "ros1" else "ROS2 humble"
        raise LogError(
            f"message type {info.msgtype or '(none)'!r} of topic {topic!r} has no definition "
            f"in {str(self.path)!r} nor in the default {default} typestore"
        )

    def topic_for(self, role: str) -> str:
        """The topic of ``role``; LogError when the role is absent or ambiguous."""
        if role in self.roles:
            return self.roles[role]
        if role not in ROLES:
            raise LogError(f"unknown role {role!r}; expected one of {list(ROLES)}")
        option = ROLE_OPTIONS.get(role, f"topics={{{role!r}: ...}}")
        if role in self.ambiguous:
            raise LogError(
                f"role {role!r} is ambiguous in {str(self.path)!r}: candidates "
                f"{self.ambiguous[role]}; choose one with {option}"
            )
        wanted = sorted(ROLE_TYPES[role])
        raise LogError(
            f"no {role} topic ({', '.join(wanted)}) in {str(self.path)!r}; topics: "
            f"{ {t: i.msgtype for t, i in self.topics.items()} }"
        )

    def decoder(self, topic: str) -> Decoder:
        dec = self._decoders.get(topic)
        if dec is None:
            if topic not in self.topics:
                raise LogError(f"topic {topic!r} not in {str(self.path)!r}; available: {sorted(self.topics)}")
            self._require_definition(topic)
            info = self.topics[topic]
            dec = _make_decoder(
                self._src.store,
                info.msgtype,
                info.encoding,
                f"{str(self.path)!r} topic {topic!r}",
            )
            self._decoders[topic] = dec
        return dec

    # ------------------------------------------------------------------ raw streams

    def _raw(
        self, topics: Collection[str], start: int | None, stop: int | None
    ) -> Iterator[tuple[str, int, bytes | memoryview]]:
        it = self._src.raw(topics, start, stop)
        while True:
            try:
                item = next(it)
            except StopIteration:
                return
            except LogError:
                raise
            except Exception as exc:
                raise self._read_error(exc) from None
            yield item

    def _read_error(self, exc: Exception) -> LogError:
        # A damaged chunk or page shows up only when it is read.
        return LogError(
            f"{str(self.path)!r}: cannot read {self.format} log, truncated or corrupted? "
            f"({_why(exc)}; try '{_REPAIR.get(self.format, 'a repair tool')}')"
        )

    def messages(
        self,
        topics: Iterable[str] | None = None,
        start_ns: int | None = None,
        end_ns: int | None = None,
    ) -> Iterator[tuple[str, int, Any]]:
        """``(topic, record_ns, message)`` in record-time order; ``[start_ns, end_ns)`` record time.

        ``topics=None``: every topic with a definition.
        """
        names = [t for t, i in self.topics.items() if i.has_definition] if topics is None else list(topics)
        decs = {t: self.decoder(t) for t in names}
        for topic, t_ns, raw in self._raw(names, start_ns, end_ns):
            yield topic, t_ns, decs[topic](raw)

    # ------------------------------------------------------------------ events

    def _wanted_roles(self, roles: Iterable[str] | None) -> dict[str, str]:
        if roles is None:
            return dict(self.roles)
        return {role: self.topic_for(role) for role in roles}

    # Rare anomalies, out of the hot loop: counted in ``stats``, warned about once per topic.

    def _note_zero(self, topic: str) -> None:
        stats = self.stats
        stats.count(stats.zero_stamp, topic)
        stats.warn_once("zero", topic, f"topic {topic!r}: header stamp 0, record time used")

    def _warn_mismatch(self, topic: str, stamp: int, t_rec: int) -> None:
        stats, mismatch = self.stats, self.mismatch_threshold_ns
        stats.count(stats.stamp_mismatch, topic)
        stats.warn_once(
            "mismatch",
            topic,
            f"topic {topic!r}: header stamp and record time differ by "
            f"{(stamp - t_rec) / 1e9:+.3f} s (more than {mismatch / 1e9:g} s)",
        )

    def _warn_backwards(self, topic: str, p: int, stamp: int) -> None:
        stats = self.stats
        stats.count(stats.backwards, topic)
        stats.warn_once("backwards", topic, f"topic {topic!r}: header stamps go backwards ({p} -> {stamp} ns)")

    def _drop_late(self, topic: str, stamp: int, t_rec: int, window: int, max_window: int) -> int:
        """Counts a late event (dropped); returns the reorder window, widened to fit it."""
        stats = self.stats
        stats.count(stats.late_dropped, topic)
        stats.warn_once(
            "late",
            topic,
            f"topic {topic!r}: message stamped {(t_rec - stamp) / 1e9:.3f} s "
            f"before its record time came after later events were yielded; "
            f"dropped (reorder window {window / 1e9:g} s)",
        )
        return max(window, min(max_window, t_rec - stamp + 50_000_000))

    def events(
        self,
        roles: Iterable[str] | None = None,
        start_ns: int | None = None,
        end_ns: int | None = None,
        *,
        reorder_window_ns: int = DEFAULT_REORDER_WINDOW_NS,
        max_reorder_window_ns: int = DEFAULT_MAX_REORDER_WINDOW_NS,
    ) -> Iterator[ev.Event]:
        """Typed events of ``roles`` (default: every resolved role) in header-stamp order.

        Only events with ``start_ns <= stamp_ns < end_ns`` are yielded. See the package
        docstring for the ordering guarantee (reorder window, late events, static TF).
        """
        wanted = self._wanted_roles(roles)
        by_topic: dict[str, list[str]] = {}
        for role, topic in wanted.items():
            by_topic.setdefault(topic, []).append(role)
        if not by_topic:
            return
        rec_start = None if start_ns is None else start_ns - _RANGE_MARGIN_NS
        rec_stop = None if end_ns is None else end_ns + _RANGE_MARGIN_NS
        lo = -(2**63) if start_ns is None else int(start_ns)
        hi = 2**63 if end_ns is None else int(end_ns)
        # PERF: scans skip rosbags' generic deserializer when the layout is the standard one
        # (tests check both paths give identical events).
        fast: dict[str, ScanParser] = {}
        for topic, rs in by_topic.items():
            enc = self.topics[topic].encoding
            if rs == ["scan"] and _standard_scan(self._src.store, enc):
                self._require_definition(topic)
                fast[topic] = _scan_parser(enc)
        # PERF: a fast-parsed topic gets its decoder only if one of its messages needs it
        # (compiling rosbags' deserializer costs milliseconds per log); the standard layout
        # it has was checked above, so building it later cannot fail.
        decs = {t: self.decoder(t) for t in by_topic if t not in fast}
        mismatch = self.mismatch_threshold_ns
        window = int(reorder_window_ns)
        heap: list[tuple[int, int, int, ev.Event]] = []
        seq = 0
        last_out = -(2**63)
        prev: dict[str, int] = {}
        angles = self._angles
        push, pop = heapq.heappush, heapq.heappop
        scan_from_fields = ev.scan_event_from_fields
        scan_tie = _TIE_ORDER["scan"]
        # PERF: per topic, its roles with what the loop needs of each, worked out once.
        plan = {
            t: tuple((role, _TIE_ORDER[role], role in ("tf", "tf_static"), role == "tf_static") for role in rs)
            for t, rs in by_topic.items()
        }
        # PERF: the mcap library's (schema, channel, message) tuples are unpacked here rather
        # than through one more generator layer.
        mcap_items = isinstance(self._src, _McapSource)
        it = (
            self._src.iter_native(list(by_topic), rec_start, rec_stop)
            if isinstance(self._src, _McapSource)
            else self._src.raw_conn(list(by_topic), rec_start, rec_stop)
        )
        while True:
            try:
                a, b, c = next(it)
                if mcap_items:
                    topic, t_rec, raw = b.topic, c.log_time, c.data
                else:
                    topic, t_rec, raw = a.topic, b, c
            except StopIteration:
                break
            except LogError:
                raise
            except Exception as exc:
                raise self._read_error(exc) from None
            parse = fast.get(topic)
            fields = parse(raw) if parse is not None else None
            if fields is not None:
                # PERF: a fast-parsed scan (its topic has the one role "scan"), without the
                # per-role loop below; the same checks in the same order.
                stamp, fid, amin, inc, rmin, rmax, ranges = fields
                if stamp == 0:  # DEPARTURE: as below, record time instead of 0
                    self._note_zero(topic)
                    stamp = t_rec
                if stamp - t_rec > mismatch or t_rec - stamp > mismatch:
                    self._warn_mismatch(topic, stamp, t_rec)
                p = prev.get(topic)
                if p is not None and stamp < p:
                    self._warn_backwards(topic, p, stamp)
                prev[topic] = stamp
                if stamp < last_out:
                    window = self._drop_late(topic, stamp, t_rec, window, max_reorder_window_ns)
                elif lo <= stamp < hi:
                    scan = scan_from_fields(topic, stamp, fid, amin, inc, rmin, rmax, ranges, angles)
                    push(heap, (stamp, scan_tie, seq, scan))
                    seq += 1
                bound = t_rec - window
                while heap and heap[0][0] < bound:
                    item = pop(heap)
                    last_out = item[0]
                    yield item[3]
                continue
            dec = decs.get(topic)
            if dec is None:
                dec = decs[topic] = self.decoder(topic)
            msg = dec(raw)
            for role, tie, tf, static in plan[topic]:
                if tf:
                    tfs = ev.tf_transforms(msg)
                    if not tfs:
                        continue
                    stamp = max(s for s, _, _, _ in tfs)
                else:
                    stamp = ev.stamp_of(msg.header)
                if stamp == 0:
                    # DEPARTURE: an unstamped message takes its record time instead of 0.
                    self._note_zero(topic)
                    stamp = t_rec
                    if tf:
                        tfs = [(s or t_rec, p, c, m) for s, p, c, m in tfs]
                if not static:
                    if stamp - t_rec > mismatch or t_rec - stamp > mismatch:
                        self._warn_mismatch(topic, stamp, t_rec)
                    p = prev.get(topic)
                    if p is not None and stamp < p:
                        self._warn_backwards(topic, p, stamp)
                    prev[topic] = stamp
                    if stamp < last_out:
                        window = self._drop_late(topic, stamp, t_rec, window, max_reorder_window_ns)
                        continue
                    if stamp < lo or stamp >= hi:
                        continue
                event: ev.Event
                if role == "scan":
                    event = ev.scan_event(msg, topic, stamp, angles)
                elif tf:
                    event = ev.tf_event(tfs, topic, stamp, static)
                    if static:
                        yield event  # static TF holds for all time: yielded at once
                        continue
                else:
                    event = _CONVERT[role](msg, topic, stamp)
                push(heap, (stamp, tie, seq, event))
                seq += 1
            bound = t_rec - window
            while heap and heap[0][0] < bound:
                item = pop(heap)
                last_out = item[0]
                yield item[3]
        while heap:
            yield pop(heap)[3]

    # ------------------------------------------------------------------ TF

    def tf_buffer(self, tolerance_ns: int = 100_000_000) -> TfBuffer:
        """A TfBuffer with every transform of the tf and tf_static roles (read once, cached)."""
        if self._tf is None:
            buf = TfBuffer(tolerance_ns=tolerance_ns)
            topics = {self.roles[r]: r for r in ("tf", "tf_static") if r in self.roles}
            for topic, t_rec, msg in self.messages(list(topics)):
                static = topics[topic] == "tf_static"
                tfs = ev.tf_transforms(msg)
                buf.add_transforms([(s or t_rec, p, c, m) for s, p, c, m in tfs], static)
            self._tf = buf
        self._tf.tolerance_ns = int(tolerance_ns)
        return self._tf

    # ------------------------------------------------------------------ one pass over headers

    def scan_topics(self, topics: Iterable[str] | None = None) -> dict[str, TopicInfo]:
        """One pass over ``topics`` (default all decodable): header stamps, frames, counts.

        Only the header of each message is parsed (no full deserialization), except for TF
        messages, whose frames are their transforms' parents and children. Also counts the
        stamp/record mismatches and backward stamps into ``stats``.
        """
        names = [t for t, i in self.topics.items() if i.has_definition] if topics is None else list(topics)
        store = self._src.store
        headered = {t: _header_first(store, self.topics[t].msgtype) for t in names}
        tf_types = ROLE_TYPES["tf"]
        frames: dict[str, set[str]] = {t: set() for t in names}
        counts = dict.fromkeys(names, 0)
        first: dict[str, int] = {}
        last: dict[str, int] = {}
        prev: dict[str, int] = {}
        rec_first: dict[str, int] = {}
        rec_last: dict[str, int] = {}
        stats = self.stats
        for topic, t_rec, raw in self._raw(names, None, None):
            info = self.topics[topic]
            counts[topic] += 1
            rec_first.setdefault(topic, t_rec)
            rec_last[topic] = t_rec
            stamp = t_rec
            if headered[topic]:
                try:
                    stamp, fid = _peek_header(raw, info.encoding)
                except (struct.error, IndexError):
                    raise LogError(
                        f"{str(self.path)!r} topic {topic!r}: corrupt message at record time "
                        f"{t_rec} ns (header unreadable)"
                    ) from None
                frames[topic].add(ev.frame(fid))
                stamp = stamp or t_rec
            elif info.msgtype in tf_types:
                tfs = ev.tf_transforms(self.decoder(topic)(raw))
                frames[topic].update(p for _s, p, _c, _m in tfs)
                stamp = max((s for s, _p, _c, _m in tfs), default=0) or t_rec
            if headered[topic] or info.msgtype in tf_types:
                if abs(stamp - t_rec) > self.mismatch_threshold_ns:
                    stats.count(stats.stamp_mismatch, topic)
                if topic in prev and stamp < prev[topic]:
                    stats.count(stats.backwards, topic)
            prev[topic] = stamp
            first[topic] = min(first.get(topic, stamp), stamp)
            last[topic] = max(last.get(topic, stamp), stamp)
        for t in names:
            info = self.topics[t]
            info.count = counts[t]
            info.has_header = headered[t]
            info.first_stamp_ns = first.get(t)
            info.last_stamp_ns = last.get(t)
            info.first_record_ns = rec_first.get(t)
            info.last_record_ns = rec_last.get(t)
            info.frame_ids = tuple(sorted(frames[t]))
        return {t: self.topics[t] for t in names}

    # ------------------------------------------------------------------ lifetime

    def close(self) -> None:
        self._src.close()

    def __enter__(self) -> LogReader:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
