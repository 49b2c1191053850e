"""What a format backend gives the reader: its topics, its typestore and raw messages with record times.

Each backend (:mod:`.rosbags_source`, :mod:`.mcap_source`) is a :class:`Source`; the reader
(:mod:`tagloc_cli.logs.reader`) sees only this interface, whatever the format. Also here: the
repair tool each format's corrupt-log errors name, and the one-line form of a library's
exception that those errors quote.
"""

from __future__ import annotations

from collections.abc import Collection, Iterator
from dataclasses import dataclass
from typing import Any

from rosbags.typesys.store import Typestore

REPAIR = {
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


def why(exc: BaseException) -> str:
    """An exception as one short line (library messages can span many lines)."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    text = lines[0] if lines else ""
    if len(text) > 160:
        text = text[:157] + "..."
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


class Source:
    """A format backend: format name, typestore, topics, and raw messages in record-time order."""

    format: str
    store: Typestore
    topics: dict[str, TopicInfo]

    # PERF: the mcap backend hands the event loop the mcap library's own (schema, channel,
    # message) tuples (``mcap_items``), unpacked there rather than through one more generator
    # layer; the others give ``raw_conn``'s ``(conn, record_ns, data)``.
    mcap_items: bool = False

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

    def items(
        self, topics: Collection[str], start: int | None, stop: int | None
    ) -> Iterator[tuple[Any, Any, Any]]:
        """The stream the event loop reads: ``mcap_items`` says which kind of tuples."""
        return self.raw_conn(topics, start, stop)

    def close(self) -> None:
        raise NotImplementedError
