"""Open any supported ROS log and stream typed events in header-stamp order.

See :mod:`tagloc_cli.logs` for the formats, the ordering guarantee and the corrupt-log policy.

This is the format-neutral part: :class:`LogReader` (topics and roles, decoders, the event
stream merged by header stamp through the reorder window, TF, the header pass, stats) over a
format backend from :mod:`tagloc_cli.logs.formats` (which picks and opens it); the LaserScan and
Header fast paths are in :mod:`tagloc_cli.logs.fastscan`.
"""

from __future__ import annotations

import functools
import heapq
from collections.abc import Callable, Collection, Iterable, Iterator
from pathlib import Path
from types import TracebackType
from typing import Any

from tagloc_cli.errors import LogError
from tagloc_cli.logs import events as ev
from tagloc_cli.logs import tf_pass
from tagloc_cli.logs.fastdet import detections_batch_parser, detections_parser, freeze_fields, layout_names
from tagloc_cli.logs.fastdet import event_from_fields as det_event_from_fields
from tagloc_cli.logs.fastmsg import ODOM_NAMES, odom_parser, standard_layout
from tagloc_cli.logs.fastodom import odom_topic_from_arrays
from tagloc_cli.logs.fastscan import SCAN_NAMES, scan_parser
from tagloc_cli.logs.formats.base import REPAIR, Source, TopicInfo, why
from tagloc_cli.logs.formats.definitions import Decoder, make_decoder
from tagloc_cli.logs.formats.detect import open_source
from tagloc_cli.logs.reader_stats import ReaderStats
from tagloc_cli.logs.roles import ROLE_OPTIONS, ROLE_TYPES, ROLES, detect_roles
from tagloc_cli.logs.tf import TfBuffer, edge_backwards
from tagloc_cli.logs.tf_pass import kept_odom_arrays, kept_parser

__all__ = ["LogReader", "ReaderStats", "TopicInfo", "open_log"]

DEFAULT_REORDER_WINDOW_NS = 500_000_000
DEFAULT_MAX_REORDER_WINDOW_NS = 5_000_000_000
DEFAULT_MISMATCH_NS = 500_000_000
# Record-time margin around [start_ns, end_ns) when reading a header-stamp range.
_RANGE_MARGIN_NS = 10_000_000_000


def open_log(
    path: Path | str,
    *,
    topics: dict[str, str] | None = None,
    mismatch_threshold_ns: int = DEFAULT_MISMATCH_NS,
) -> LogReader:
    """Open a log; ``topics`` chooses topics for roles (``{"scan": "/front/scan"}``)."""
    path = Path(path)
    source = open_source(path)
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
    "image": 6, "detections": 6,
}

_CONVERT: dict[str, Callable[[Any, str, int], ev.Event]] = {
    "odom": ev.odom_event,
    "ground_truth": ev.ground_truth_event,
    "image": ev.image_event,
    "camera_info": ev.camera_info_event, "detections": ev.detections_event,
}
# the roles whose nav_msgs/Odometry messages the Odometry byte parser reads, and their events
_ODOM_EVENT: dict[str, Callable[[str, int, Any], ev.Event]] = {
    "odom": ev.odom_event_from_fields, "ground_truth": ev.ground_truth_event_from_fields}


