"""The mcap backend: standalone ``.mcap`` read with the mcap library's reader.

Used for every standalone ``.mcap`` except a ``ros2``-profile one named ``*.mcap`` (rosbags'
reader takes that): the ``ros1`` profile (``ros1msg`` schemas, ``ros1`` encoding; channels with
``cdr`` encoding are read too). Reads files with or without a summary section (a streamed
file is read once to find channels and counts).
"""

from __future__ import annotations

from collections.abc import Collection, Iterator
from pathlib import Path
from typing import IO, Any

from mcap.reader import NonSeekingReader, make_reader

from tagloc_cli.errors import LogError
from tagloc_cli.logs.formats.base import Source, TopicInfo, why
from tagloc_cli.logs.formats.definitions import compose_store, parse_msgdef
from tagloc_cli.logs.typestores import ros1_typestore, ros2_name, ros2_typestore


class McapSource(Source):
    mcap_items = True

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
                own.update(parse_msgdef(kind, bytes(sch.data).decode(), msgtype))
            except Exception as exc:  # rosbags' parsers raise several kinds on bad text
                raise LogError(
                    f"{path}: schema {sch.name!r} of channel {cid} ({ch.topic!r}) cannot be "
                    f"parsed ({why(exc)})"
                ) from None
        self.store = compose_store(
            own,
            {t for t in types.values() if t},
            ros1_typestore if ros1 else ros2_typestore,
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

    def items(
        self, topics: Collection[str], start: int | None, stop: int | None
    ) -> Iterator[tuple[Any, Any, Any]]:
        return self.iter_native(topics, start, stop)

    def raw_conn(
        self, topics: Collection[str], start: int | None, stop: int | None
    ) -> Iterator[tuple[Any, int, bytes | memoryview]]:
        for _schema, channel, message in self.iter_native(topics, start, stop):
            yield channel, message.log_time, message.data

    def close(self) -> None:
        self.file.close()
