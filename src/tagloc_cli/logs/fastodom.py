"""A whole ROS1 Odometry topic's kept messages turned into events at once (the events pass's
largest per-message cost after the scans).

PERF: a replay's events pass reads every odometry message (20-50 Hz, several per scan): the byte
parser (:func:`tagloc_cli.logs.fastmsg.odom_parser`) plus the event's four small arrays cost
~14 us a message, 0.034 s of cl_det's 2 412. When the TF pass kept the topic's raw messages
(``LogReader.keep_for_events``, ROS1 bags) and they all have one length and the same frame names
(the usual case: one driver, fixed frames), their fields are read as columns of one byte array and
the poses, 4x4s, twists and covariances computed as arrays, with the operations of
:func:`tagloc_cli.logs.events.se3_scalar` in the same order (elementwise IEEE operations, and
numpy's arctan2 as the per-message path uses: the same bits, tests compare both). Each event then
holds rows of those arrays. Any message that does not fit returns None for the whole topic, and
the topic is read message by message as before.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from tagloc_cli import geometry
from tagloc_cli.logs.events import OdomEvent, frame, tf_matrices_of

_HEAD = 16  # seq, sec, nsec, frame_id's length
_N_VALUES = 85  # pose, its covariance, twist, its covariance (float64)


def odom_topic_ros1(raws: Sequence[Any]) -> tuple[Callable[[Any], Any], Callable[[str, int, Any], OdomEvent]] | None:
    """For the raw ROS1 messages of one nav_msgs/Odometry topic, in the order the events loop meets
    them: a parser that returns the next message's ``(stamp_ns, index)`` (it ignores its argument:
    it is called once per message, in that order) and the builder of message ``index``'s event
    (the same as :func:`tagloc_cli.logs.events.odom_event_from_fields` of its fields). None when
    the messages are not all alike (lengths, frame names) or not the standard layout."""
    found = odom_arrays_ros1(raws)
    return None if found is None else odom_topic_from_arrays(found)


def odom_topic_from_arrays(found: tuple[np.ndarray, str, str, np.ndarray, np.ndarray, np.ndarray, np.ndarray]
                           ) -> tuple[Callable[[Any], Any], Callable[[str, int, Any], OdomEvent]]:
    """:func:`odom_topic_ros1`'s parser and builder from :func:`odom_arrays_ros1`'s arrays (a
    reader builds them once per kept topic: ``tf_pass.kept_odom_arrays``)."""
    stamps, fid, child, poses, mats, twists, covs = found
    stamp_list = stamps.tolist()
    counter = iter(range(len(stamp_list)))

    def parse(_raw: Any) -> tuple[int, int]:
        k = next(counter)
        return stamp_list[k], k

    def build(topic: str, stamp_ns: int, fields: tuple[int, int]) -> OdomEvent:
        k = fields[1]
        return OdomEvent(stamp_ns, topic, fid, child, poses[k], mats[k], twists[k], covs[k])

    return parse, build


def odom_arrays_ros1(raws: Sequence[Any]) -> tuple[np.ndarray, str, str, np.ndarray, np.ndarray,
                                                   np.ndarray, np.ndarray] | None:
    """The messages' header stamps (N,) int64, frame and child frame, poses (N, 3), 4x4s, twists
    (N, 3) and covariances (N, 6, 6), in the messages' order (None: see :func:`odom_topic_ros1`)."""
    rows = fixed_rows_ros1(raws, b"", _N_VALUES)
    if rows is None:
        return None
    stamps, fid, child, v = rows
    found = _arrays(v)
    return None if found is None else (stamps, fid, child, *found)


def fixed_rows_ros1(raws: Sequence[Any], prefix: bytes, n_values: int
                    ) -> tuple[np.ndarray, str, str, np.ndarray] | None:
    """Raw ROS1 messages laid out as ``prefix``, a std_msgs/Header, a child frame string and
    ``n_values`` float64 (an Odometry; a TFMessage of one transform after its count), read as
    columns of one byte array: header stamps (N,) int64, frame, child frame and the values
    ``(N, n_values)`` in native order. None unless there are two or more, all of one length, all
    starting with ``prefix``, with the same frame names (then each is read as before)."""
    if len(raws) < 2:
        return None
    size, o = len(raws[0]), len(prefix)
    head, tail = o + _HEAD, 8 * n_values
    if size < head + 4 + tail or any(len(r) != size for r in raws):
        return None
    rows = np.frombuffer(b"".join(bytes(r) for r in raws), dtype=np.uint8).reshape(len(raws), size)
    n1 = int(rows[0, o + 12:o + 16].view("<u4")[0])
    p = head + n1
    if p + 4 > size:
        return None
    n2 = int(rows[0, p:p + 4].view("<u4")[0])
    q = p + 4 + n2
    if q + tail != size or bytes(rows[0, :o]) != prefix or not (rows[:, :o] == rows[0, :o]).all() \
            or not (rows[:, o + 12:q] == rows[0, o + 12:q]).all():
        return None  # a different layout, or frame names that change between messages
    try:
        fid, child = frame(bytes(rows[0, head:p]).decode()), frame(bytes(rows[0, p + 4:q]).decode())
    except UnicodeDecodeError:
        return None
    stamps = (rows[:, o + 4:o + 8].copy().view("<i4")[:, 0].astype(np.int64) * 1_000_000_000
              + rows[:, o + 8:o + 12].copy().view("<u4")[:, 0].astype(np.int64))
    v = rows[:, q:].copy().view("<f8").astype(np.float64, copy=False)  # (N, n_values), native order
    return stamps, fid, child, v


def _arrays(v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """se3_scalar / pose_from_tq of every row, and the twist and covariance, as arrays (None: a
    zero-length quaternion, which the per-message path refuses). The same bits as the per-message
    path: geometry's quaternion norm sums a row's four squares left to right, as it does."""
    try:  # (an unset orientation is the identity)
        m = tf_matrices_of(v[:, :7].copy())
    except ValueError:  # a zero-length quaternion
        return None
    poses = np.column_stack([v[:, 0], v[:, 1], geometry.yaw_from_matrix(m[:, :3, :3])])
    twists = np.ascontiguousarray(v[:, [43, 44, 48]])
    covs = np.ascontiguousarray(v[:, 7:43]).reshape(len(v), 6, 6)
    return poses, m, twists, covs
