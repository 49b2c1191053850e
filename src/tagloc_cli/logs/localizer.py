"""Another localizer's output recorded in a log: what the robot believed while driving.

:func:`find_localizers` lists the candidates, best first; :func:`choose_reference` picks one (or
the one a user named); :func:`read_reference` reads it, and :meth:`Reference.at` gives the
map-frame poses of the robot's base at a run's stamps. ``tagloc inspect`` shows the list and
``tagloc evaluate --reference log`` compares a run with the chosen one
(:mod:`tagloc_cli.evaluation.onboard`).

What counts as a localizer's output (the same rule in every format):

- a **dynamic** TF edge between the map and odom frames (either direction; REP-105 gives that
  edge to the localizer, the odometry publishes odom -> base). A static edge, or a dynamic one
  that is the identity throughout (ROS1's ``static_transform_publisher`` republishes on
  ``/tf``), is a placeholder some drivers and simulators publish when no localizer runs: listed
  by ``inspect``, never a candidate. (A dynamic edge that is constant but not the identity stays
  a candidate: a localizer whose robot stood still.) DEPARTURE from the issue's wording ("from a node other than
  the odometry"): ROS1 bags can name each connection's publisher (callerid), rosbag2 and MCAP do
  not, and a bag rewritten by a tool keeps one connection without it (the real jarvis bags' /tf:
  one connection, callerid absent). The rule above needs no publisher name, so a ROS1 and a ROS2
  recording of one robot get the same answer.
- a topic of type PoseWithCovarianceStamped, Odometry or PoseStamped whose header frame is the
  map frame, with at least two messages, that is neither the log's ground truth (nor on a
  ground-truth name) nor an operator's input (``/initialpose``, goals, clicked points) nor a
  planner's or controller's (a name segment holding ``plan``, ``path`` or ``control``).

Order (what ``--reference log`` takes): the TF edge first (what the navigation stack actually
used, republished at the scan rate even while the robot stands still, when ``/amcl_pose`` is
silent), then ``.../amcl_pose``, then PoseWithCovarianceStamped, Odometry, PoseStamped, then the
topic with more messages, then by name.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagloc_cli import geometry
from tagloc_cli.errors import LogError
from tagloc_cli.logs import events as ev
from tagloc_cli.logs.roles import ROLE_TYPES, is_ground_truth_name
from tagloc_cli.logs.tf import TfBuffer
from tagloc_cli.logs.tf_odometry import dynamic_children, find_tf_odometry
from tagloc_cli.trajectory.interpolation import interpolate_planar, sort_by_stamp
from tagloc_cli.trajectory.types import Trajectory

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

POSE_TYPES = ROLE_TYPES["ground_truth"]
_TYPE_RANK = {
    "geometry_msgs/msg/PoseWithCovarianceStamped": 0,
    "nav_msgs/msg/Odometry": 1,
    "geometry_msgs/msg/PoseStamped": 2,
}
#: Name segments of operator inputs in the map frame (RViz's 2D pose estimate, nav goals).
#: Planners' and controllers' poses in the map frame (a path's points, a control target) are
#: not a localizer's either.
_OPERATOR = ("initialpose", "initial_pose", "goal", "clicked_point", "waypoint", "plan", "path",
             "control")
#: A dynamic map -> odom edge within this of the identity throughout is a placeholder.
_STILL_M, _STILL_RAD = 1e-6, 1e-6
#: The interpolation gap of a TF edge: this many times its median period, at least 0.1 s
#: (the evaluation's automatic rule for a ground truth, applied to each edge's own rate).
_GAP_PERIODS, _MIN_GAP_NS = 1.5, 100_000_000


@dataclass(frozen=True)
class LocalizerOutput:
    """One candidate. ``kind`` "tf": ``topic`` is the TF topic, ``frame_id`` -> ``child_frame``
    the map -> odom edge (``inverted``: stored as odom -> map). ``kind`` "pose": a pose topic."""

    kind: str
    topic: str
    msgtype: str
    frame_id: str
    child_frame: str
    count: int
    rate_hz: float | None
    first_stamp_ns: int | None
    last_stamp_ns: int | None
    inverted: bool = False

    @property
    def duration_s(self) -> float:
        if self.first_stamp_ns is None or self.last_stamp_ns is None:
            return 0.0
        return (self.last_stamp_ns - self.first_stamp_ns) / 1e9

    def describe(self) -> str:
        rate = "" if self.rate_hz is None else f", {self.rate_hz:.3g} Hz"
        span = f", {self.duration_s:.1f} s"
        if self.kind == "tf":
            inv = " (stored inverted, odom -> map)" if self.inverted else ""
            return (f"TF {self.frame_id} -> {self.child_frame} on {self.topic}{inv} "
                    f"({self.count} samples{rate}{span})")
        return (f"{self.topic} ({self.msgtype.rsplit('/', 1)[-1]}, frame {self.frame_id!r}, "
                f"{self.count} messages{rate}{span})")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["duration_s"] = self.duration_s
        d["description"] = self.describe()
        return d


def _rate(count: int, first: int | None, last: int | None) -> float | None:
    if count < 2 or first is None or last is None or last <= first:
        return None
    return (count - 1) / ((last - first) / 1e9)


def _is_operator_input(topic: str) -> bool:
    return any(any(k in s for k in _OPERATOR) for s in topic.lower().split("/") if s)


def _identity(mats: F64) -> bool:
    d = geometry.se3_to_se2(mats)
    return bool(np.hypot(d[:, 0], d[:, 1]).max() <= _STILL_M
                and np.abs(geometry.wrap_angle(d[:, 2])).max() <= _STILL_RAD)


def map_odom_edges(tf: TfBuffer, map_frame: str = "map",
                   odom_frame: str = "odom") -> list[tuple[str, str, bool, bool]]:
    """Every TF edge between the two frames: ``(parent, child, static, placeholder)``."""
    out = []
    for parent, child, static in tf.edges():
        if {parent, child} != {map_frame, odom_frame}:
            continue
        placeholder = True
        if not static:
            _, mats = tf.edge_samples(parent, child)
            placeholder = mats.shape[0] == 0 or _identity(mats)
        out.append((parent, child, static, placeholder))
    return out


def find_localizers(reader: Any, *, map_frame: str = "map", odom_frame: str = "odom",
                    edges: list[tuple[str, str, bool, bool]] | None = None) -> list[LocalizerOutput]:
    """The log's localizer outputs, best first (see the module docstring). Reads the TF and the
    headers of the pose-typed topics (``reader.scan_topics`` on those only); ``edges``: the TF's
    :func:`map_odom_edges`, when the caller has them."""
    found: list[LocalizerOutput] = []
    tf = reader.tf_buffer()
    tf_topic = reader.roles.get("tf", "/tf")
    if edges is None:
        edges = map_odom_edges(tf, map_frame, odom_frame)
    for parent, child, _static, placeholder in edges:
        if placeholder:
            continue
        st, _ = tf.edge_samples(parent, child)
        first, last = int(st[0]), int(st[-1])
        found.append(LocalizerOutput(
            "tf", tf_topic, "tf2_msgs/msg/TFMessage", map_frame, odom_frame, int(st.size),
            _rate(int(st.size), first, last), first, last, inverted=parent == odom_frame))
    gt_topic = reader.roles.get("ground_truth")
    names = [t for t, i in reader.topics.items()
             if i.has_definition and i.msgtype in POSE_TYPES and t != gt_topic
             and not is_ground_truth_name(t) and not _is_operator_input(t)]
    poses: list[LocalizerOutput] = []
    if names:
        # inspect has read every header already; evaluate reads those topics' headers only.
        known = all(reader.topics[t].first_stamp_ns is not None for t in names)
        infos = {t: reader.topics[t] for t in names} if known else reader.scan_topics(names)
        for t, info in infos.items():
            frames = {f.lstrip("/") for f in info.frame_ids}
            if frames != {map_frame.lstrip("/")} or int(info.count or 0) < 2:
                continue
            n = int(info.count or 0)
            poses.append(LocalizerOutput(
                "pose", t, info.msgtype, map_frame, "", n,
                _rate(n, info.first_stamp_ns, info.last_stamp_ns), info.first_stamp_ns,
                info.last_stamp_ns))
    poses.sort(key=lambda c: (not c.topic.rstrip("/").endswith("amcl_pose"),
                              _TYPE_RANK.get(c.msgtype, 9), -c.count, c.topic))
    return found + poses


def choose_reference(candidates: list[LocalizerOutput], topic: str | None, log: str, *,
                     map_frame: str = "map", odom_frame: str = "odom",
                     topics: dict[str, str] | None = None) -> LocalizerOutput:
    """``topic`` None: the best candidate; else the candidate on that topic (the TF topic names
    the map -> odom edge). A :class:`LogError` of one line when there is none, saying whether
    the topic is in the log at all (``topics``: the log's topic -> type)."""
    if topic is None:
        if not candidates:
            raise LogError(
                f"log {log!r} has no onboard localizer output for --reference log: looked for a "
                f"dynamic TF {map_frame} -> {odom_frame} (either direction) and for "
                f"PoseWithCovarianceStamped / Odometry / PoseStamped topics in frame {map_frame!r} "
                "(ground truth, /initialpose and goals excluded)")
        return candidates[0]
    for c in candidates:
        if c.topic == topic:
            return c
    listed = [c.topic for c in candidates] or "none"
    if topics is not None and topic in topics:
        raise LogError(f"--reference-topic {topic!r} ({topics[topic] or 'no type'}) in {log!r} is not "
                       f"a localizer output (a pose topic in frame {map_frame!r}, or the TF "
                       f"{map_frame} -> {odom_frame}); candidates: {listed}")
    raise LogError(f"--reference-topic {topic!r} is not in {log!r}; candidates: {listed}")


def _edge_gap_ns(stamps: I64) -> int:
    d = np.diff(stamps)
    d = d[d > 0]
    if d.size == 0:
        return _MIN_GAP_NS
    return max(_MIN_GAP_NS, round(_GAP_PERIODS * float(np.median(d))))


def _planar_edge(tf: TfBuffer, parent: str, child: str, inverted: bool) -> tuple[I64, F64]:
    st, mats = (tf.edge_samples(child, parent) if inverted else tf.edge_samples(parent, child))
    if inverted:
        mats = geometry.se3_inverse(mats)
    return sort_by_stamp(st, geometry.se3_to_se2(mats))


def _odom_to_base(reader: Any, tf: TfBuffer, odom_frame: str,
                  base_frame: str | None) -> tuple[I64, F64, str]:
    """odom -> base as planar samples: the TF edge (as nav2 and the localizer read it), else the
    odometry topic's poses."""
    src = find_tf_odometry(tf, odom_frame, base_frame)
    if src is not None:
        st, mats = tf.edge_samples(src.odom_frame, src.edge_child)
        if src.T_child_base is not None:
            mats = mats @ src.T_child_base
        st, poses = sort_by_stamp(st, geometry.se3_to_se2(mats))
        return st, poses, src.describe()
    if "odom" in reader.roles:
        stamps: list[int] = []
        rows: list[F64] = []
        for e in reader.events(roles={"odom"}):
            if isinstance(e, ev.OdomEvent):
                stamps.append(int(e.stamp_ns))
                rows.append(e.pose)
        if stamps:
            st, p = sort_by_stamp(stamps, np.asarray(rows, dtype=np.float64))
            return st, p, f"odometry topic {reader.roles['odom']}"
    children = dynamic_children(tf, odom_frame)
    raise LogError(
        f"log {str(reader.path)!r}: no odom -> base to compose the TF {odom_frame} -> map "
        f"localization with (base {base_frame or 'not given'!r}; dynamic children of "
        f"{odom_frame!r}: {children}); choose the base with --base-frame")


@dataclass(frozen=True)
class Reference:
    """A candidate read from its log, ready to be sampled at any run's stamps (:meth:`at`):
    several runs of one log read it once."""

    output: LocalizerOutput
    source: str
    poses: Trajectory | None = None  # a pose topic's own samples
    map_odom: tuple[I64, F64] | None = None  # the TF edge, planar, map -> odom
    odom_base: tuple[I64, F64] | None = None  # odom -> base, planar

    def at(self, stamps_ns: I64) -> Trajectory:
        """A pose topic: its own samples (the evaluation interpolates them at the run's stamps,
        as it does a ground truth). The TF edge: map -> odom composed with odom -> base, both
        interpolated at ``stamps_ns`` (each within its own automatic gap); stamps where either
        is unknown are left out."""
        if self.poses is not None:
            return self.poses
        assert self.map_odom is not None and self.odom_base is not None
        q = np.unique(np.asarray(stamps_ns, dtype=np.int64))
        (mo_st, mo), (ob_st, ob) = self.map_odom, self.odom_base
        v1, p1 = interpolate_planar(mo_st, mo, q, _edge_gap_ns(mo_st))
        v2, p2 = interpolate_planar(ob_st, ob, q, _edge_gap_ns(ob_st))
        ok = v1 & v2
        poses = geometry.se2_compose(p1[ok], p2[ok]) if np.any(ok) else np.zeros((0, 3))
        return Trajectory(q[ok], poses, source=self.source)


def read_reference(reader: Any, cand: LocalizerOutput, *, base_frame: str | None = None) -> Reference:
    """Read ``cand`` from ``reader``'s log (a pose topic's messages, or the TF edges)."""
    log = str(reader.path)
    if cand.kind == "pose":
        st_list, mats = [], []
        for _t, t_rec, msg in reader.messages([cand.topic]):
            e = ev.ground_truth_event(msg, cand.topic, ev.stamp_of(msg.header) or t_rec)
            st_list.append(int(e.stamp_ns))
            mats.append(e.pose_se3)
        if not st_list:
            raise LogError(f"reference topic {cand.topic!r} in {log!r} has no messages")
        st, m = sort_by_stamp(st_list, np.stack(mats))
        positions, quats = geometry.se3_to_tq(m)
        poses = geometry.se3_to_se2(m)
        ok = np.all(np.isfinite(poses), axis=1)
        name = f"{log}:{cand.topic}"
        traj = Trajectory(st[ok], poses[ok], positions=positions[ok], quats=quats[ok], source=name)
        return Reference(cand, name, poses=traj)
    tf = reader.tf_buffer()
    mo = _planar_edge(tf, cand.frame_id, cand.child_frame, cand.inverted)
    ob_st, ob, how = _odom_to_base(reader, tf, cand.child_frame, base_frame)
    name = f"{log}: TF {cand.frame_id} -> {cand.child_frame} composed with {how}"
    return Reference(cand, name, map_odom=mo, odom_base=(ob_st, ob))
