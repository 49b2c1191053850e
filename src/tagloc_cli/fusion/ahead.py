"""Which detection frames a fused replay will use: the frames read ahead worth computing.

With ``tag_frames latest`` an update uses one frame, the newest since the previous update
(:meth:`~tagloc_cli.fusion.fixes.FrameFixes.for_update`); on cl_det 145 of 402. The updates come
from the filter's gate, which depends on odometry alone (``update_min_d`` / ``update_min_a``
against the odometry at the last update), so they can be foreseen from the log: the odometry and
scan stamps the TF pass kept (ROS1 bags; ``LogReader.keep_for_events``).

PERF: the read-ahead batch costs ~6 ms plus ~0.2 ms a frame (cl_det: 0.064 s for all 402 frames,
0.032 s for the 145 used). A frame's observations do not depend on which other frames share its
batch (tests compare), so computing only the foreseen ones changes no output. The forecast is a
hint: it leaves out the replay's rarer rules (odometry resets, gaps, unusable scans, TF), and a
frame it missed is computed when asked for, with a new forecast from that update on
(``FrameFixes``). Only the speed depends on it.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagloc_cli.logs.tf_pass import kept_odom_arrays
from tagloc_cli.mcl.amcl import UpdateGate
from tagloc_cli.replay.odometry import pose_floats
from tagloc_cli.trajectory.interpolation import interpolate_planar, sort_by_stamp

I64 = NDArray[np.int64]

_STAMP = struct.Struct("<4xII")  # a ROS1 header: seq, stamp sec, nsec


def update_forecast(reader: Any, gate: UpdateGate, max_gap_ns: int) -> Callable[[int, Any, int], I64] | None:
    """``forecast(stamp_ns, odom_pose, max_updates)``: the stamps of the (at most ``max_updates``)
    updates after one at ``stamp_ns`` whose odometry pose was ``odom_pose``, as ``gate`` (the
    filter's) would open on the log's scans, the odometry interpolated at them as the replay does
    (gaps up to ``max_gap_ns``). None when the log's odometry and scans were not kept (not a ROS1
    bag) or do not parse at once."""
    odom_t, scan_t = reader.roles.get("odom"), reader.roles.get("scan")
    scan_raw = None if scan_t is None else reader.kept_raw(scan_t)
    found = None if odom_t is None else kept_odom_arrays(reader, odom_t)
    if found is None or scan_raw is None:
        return None
    try:
        scans = [_STAMP.unpack_from(raw, 0) for raw in scan_raw]
    except struct.error:
        return None
    if not scans:
        return None
    o_st, poses = sort_by_stamp(found[0], found[3])
    s_st = np.array([sec * 1_000_000_000 + nsec for sec, nsec in scans], dtype=np.int64)
    s_st = s_st[np.concatenate([[True], s_st[1:] > np.maximum.accumulate(s_st)[:-1]])]  # as the loop
    ok, at = interpolate_planar(o_st, poses, s_st, max_gap_ns)
    s_st = s_st[ok]
    stamps, rows = s_st.tolist(), [tuple(r) for r in at[ok].tolist()]

    def forecast(stamp_ns: int, odom_pose: Any, max_updates: int) -> I64:
        # at most max_updates: a forecast the replay departs from (an odometry reset, a scan it
        # cannot use) is made again from there, so a whole-log walk per miss would be quadratic
        last = pose_floats(odom_pose)
        out: list[int] = []
        for k in range(int(np.searchsorted(s_st, stamp_ns, side="right")), len(stamps)):
            if gate.opens(last, rows[k]):  # the filter's gate rule, on floats
                out.append(stamps[k])
                if len(out) >= max_updates:
                    break
                last = rows[k]
        return np.array(out, dtype=np.int64)

    return forecast


def used_frames(frame_ns: I64, stamp_ns: int, updates_ns: I64, max_age_ns: int) -> list[int]:
    """The indices into ``frame_ns`` (sorted) of the frames ``tag_frames latest`` would use at
    ``updates_ns``, the updates after one at ``stamp_ns``: at each, the newest frame since the
    previous update and at most ``max_age_ns`` old."""
    if not len(updates_ns):
        return []
    prev = np.concatenate([[stamp_ns], updates_ns[:-1]])
    idx = np.searchsorted(frame_ns, updates_ns, side="right") - 1
    ok = idx >= 0
    got = frame_ns[np.maximum(idx, 0)]
    ok &= (got > prev) & (updates_ns - got <= max_age_ns)
    # PERF: not np.unique, whose first call in a process imports numpy.ma (10-20 ms); the same
    # sorted distinct indices
    return sorted(set(idx[ok].tolist()))
