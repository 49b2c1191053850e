"""The header pass of a log: per topic, header stamps (first, last), frames, counts, record
times, and the stamp anomalies counted into the reader's stats (``LogReader.scan_topics``).

Only the header of each message is read (:func:`tagloc_cli.logs.fastscan.peek_header`), except
for TF messages, whose frames are their transforms' parents and children (their stamps and frames
only, as the TF pass's parser reads them: no transform is built).
"""

from __future__ import annotations

import struct
from collections.abc import Iterable
from typing import Any

from tagloc_cli.errors import LogError
from tagloc_cli.logs import events as ev
from tagloc_cli.logs.fastscan import header_first, peek_header
from tagloc_cli.logs.formats.base import TopicInfo
from tagloc_cli.logs.roles import ROLE_TYPES
from tagloc_cli.logs.tf import edge_backwards
from tagloc_cli.logs.tf_pass import tf_row_readers


def scan_topics(reader: Any, topics: Iterable[str] | None = None) -> dict[str, TopicInfo]:
    """One pass over ``topics`` (default all decodable): header stamps, frames, counts.

    Only the header of each message is parsed (no full deserialization), except for TF
    messages, whose frames are their transforms' parents and children. Also counts the
    stamp/record mismatches (not on the tf_static role's topic) and backward stamps into
    ``stats``.
    """
    names = [t for t, i in reader.topics.items() if i.has_definition] if topics is None else list(topics)
    store = reader._src.store
    headered = {t: header_first(store, reader.topics[t].msgtype) for t in names}
    tf_types = ROLE_TYPES["tf"]
    tf_rows = tf_row_readers(reader, [t for t in names
                                      if not headered[t] and reader.topics[t].msgtype in tf_types])
    frames: dict[str, set[str]] = {t: set() for t in names}
    counts = dict.fromkeys(names, 0)
    first: dict[str, int] = {}
    last: dict[str, int] = {}
    prev: dict[str, int] = {}
    prev_edge: dict[tuple[str, str, str], int] = {}
    rec_first: dict[str, int] = {}
    rec_last: dict[str, int] = {}
    stats = reader.stats
    # A latched static TF is published once at start-up and recorded whenever the recorder
    # subscribed: its stamps lag the record time by design, not a clock problem (D17).
    static_tf = reader.roles.get("tf_static")
    for topic, t_rec, raw in reader._raw(names, None, None):
        info = reader.topics[topic]
        counts[topic] += 1
        rec_first.setdefault(topic, t_rec)
        rec_last[topic] = t_rec
        stamp = t_rec
        if headered[topic]:
            try:
                stamp, fid = peek_header(raw, info.encoding)
            except (struct.error, IndexError):
                raise LogError(
                    f"{str(reader.path)!r} topic {topic!r}: corrupt message at record time "
                    f"{t_rec} ns (header unreadable)"
                ) from None
            frames[topic].add(ev.frame(fid))
            stamp = stamp or t_rec
        elif info.msgtype in tf_types:
            tfs = [(r[0], ev.frame(r[1]), ev.frame(r[2]), None) for r in tf_rows[topic](raw)]
            frames[topic].update(p for _s, p, _c, _m in tfs)
            stamp = max((s for s, _p, _c, _m in tfs), default=0) or t_rec
            # Several publishers interleave on /tf: order is per edge, not per topic.
            if edge_backwards(prev_edge, topic, tfs) is not None:
                stats.count(stats.backwards, topic)
        if headered[topic] or info.msgtype in tf_types:
            if abs(stamp - t_rec) > reader.mismatch_threshold_ns and topic != static_tf:
                stats.count(stats.stamp_mismatch, topic)
            if headered[topic] and topic in prev and stamp < prev[topic]:
                stats.count(stats.backwards, topic)
        prev[topic] = stamp
        first[topic] = min(first.get(topic, stamp), stamp)
        last[topic] = max(last.get(topic, stamp), stamp)
    for t in names:
        info = reader.topics[t]
        info.count = counts[t]
        info.has_header = headered[t]
        info.first_stamp_ns = first.get(t)
        info.last_stamp_ns = last.get(t)
        info.first_record_ns = rec_first.get(t)
        info.last_record_ns = rec_last.get(t)
        info.frame_ids = tuple(sorted(frames[t]))
    return {t: reader.topics[t] for t in names}
