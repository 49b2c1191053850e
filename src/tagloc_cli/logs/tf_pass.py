"""The TF pass: every transform of a log's tf and tf_static topics into a TfBuffer, read once,
and (on request) the raw messages of other topics kept for the events pass that follows.

PERF: raw bytes through the fast TF parser (:mod:`tagloc_cli.logs.fastmsg`; rosbags for any other
layout), every transform's 4x4 built in one vectorized call, added in the log's order (what
adding each message's transforms as decoded gave, bit for bit).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

from tagloc_cli.logs import events as ev
from tagloc_cli.logs.fastmsg import TF_NAMES, TfRow, standard_layout, tf_parser
from tagloc_cli.logs.fastodom import fixed_rows_ros1, odom_arrays_ros1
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

    def parse(topic: str, t_rec: int, raw: Any) -> None:
        got = readers[topic](raw)
        static = topics[topic] == "tf_static"
        for r in got:
            rows.append((static, r[0] or t_rec, ev.frame(r[1]), ev.frame(r[2])))
        values.extend(got)

    # the TF messages, held for the one-edge path (None: it cannot apply, or over the budget:
    # each parsed as read)
    dynamic = next((t for t, r in topics.items() if r == "tf"), None)
    one_edge = dynamic is not None and reader.topics[dynamic].encoding == "ros1" and \
        standard_layout(reader._src.store, "ros1", TF_NAMES)
    held: list[tuple[str, int, Any]] | None = [] if one_edge else None
    held_size = 0
    for topic, t_rec, raw in reader._raw([*topics, *keep], None, None):
        if topic in conns:
            if kept is not None:
                size += len(raw)
                if size > KEEP_BUDGET_BYTES:  # too big to hold: events() reads the log again
                    kept = None
                else:
                    kept.append((conns[topic], t_rec, raw))
            continue
        if held is None:
            parse(topic, t_rec, raw)
            continue
        held.append((topic, t_rec, raw))
        held_size += len(raw)
        if held_size > KEEP_BUDGET_BYTES:
            for m in held:
                parse(*m)
            held = None
    edge = None
    if held:
        edge = one_edge_ros1([m for m in held if m[0] == dynamic])
        for m in held:
            if edge is None or m[0] != dynamic:
                parse(*m)
        if edge is not None and any(c.lstrip("/") == edge[1].lstrip("/") for _s, _t, _p, c in rows):
            # the edge's child has transforms on tf_static too: their order decides, so each
            # message is added as read
            edge = None
            rows.clear()
            values.clear()
            for m in held:
                parse(*m)
    buf = TfBuffer()
    mats = ev.tf_matrices(values)
    for (static, stamp, parent, child), m in zip(rows, mats, strict=True):
        buf.add(parent, child, stamp, m, static)
    if edge is not None:
        buf.add_samples(*edge)
    return buf, (frozenset(keep), kept) if keep and kept is not None else None


_ONE = (1).to_bytes(4, "little")  # a TFMessage of one transform: its count, then the transform


def one_edge_ros1(msgs: list[tuple[str, int, Any]]) -> tuple[str, str, list[int], np.ndarray] | None:
    """A ROS1 tf topic's ``(topic, record_ns, raw)`` messages as one edge's samples at once:
    ``(parent, child, stamps, T (N, 4, 4))``, what adding each message's transform gives (a zero
    header stamp: the record time), or None unless every message holds one transform of the
    same frames, with one length (then each is read as before).

    PERF: a robot's /tf is mostly one driver's odom -> base_link at 20-50 Hz (a simulated log's
    always is): parsing it message by message, and adding each sample, was a third of the TF
    pass on top of rosbags' own read (~20 ms of cl_det's 2 412 messages)."""
    rows = fixed_rows_ros1([m[2] for m in msgs], _ONE, 7)
    if rows is None:
        return None
    stamps, parent, child, v = rows
    if parent.lstrip("/") == child.lstrip("/"):
        return None  # refused as each message is
    stamps = np.where(stamps == 0, np.array([m[1] for m in msgs], dtype=np.int64), stamps)
    try:
        mats = ev.tf_matrices_of(v)
    except ValueError:  # a zero-length quaternion: as each message is
        return None
    return parent, child, stamps.tolist(), mats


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


def kept_parser(reader: Any, topic: str, parse: Callable[[Any], Any],
                freeze: Callable[[Any], None],
                make_many: Callable[[], Callable[[list[Any]], list[Any]] | None] | None = None
                ) -> Callable[[Any], Any]:
    """A parser of ``topic``'s kept messages that gives what ``parse`` gives each, each parsed once
    per reader. It ignores its argument: the events loop calls it once per message of the topic,
    in the kept order. The parsed events are frozen and ``freeze`` makes their arrays read-only,
    so the passes share them. ``make_many``: the maker of ``parse`` of a list of messages at once
    (the same results), called only when the memo misses (a reader's later passes build nothing);
    used when it gives one."""
    key = ("parsed", topic)
    got = reader._kept_memo.get(key)
    if got is None:
        raws = reader.kept_raw(topic) or []
        parse_many = make_many() if make_many is not None else None
        got = reader._kept_memo[key] = parse_many(raws) if parse_many is not None else [parse(raw) for raw in raws]
        for fields in got:
            freeze(fields)
    step = iter(got).__next__

    def next_parsed(_raw: Any) -> Any:
        return step()

    return next_parsed