class LogReader:
    """An open log. Use :func:`open_log`; close it (or use ``with``)."""

    def __init__(
        self, path: Path, source: Source, chosen: dict[str, str], mismatch_threshold_ns: int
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
        # Raw messages kept from the TF pass for a later events() pass (keep_for_events)
        self._keep: set[str] = set()
        self._stash: tuple[frozenset[str], list[tuple[Any, Any, Any]]] | None = None
        # what kept topics parse to, for every later pass (tf_pass.kept_odom_arrays, kept_parser)
        self._kept_memo: dict[tuple[str, str], Any] = {}
        for role, topic in chosen.items():
            self._check_choice(role, topic)
        self.chosen = dict(chosen)
        self._detect()

    # ------------------------------------------------------------------ topics and roles

    def _detect(self) -> None:
        known = {t: i.msgtype for t, i in self.topics.items() if i.has_definition}
        self.roles, self.ambiguous = detect_roles(known, self.chosen)

    def choose(self, role: str, topic: str) -> None:
        """Choose ``topic`` for ``role`` as ``open_log(topics=...)`` does (checked the same way;
        the other roles detected again), before any pass over the messages (a replay's
        parameters file naming the scan topic: no second open of the log)."""
        self._check_choice(role, topic)
        self.chosen[role] = topic
        self._detect()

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
            dec = make_decoder(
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
            f"({why(exc)}; try '{REPAIR.get(self.format, 'a repair tool')}')"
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

    def _warn_backwards(self, topic: str, p: int, stamp: int, what: str = "header stamps") -> None:
        stats = self.stats
        stats.count(stats.backwards, topic)
        stats.warn_once("backwards", topic, f"topic {topic!r}: {what} go backwards ({p} -> {stamp} ns)")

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
        # Odometry likewise (fastmsg), and ground truth of that type. Each fast topic: its
        # parser, tie order and event builder.
        angles = self._angles
        scan_from_fields = ev.scan_event_from_fields

        def scan_event(topic: str, stamp: int, f: Any) -> ev.Event:
            return scan_from_fields(topic, stamp, f[1], f[2], f[3], f[4], f[5], f[6], angles, f[7], f[8], f[9])

        fast: dict[str, tuple[Callable[[Any], Any], int, Callable[[str, int, Any], ev.Event]]] = {}
        for topic, rs in by_topic.items():
            enc = self.topics[topic].encoding
            if rs == ["scan"] and standard_layout(self._src.store, enc, SCAN_NAMES):
                self._require_definition(topic)
                fast[topic] = (scan_parser(enc), _TIE_ORDER["scan"], scan_event)
            elif len(rs) == 1 and rs[0] in _ODOM_EVENT and self.topics[topic].msgtype == ODOM_NAMES[0] \
                    and standard_layout(self._src.store, enc, ODOM_NAMES):
                # odometry, or a ground truth recorded as nav_msgs/Odometry: one byte parser
                self._require_definition(topic)
                fast[topic] = (odom_parser(enc), _TIE_ORDER[rs[0]], _ODOM_EVENT[rs[0]])
            elif rs == ["detections"] and (parse := detections_parser(topic, self.topics[topic].msgtype, enc)) \
                    and standard_layout(self._src.store, enc, layout_names(self.topics[topic].msgtype)):
                self._require_definition(topic)
                fast[topic] = (parse, _TIE_ORDER["detections"], det_event_from_fields)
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
        prev_edge: dict[tuple[str, str, str], int] = {}
        push, pop = heapq.heappush, heapq.heappop
        # PERF: per topic, its roles with what the loop needs of each, worked out once.
        plan = {
            t: tuple((role, _TIE_ORDER[role], role in ("tf", "tf_static"), role == "tf_static") for role in rs)
            for t, rs in by_topic.items()
        }
        # PERF: the mcap library's (schema, channel, message) tuples are unpacked here rather
        # than through one more generator layer.
        mcap_items = self._src.mcap_items
        stash = self._stash
        it: Iterator[tuple[Any, Any, Any]]
        if stash is not None and start_ns is None and end_ns is None and set(by_topic) <= stash[0]:
            # PERF: the messages the TF pass kept (keep_for_events), in the order read
            mcap_items = False
            it = (m for m in stash[1] if m[0].topic in by_topic)
            for topic in [t for t in fast if by_topic[t] == ["odom"]]:  # PERF: one topic at once
                found = kept_odom_arrays(self, topic)
                if found is not None:
                    bulk = odom_topic_from_arrays(found)
                    fast[topic] = (bulk[0], fast[topic][1], bulk[1])
            for topic in [t for t in fast if by_topic[t] == ["detections"]]:
                info = self.topics[topic]  # (the batch parser made only if the memo misses)
                many = functools.partial(detections_batch_parser, topic, info.msgtype, info.encoding)
                fast[topic] = (kept_parser(self, topic, fast[topic][0], freeze_fields, many), *fast[topic][1:])
        else:
            it = self._src.items(list(by_topic), rec_start, rec_stop)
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
            quick = fast.get(topic)
            fields = quick[0](raw) if quick is not None else None
            if fields is not None:
                # PERF: a fast-parsed scan or odometry (its topic has that one role), without
                # the per-role loop below; the same checks in the same order.
                stamp = fields[0]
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
                    push(heap, (stamp, quick[1], seq, quick[2](topic, stamp, fields)))  # type: ignore[index]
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
                    if tf:
                        back = edge_backwards(prev_edge, topic, tfs)
                        if back is not None:
                            self._warn_backwards(topic, back[1], back[2], f"stamps of TF edge {back[0]}")
                    else:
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
            self._tf, self._stash = tf_pass.read_tf(self, self._keep)  # (looked up: tests spy on it)
        self._tf.tolerance_ns = int(tolerance_ns)
        return self._tf

    def keep_for_events(self, roles: Iterable[str]) -> None:
        """Ask the TF pass (:meth:`tf_buffer`, before it runs) to keep the raw messages of
        ``roles`` (those present) for a later :meth:`events` over a subset of them.

        PERF: a replay reads the log twice, TF first (every scan needs it), then its events; in a
        ROS1 bag with compressed chunks each pass decompresses every chunk (bz2: most of the
        read time). Kept up to ``tf_pass.KEEP_BUDGET_BYTES``; beyond, events() reads the log.
        Only ROS1 bags: rosbags orders their messages by (record time, position in the file),
        so a subset of one pass is in the order a pass over the subset gives."""
        if self.format == "ros1" and self._tf is None:
            self._keep = {self.roles[r] for r in roles if r in self.roles}

    def kept_raw(self, topic: str) -> list[Any] | None:
        """The raw messages of ``topic`` the TF pass kept (:meth:`keep_for_events`), in the order
        read; None when it kept none of that topic (not asked, not ROS1, or over the budget)."""
        if self._stash is None or topic not in self._stash[0]:
            return None
        return [m[2] for m in self._stash[1] if m[0].topic == topic]

    # ------------------------------------------------------------------ one pass over headers

    def scan_topics(self, topics: Iterable[str] | None = None) -> dict[str, TopicInfo]:
        """One pass over ``topics`` (default all decodable): header stamps, frames, counts
        (:func:`tagloc_cli.logs.header_pass.scan_topics`)."""
        from tagloc_cli.logs.header_pass import scan_topics

        return scan_topics(self, topics)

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
