"""The rosbags backend: ROS1 ``.bag``, rosbag2 folders (sqlite3 or mcap storage, split or not),
a bare ``.db3`` and standalone ``.mcap`` with the ``ros2`` profile, through rosbags' low-level
readers.
"""

from __future__ import annotations

from collections.abc import Collection, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rosbags.interfaces import Connection, MessageDefinitionFormat
from rosbags.rosbag1 import Reader as Bag1Reader

if TYPE_CHECKING:
    from rosbags.rosbag2 import Reader as Bag2Reader

from tagloc_cli.errors import LogError
from tagloc_cli.logs.formats.base import Source, TopicInfo, why
from tagloc_cli.logs.formats.definitions import compose_store, parse_msgdef
from tagloc_cli.logs.typestores import ros1_typestore, ros2_name, ros2_typestore


class RosbagsSource(Source):
    def __init__(self, path: Path, fmt: str) -> None:
        self.path = path
        self.format = fmt
        ros1 = fmt == "ros1"
        if not ros1:
            # PERF: rosbag2's reader (and its storage plugins) imported for ROS2 logs only
            from rosbags.rosbag2 import Reader as Bag2Reader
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
                own.update(parse_msgdef(fmtname, c.msgdef.data, c.msgtype))
            except Exception as exc:  # rosbags' parsers raise several kinds on bad text
                raise LogError(
                    f"{path}: message definition of {c.msgtype!r} on topic {c.topic!r} "
                    f"cannot be parsed ({why(exc)})"
                ) from None
        self.store = compose_store(
            own,
            {c.msgtype for c in conns},
            ros1_typestore if ros1 else ros2_typestore,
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
