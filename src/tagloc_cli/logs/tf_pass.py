"""The TF pass: every transform of a log's tf and tf_static topics into a TfBuffer, read once,
and (on request) the raw messages of other topics kept for the events pass that follows.

PERF: raw bytes through the fast TF parser (:mod:`tagloc_cli.logs.fastmsg`; rosbags for any other
layout), every transform's 4x4 built in one vectorized call, added in the log's order (what
adding each message's transforms as decoded gave, bit for bit).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

from tagloc_cli.logs import events as ev
from tagloc_cli.logs.fastmsg import TF_NAMES, TfRow, standard_layout, tf_parser
from tagloc_cli.logs.fastodom import odom_arrays_ros1
from tagloc_cli.logs.tf import TfBuffer

#: The most raw message bytes the TF pass keeps for the events pass (LogReader.keep_for_events).
KEEP_BUDGET_BYTES = 256 * 2**20

Kept = tuple[frozenset[str], list[tuple[Any, Any, Any]]]


class _Conn:
    """What the events loop reads of a kept message's connection: its topic."""

    __slots__ = ("topic",)

    def __init__(self, topic: str) -> None:
        self.topic = topic


def tf_row_readers(reader: Any, topics: Iterable[str]) -> dict[str, Callable[[Any], list[TfRow]]]:
    """Per TF topic, raw message bytes -> its transforms as :data:`TfRow` s: the fast parser where
    the log's typestore has the standard layout, rosbags' decoder for any message it refuses."""
    store = reader._src.store

    def rows_of(topic: str) -> Callable[[Any], list[TfRow]]:
        encoding = reader.topics[topic].encoding
        parse = tf_parser(encoding) if standard_layout(store, encoding, TF_NAMES) else None

        def rows(raw: Any) -> list[TfRow]:
            got = parse(raw) if parse is not None else None
            return ev.tf_rows(reader.decoder(topic)(raw)) if got is None else got

        return rows

    return {t: rows_of(t) for t in topics}


def read_tf(reader: Any, keep: set[str]) -> tuple[TfBuffer, Kept | None]:
    """``reader``'s TF, and the raw messages of the topics ``keep`` (None when there were none to
    keep, or more than :data:`KEEP_BUDGET_BYTES` of them)."""
    topics = {reader.roles[r]: r for r in ("tf", "tf_static") if r in reader.roles}
    for topic in topics:
        reader._require_definition(topic)
    readers = tf_row_readers(reader, topics)
    keep = {t for t in keep if t not in topics}
    kept: list[tuple[Any, int, Any]] | None = []
    size, conns = 0, {t: _Conn(t) for t in keep}
    rows: list[tuple[bool, int, str, str]] = []
    values: list[TfRow] = []
    for topic, t_rec, raw in reader._raw([*topics, *keep], None, None):
        if topic in conns:
            if kept is not None:
                size += len(raw)
                if size > KEEP_BUDGET_BYTES:  # too big to hold: events() reads the log again
                    kept = None
                else:
                    kept.append((conns[topic], t_rec, raw))
            continue
        got = readers[topic](raw)
        static = topics[topic] == "tf_static"
        for r in got:
            rows.append((static, r[0] or t_rec, ev.frame(r[1]), ev.frame(r[2])))
        values += got
    buf = TfBuffer()
    mats = ev.tf_matrices(values)
    for (static, stamp, parent, child), m in zip(rows, mats, strict=True):
        buf.add(parent, child, stamp, m, static)
    return buf, (frozenset(keep), kept) if keep and kept is not None else None


# PERF: a replay reads a kept topic up to three times (its first event for a frame name, the update
# forecast or the detections read-ahead, the loop); what it parses to is worked out once per
# reader (``LogReader._kept_memo``) and shared by the passes.


def kept_odom_arrays(reader: Any, topic: str) -> Any:
    """:func:`~tagloc_cli.logs.fastodom.odom_arrays_ros1` of ``topic``'s kept messages, built once
    per reader (None: none kept, or they do not parse at once). Read-only: every pass's events
    hold rows of them."""
    key = ("odom", topic)
    if key not in reader._kept_memo:
        raws = reader.kept_raw(topic)
        found = None if raws is None else odom_arrays_ros1(raws)
        for a in found or ():
            if hasattr(a, "setflags"):
                a.setflags(write=False)
        reader._kept_memo[key] = found
    return reader._kept_memo[key]


def kept_parser(reader: Any, topic: str, parse: Callable[[Any], Any]) -> Callable[[Any], Any]:
    """A parser of ``topic``'s kept messages that gives what ``parse`` gives each, each parsed once
    per reader. It ignores its argument: the events loop calls it once per message of the topic,
    in the kept order. The parsed events are frozen, so the passes share them."""
    key = ("parsed", topic)
    got = reader._kept_memo.get(key)
    if got is None:
        got = reader._kept_memo[key] = [parse(raw) for raw in reader.kept_raw(topic) or []]
    step = iter(got).__next__

    def next_parsed(_raw: Any) -> Any:
        return step()

    return next_parsed
