"""Write ROS logs (ROS1 bag, rosbag2 sqlite3 / mcap folders, standalone MCAP) from messages.

``LogWriter(path, fmt)`` is a context manager. Formats:

- ``"ros1"``: ROS1 ``.bag`` (rosbags' rosbag1 Writer; ``compression="bz2"`` or ``"lz4"``).
- ``"ros2-sqlite3"`` / ``"ros2-mcap"``: rosbag2 folder with ``metadata.yaml``. With
  ``max_messages_per_file=n`` the bag is split into files of ``n`` messages each
  (``<name>_0.db3``, ``<name>_1.db3``, ...), as ``ros2 bag record --max-bag-size`` does.
- ``"mcap"``: standalone ``.mcap`` file, ``ros2`` profile, CDR messages (the data file of a
  rosbag2 MCAP folder, moved out).
- ``"mcap-ros1"``: standalone ``.mcap`` file, ``ros1`` profile, ``ros1msg`` schemas, ``ros1``
  message encoding (the mcap library's Writer with rosbags' ROS1 serialization).

Messages are rosbags message objects of :func:`typestore_for(fmt) <typestore_for>`; the
``build`` module makes them from plain numpy. ``write(topic, stamp_ns, msg)`` takes the
*record* time; the header stamp is whatever the message carries.

Atomic: everything is written under a temporary name beside the target and renamed when the
``with`` block ends without an exception; otherwise nothing appears under the final name.

Deterministic: the same calls give the same bytes. rosbags' writers embed no wall time or
uuid (the rosbag2 ``metadata.yaml`` only holds message times; ``ros_distro`` is
``rosbags``), and the MCAP writers are given a fixed library string.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

import yaml
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from rosbags.interfaces import Connection, Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag1 import Writer as Bag1Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Bag2Writer
from rosbags.typesys.store import Typestore

from tagloc_cli import io_utils
from tagloc_cli.errors import LogError
from tagloc_cli.logs.typestores import (
    ROS1_FORMATS,
    WRITE_FORMATS,
    ros1_name,
    ros2_name,
    typestore_for,
)

__all__ = ["WRITE_FORMATS", "LogWriter", "typestore_for"]

_ROS2_VERSION: Literal[9] = 9
# tf2_ros' StaticBroadcasterQoS: reliable, transient_local, keep last 1; times 0 (rmw's default:
# no deadline / lifespan / lease).
_LATCHED_QOS = Qos(QosHistory.KEEP_LAST, 1, QosReliability.RELIABLE, QosDurability.TRANSIENT_LOCAL,
                   QosTime(0, 0), QosTime(0, 0), QosLiveliness.AUTOMATIC, QosTime(0, 0), False)
_LIBRARY = "tagloc"


class _Backend:
    def add_topic(self, topic: str, msgtype: str, latching: bool) -> None:
        raise NotImplementedError

    def write(self, topic: str, stamp_ns: int, data: bytes | memoryview) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def abort(self) -> None:
        raise NotImplementedError


class _Ros1Backend(_Backend):
    def __init__(self, path: Path, store: Typestore, compression: str | None) -> None:
        self.store = store
        self.writer = Bag1Writer(path)
        if compression:
            fmt = {"bz2": Bag1Writer.CompressionFormat.BZ2, "lz4": Bag1Writer.CompressionFormat.LZ4}
            self.writer.set_compression(fmt[compression])
        self.writer.open()
        self.conns: dict[str, Connection] = {}

    def add_topic(self, topic: str, msgtype: str, latching: bool) -> None:
        self.conns[topic] = self.writer.add_connection(
            topic, msgtype, typestore=self.store, callerid="/tagloc", latching=int(latching)
        )

    def write(self, topic: str, stamp_ns: int, data: bytes | memoryview) -> None:
        self.writer.write(self.conns[topic], stamp_ns, data)

    def close(self) -> None:
        self.writer.close()

    def abort(self) -> None:
        self.writer.abort()


class _Ros2Backend(_Backend):
    """rosbag2 folder; optionally split into several data files.

    rosbags' Writer cannot split, so a split bag is written as one rosbag2 bag per part in a
    scratch folder; on close the data files are moved into one folder and a metadata.yaml
    listing all of them is written (each file's embedded metadata describes only its part).
    """

    def __init__(
        self,
        path: Path,
        store: Typestore,
        plugin: StoragePlugin,
        max_messages_per_file: int | None,
    ) -> None:
        self.path = path
        self.store = store
        self.plugin = plugin
        self.split = max_messages_per_file
        self.topics: list[tuple[str, str, bool]] = []
        self.part_paths: list[Path] = []
        self.in_part = 0
        self.writer = self._open_part()
        self.conns: dict[str, Connection] = {}

    def _open_part(self) -> Bag2Writer:
        if self.split is None:
            part = self.path
        else:
            part = self.path.parent / f"{self.path.name}_{len(self.part_paths)}"
            self.part_paths.append(part)
        writer = Bag2Writer(part, version=_ROS2_VERSION, storage_plugin=self.plugin)
        writer.open()
        self.conns = {}
        for topic, msgtype, latching in self.topics:
            self.conns[topic] = self._connect(writer, topic, msgtype, latching)
        self.in_part = 0
        return writer

    def add_topic(self, topic: str, msgtype: str, latching: bool) -> None:
        self.topics.append((topic, msgtype, latching))
        self.conns[topic] = self._connect(self.writer, topic, msgtype, latching)

    def _connect(self, writer: Bag2Writer, topic: str, msgtype: str, latching: bool) -> Connection:
        # A latched topic (ROS1's notion) is offered transient_local, as tf2's static broadcaster
        # does: 'ros2 bag play' republishes with the recorded QoS, and tf2's static listener
        # (transient_local) never receives a volatile /tf_static. Others record no profile
        # (rosbag2 then plays its default, as before).
        qos = (_LATCHED_QOS,) if latching else ()
        return writer.add_connection(topic, msgtype, typestore=self.store, offered_qos_profiles=qos)

    def write(self, topic: str, stamp_ns: int, data: bytes | memoryview) -> None:
        if self.split is not None and self.in_part >= self.split:
            self.writer.close()
            self.writer = self._open_part()
        self.writer.write(self.conns[topic], stamp_ns, data)
        self.in_part += 1

    def close(self) -> None:
        self.writer.close()
        if self.split is None:
            return
        self.path.mkdir()
        infos: list[dict[str, Any]] = []
        for part in self.part_paths:
            meta = yaml.safe_load((part / "metadata.yaml").read_text(encoding="utf-8"))
            infos.append(meta["rosbag2_bagfile_information"])
            for name in meta["rosbag2_bagfile_information"]["relative_file_paths"]:
                shutil.move(part / name, self.path / name)
            shutil.rmtree(part)
        merged = dict(infos[0])
        files = [f for info in infos for f in info["files"]]
        starts = [f["starting_time"]["nanoseconds_since_epoch"] for f in files if f["message_count"]]
        ends = [
            f["starting_time"]["nanoseconds_since_epoch"] + f["duration"]["nanoseconds"]
            for f in files
            if f["message_count"]
        ]
        start = min(starts) if starts else infos[0]["starting_time"]["nanoseconds_since_epoch"]
        merged["relative_file_paths"] = [p for info in infos for p in info["relative_file_paths"]]
        merged["files"] = files
        merged["message_count"] = sum(info["message_count"] for info in infos)
        merged["starting_time"] = {"nanoseconds_since_epoch": start}
        merged["duration"] = {"nanoseconds": (max(ends) - start) if ends else 0}
        counts: dict[str, int] = {}
        for info in infos:
            for t in info["topics_with_message_count"]:
                name = t["topic_metadata"]["name"]
                counts[name] = counts.get(name, 0) + t["message_count"]
        merged["topics_with_message_count"] = [
            {**t, "message_count": counts[t["topic_metadata"]["name"]]}
            for t in infos[-1]["topics_with_message_count"]
        ]
        text = yaml.safe_dump({"rosbag2_bagfile_information": merged}, sort_keys=False)
        (self.path / "metadata.yaml").write_text(text, encoding="utf-8")

    def abort(self) -> None:
        self.writer.abort()


class _McapRos2Backend(_Ros2Backend):
    """Standalone ``ros2``-profile MCAP: the data file of a rosbag2 MCAP folder, moved out."""

    def __init__(self, path: Path, store: Typestore) -> None:
        self.target = path
        scratch = path.parent / f"{path.stem}_bag"
        super().__init__(scratch, store, StoragePlugin.MCAP, None)

    def close(self) -> None:
        super().close()
        shutil.move(self.path / f"{self.path.name}.mcap", self.target)
        shutil.rmtree(self.path)


class _McapRos1Backend(_Backend):
    def __init__(self, path: Path, store: Typestore, compression: str | None) -> None:
        self.store = store
        self.file = path.open("xb")
        comp = {
            None: CompressionType.NONE,
            "none": CompressionType.NONE,
            "zstd": CompressionType.ZSTD,
            "lz4": CompressionType.LZ4,
        }[compression]
        self.writer = McapWriter(self.file, compression=comp)
        self.writer.start(profile="ros1", library=_LIBRARY)
        self.schemas: dict[str, int] = {}
        self.channels: dict[str, int] = {}
        self.seq: dict[str, int] = {}

    def add_topic(self, topic: str, msgtype: str, latching: bool) -> None:
        if msgtype not in self.schemas:
            msgdef, _md5 = self.store.generate_msgdef(msgtype, ros_version=1)
            self.schemas[msgtype] = self.writer.register_schema(
                name=ros1_name(msgtype), encoding="ros1msg", data=msgdef.encode()
            )
        _msgdef, md5 = self.store.generate_msgdef(msgtype, ros_version=1)
        self.channels[topic] = self.writer.register_channel(
            topic=topic,
            message_encoding="ros1",
            schema_id=self.schemas[msgtype],
            metadata={"md5sum": md5, "callerid": "/tagloc", "latching": str(int(latching))},
        )
        self.seq[topic] = 0

    def write(self, topic: str, stamp_ns: int, data: bytes | memoryview) -> None:
        self.writer.add_message(
            self.channels[topic], stamp_ns, bytes(data), stamp_ns, sequence=self.seq[topic]
        )
        self.seq[topic] += 1

    def close(self) -> None:
        self.writer.finish()
        self.file.close()

    def abort(self) -> None:
        self.file.close()


class LogWriter:
    """Context manager writing one log; see the module docstring for the formats.

    ``compression``: ``"bz2"``/``"lz4"`` for ``ros1`` chunks, ``"zstd"``/``"lz4"``/``"none"``
    for ``mcap-ros1`` chunks (default zstd); not supported for the rosbag2 formats.
    ``max_messages_per_file``: split a ``ros2-*`` bag into files of that many messages.
    """

    def __init__(
        self,
        path: Path | str,
        fmt: str,
        *,
        compression: str | None = None,
        max_messages_per_file: int | None = None,
    ) -> None:
        if fmt not in WRITE_FORMATS:
            raise LogError(f"unknown log format {fmt!r}; expected one of {sorted(WRITE_FORMATS)}")
        allowed = {"ros1": {None, "bz2", "lz4"}, "mcap-ros1": {None, "none", "zstd", "lz4"}}
        if compression not in allowed.get(fmt, {None}):
            raise LogError(
                f"compression {compression!r} not available for format {fmt!r}; "
                f"expected one of {sorted(str(c) for c in allowed.get(fmt, {None}))}"
            )
        if max_messages_per_file is not None:
            if fmt not in {"ros2-sqlite3", "ros2-mcap"}:
                raise LogError(f"max_messages_per_file needs a ros2-* format, not {fmt!r}")
            if max_messages_per_file < 1:
                raise LogError(f"max_messages_per_file must be >= 1, got {max_messages_per_file}")
        self.path = Path(path)
        self.fmt = fmt
        self.store = typestore_for(fmt)
        self.compression = compression
        self.max_messages_per_file = max_messages_per_file
        self.topics: dict[str, str] = {}
        self._atomic: Any = None
        self._backend: _Backend | None = None

    def __enter__(self) -> LogWriter:
        self._atomic = io_utils.atomic_path(self.path, directory=self.fmt.startswith("ros2-"))
        tmp: Path = self._atomic.__enter__()
        try:
            if self.fmt == "ros1":
                self._backend = _Ros1Backend(tmp, self.store, self.compression)
            elif self.fmt == "ros2-sqlite3":
                self._backend = _Ros2Backend(
                    tmp, self.store, StoragePlugin.SQLITE3, self.max_messages_per_file
                )
            elif self.fmt == "ros2-mcap":
                self._backend = _Ros2Backend(tmp, self.store, StoragePlugin.MCAP, self.max_messages_per_file)
            elif self.fmt == "mcap":
                self._backend = _McapRos2Backend(tmp, self.store)
            else:
                self._backend = _McapRos1Backend(tmp, self.store, self.compression)
        except BaseException as exc:
            self._atomic.__exit__(type(exc), exc, exc.__traceback__)
            raise
        return self

    def add_topic(self, topic: str, msgtype: str, *, latching: bool = False) -> None:
        """Declare ``topic`` with ``msgtype`` (ROS1 or ROS2 spelling) before writing to it."""
        backend = self._require_open()
        name = ros2_name(msgtype)
        if topic in self.topics:
            raise LogError(f"topic {topic!r} already added to {str(self.path)!r}")
        if name not in self.store.types:
            raise LogError(
                f"message type {msgtype!r} of topic {topic!r} unknown to the "
                f"{'ROS1' if self.fmt in ROS1_FORMATS else 'ROS2'} typestore"
            )
        backend.add_topic(topic, name, latching)
        self.topics[topic] = name

    def write(self, topic: str, stamp_ns: int, msg: object) -> None:
        """Append ``msg`` on ``topic`` with record time ``stamp_ns`` (int nanoseconds)."""
        backend = self._require_open()
        msgtype = self.topics.get(topic)
        if msgtype is None:
            raise LogError(f"topic {topic!r} not added to {str(self.path)!r}; added: {sorted(self.topics)}")
        have = getattr(msg, "__msgtype__", type(msg).__name__)
        if have != msgtype:
            raise LogError(f"message for topic {topic!r} is {have!r}, expected {msgtype!r}")
        if not isinstance(stamp_ns, int) or stamp_ns < 0:
            raise LogError(f"record stamp for topic {topic!r} must be an int >= 0, got {stamp_ns!r}")
        if self.fmt in ROS1_FORMATS:
            data = self.store.serialize_ros1(msg, msgtype)
        else:
            data = self.store.serialize_cdr(msg, msgtype)
        backend.write(topic, stamp_ns, data)

    def _require_open(self) -> _Backend:
        if self._backend is None:
            raise LogError(f"log writer for {str(self.path)!r} is not open (use a with block)")
        return self._backend

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        backend, self._backend = self._backend, None
        assert backend is not None and self._atomic is not None
        if exc_type is None:
            try:
                backend.close()
            except BaseException as close_exc:
                try:
                    backend.abort()
                finally:
                    self._atomic.__exit__(type(close_exc), close_exc, close_exc.__traceback__)
                raise
            self._atomic.__exit__(None, None, None)
        else:
            try:
                backend.abort()
            finally:
                self._atomic.__exit__(exc_type, exc, tb)
