"""What a log holds for localization: topics, roles, TF tree, camera, laser, and a verdict.

``inspect_log(path, topics)`` makes one pass over the log's headers (``scan_topics``), one
over its TF, and decodes the first scan, camera_info and image only.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tagloc_cli.errors import CameraError, LogError
from tagloc_cli.logs import events as ev
from tagloc_cli.logs.localizer import find_localizers, map_odom_edges
from tagloc_cli.logs.reader import LogReader, TopicInfo, open_log
from tagloc_cli.logs.roles import ROLE_OPTIONS
from tagloc_cli.logs.tf import TfBuffer
from tagloc_cli.logs.tf_odometry import dynamic_children, find_tf_odometry

__all__ = ["InspectResult", "inspect_log"]


@dataclass
class TopicRow:
    name: str
    msgtype: str
    count: int
    rate_hz: float | None
    first_stamp_ns: int | None
    last_stamp_ns: int | None
    frame_ids: list[str]
    has_definition: bool
    role: str | None


@dataclass
class InspectResult:
    path: str
    format: str
    start_ns: int | None
    end_ns: int | None
    duration_s: float
    message_count: int
    topics: list[TopicRow]
    roles: dict[str, str]
    ambiguous: dict[str, list[str]]
    tf_edges: list[dict[str, Any]]
    scan: dict[str, Any] | None
    camera: dict[str, Any] | None
    camera_info: dict[str, Any] | None
    replay_problems: list[str] = field(default_factory=list)
    fusion_problems: list[str] = field(default_factory=list)
    evaluation_problems: list[str] = field(default_factory=list)
    # What evaluation can do short of its best (no ground truth: map agreement only): said, not
    # a problem (evaluate judges such a run by its scans against the map).
    evaluation_notes: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    odometry_from_tf: str = ""  # set when there is no odom topic and replay would read TF instead
    # Another localizer's output recorded in the log (a TF edge between the map and odom frames):
    # what the robot believed while driving; replay ignores it and estimates map -> odom itself.
    localizer_tf: list[str] = field(default_factory=list)
    # Every localizer output, best first (logs.localizer): what evaluate --reference log compares
    # a run with (topic, type, frame, rate, time span).
    localizers: list[dict[str, Any]] = field(default_factory=list)

    @property
    def replay_ok(self) -> bool:
        return not self.replay_problems

    @property
    def fusion_ok(self) -> bool:
        return not self.replay_problems and not self.fusion_problems

    @property
    def evaluation_ok(self) -> bool:
        return not self.evaluation_problems

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (non-finite numbers become None)."""
        d = _finite(asdict(self))
        d["verdict"] = {
            "replay": self.replay_ok,
            "tag_fusion": self.fusion_ok,
            "evaluation": self.evaluation_ok,
        }
        return d


def _finite(x: Any) -> Any:
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite(v) for v in x]
    return x


def _rate(info: TopicInfo) -> float | None:
    if info.count is None or info.count < 2:
        return None
    first, last = info.first_stamp_ns, info.last_stamp_ns
    if first is None or last is None or last <= first:
        return None
    return (info.count - 1) / ((last - first) / 1e9)


def _first(reader: LogReader, topic: str) -> Any | None:
    for _t, _rec, msg in reader.messages([topic]):
        return msg
    return None


def _scan_summary(reader: LogReader, topic: str) -> dict[str, Any] | None:
    msg = _first(reader, topic)
    if msg is None:
        return None
    e = ev.scan_event(msg, topic, ev.stamp_of(msg.header), ev.AngleCache())
    n = int(e.ranges_m.shape[0])
    fov = abs(e.angle_increment_rad) * (n - 1) if n > 1 else 0.0
    finite = np.isfinite(e.ranges_m)
    return {
        "topic": topic,
        "frame_id": e.frame_id,
        "beams": n,
        "fov_deg": math.degrees(fov),
        "angle_min_deg": math.degrees(e.angle_min_rad),
        "angle_max_deg": math.degrees(e.angle_min_rad + e.angle_increment_rad * (n - 1)),
        "angle_increment_deg": math.degrees(e.angle_increment_rad),
        "range_min_m": e.range_min_m,
        "range_max_m": e.range_max_m,
        "valid_beams_first_scan": int(finite.sum()),
        "angle_max_problem": ev.angle_max_problem(e),
    }


def _camera_summary(reader: LogReader, topic: str) -> dict[str, Any] | None:
    msg = _first(reader, topic)
    if msg is None:
        return None
    e = ev.image_event(msg, topic, ev.stamp_of(msg.header))
    out: dict[str, Any] = {"topic": topic, "frame_id": e.frame_id, "encoding": e.encoding}
    try:
        gray = e.gray()
        out.update(width=int(gray.shape[1]), height=int(gray.shape[0]), decodes=True)
    except LogError as exc:
        out.update(width=e.width, height=e.height, decodes=False, error=str(exc))
    return out


def _info_summary(reader: LogReader, topic: str) -> dict[str, Any] | None:
    msg = _first(reader, topic)
    if msg is None:
        return None
    e = ev.camera_info_event(msg, topic, ev.stamp_of(msg.header))
    return {
        "topic": topic,
        "frame_id": e.frame_id,
        "width": e.width,
        "height": e.height,
        "distortion_model": e.distortion_model,
        "fx": float(e.K[0, 0]),
        "fy": float(e.K[1, 1]),
        "cx": float(e.K[0, 2]),
        "cy": float(e.K[1, 2]),
        "D": [float(v) for v in e.D],
    }


def inspect_log(path: Path | str, topics: dict[str, str] | None = None, *, odom_frame: str = "odom",
                base_frame: str | None = None, map_frame: str = "map") -> InspectResult:
    """Summarize ``path`` for localization (see the module docstring).

    ``odom_frame`` / ``base_frame`` are replay's ``--odom-frame`` / ``--base-frame``: where odometry
    is read from TF when the log has no Odometry topic."""
    with open_log(path, topics=topics) as reader:
        return _inspect(reader, odom_frame, base_frame, map_frame)


def _inspect(reader: LogReader, odom_frame: str = "odom", base_frame: str | None = None,
             map_frame: str = "map") -> InspectResult:
    infos = reader.scan_topics()
    role_of = {t: r for r, t in reader.roles.items()}
    rows = []
    for name, info in sorted(reader.topics.items()):
        rows.append(
            TopicRow(
                name,
                info.msgtype,
                int(info.count or 0),
                _rate(info),
                info.first_stamp_ns,
                info.last_stamp_ns,
                list(info.frame_ids),
                info.has_definition,
                role_of.get(name),
            )
        )
    starts = [i.first_record_ns for i in infos.values() if i.first_record_ns is not None]
    ends = [i.last_record_ns for i in infos.values() if i.last_record_ns is not None]
    start = min(starts) if starts else None
    end = max(ends) if ends else None
    tf = reader.tf_buffer()
    edges = []
    for parent, child, static in tf.edges():
        rng = tf.time_range(parent, child)
        edges.append(
            {
                "parent": parent,
                "child": child,
                "static": static,
                "samples": tf.samples(parent, child),
                "first_stamp_ns": None if rng is None else rng[0],
                "last_stamp_ns": None if rng is None else rng[1],
            }
        )
    roles = dict(reader.roles)
    scan = _scan_summary(reader, roles["scan"]) if "scan" in roles else None
    camera = _camera_summary(reader, roles["image"]) if "image" in roles else None
    cinfo = _info_summary(reader, roles["camera_info"]) if "camera_info" in roles else None

    res = InspectResult(
        path=str(reader.path),
        format=reader.format,
        start_ns=start,
        end_ns=end,
        duration_s=0.0 if start is None or end is None else (end - start) / 1e9,
        message_count=sum(r.count for r in rows),
        topics=rows,
        roles=roles,
        ambiguous=dict(reader.ambiguous),
        tf_edges=edges,
        scan=scan,
        camera=camera,
        camera_info=cinfo,
    )
    _verdict(res, reader, odom_frame, base_frame, map_frame)
    # Each dynamic edge's samples tested against the identity once, for both lists.
    mo_edges = map_odom_edges(tf, map_frame, odom_frame)
    res.localizer_tf = _localizer_edges(tf, mo_edges, odom_frame)
    res.localizers = [c.to_dict() for c in find_localizers(reader, map_frame=map_frame,
                                                           odom_frame=odom_frame, edges=mo_edges)]
    res.warnings = list(reader.stats.warnings)
    odd_fov = scan.pop("angle_max_problem", None) if scan is not None else None
    if odd_fov:
        res.warnings.append(odd_fov)  # replay warns the same, on its first scan
    for kind, what in (
        (
            reader.stats.stamp_mismatch,
            f"header stamps differ from record time by more than {reader.mismatch_threshold_ns / 1e9:g} s",
        ),
        (reader.stats.backwards, "header stamps go backwards"),
    ):
        for topic, n in sorted(kind.items()):
            res.warnings.append(f"topic {topic!r}: {n} message(s) whose {what}")
    for name, info in sorted(reader.topics.items()):
        if not info.has_definition:
            res.warnings.append(
                f"topic {name!r}: type {info.msgtype or '(none)'!r} has no definition; not read"
            )
    return res


def _localizer_edges(tf: TfBuffer, edges: list[tuple[str, str, bool, bool]],
                     odom_frame: str) -> list[str]:
    """The TF edges between the map and odom frames (:func:`map_odom_edges`), described: another
    localizer's output (or a placeholder for one, see :mod:`tagloc_cli.logs.localizer`)."""
    found = []
    for parent, child, static, placeholder in edges:
        kind = "static" if static else f"{tf.samples(parent, child)} samples"
        inverted = " (inverted: map below odom)" if parent == odom_frame else ""
        fake = " (a placeholder: static or the identity throughout)" if placeholder else ""
        found.append(f"TF {parent} -> {child} ({kind}){inverted}{fake}")
    return found


def _verdict(res: InspectResult, reader: LogReader, odom_frame: str = "odom",
             base_frame: str | None = None, map_frame: str = "map") -> None:
    from tagloc_cli.replay.frames import base_frame_problem

    roles = res.roles
    frame_problem = base_frame_problem(base_frame, odom_frame, map_frame)
    if frame_problem is not None:  # replay refuses it
        res.replay_problems.append(frame_problem)
    for role, cands in sorted(res.ambiguous.items()):
        option = ROLE_OPTIONS.get(role, "an explicit topic choice")
        line = f"role {role} is ambiguous between {cands}: choose one with {option}"
        (
            res.evaluation_problems
            if role == "ground_truth"
            else res.fusion_problems
            if role in ("image", "camera_info")
            else res.replay_problems
        ).append(line)
    counts = {r.name: r.count for r in res.topics}
    if "scan" not in roles and "scan" not in res.ambiguous:
        res.replay_problems.append("no laser scan (sensor_msgs/LaserScan): replay impossible")
    tf = reader.tf_buffer()
    odom_child = _odom_child(reader)
    if "odom" not in roles and "odom" not in res.ambiguous:
        # What replay falls back to, as nav2's AMCL reads TF.
        tf_odom = find_tf_odometry(tf, odom_frame, base_frame)
        if tf_odom is None:
            res.replay_problems.append(_no_tf_odometry(tf, odom_frame, base_frame,
                                                       None if res.scan is None else res.scan["frame_id"]))
        else:
            res.odometry_from_tf = tf_odom.describe()
            odom_child = tf_odom.base_frame
    for role in ("scan", "odom"):
        if role in roles and counts.get(roles[role], 0) == 0:
            res.replay_problems.append(f"{role} topic {roles[role]!r} has no messages")
    if res.scan is not None and odom_child:
        laser = res.scan["frame_id"]
        if not tf.can_transform(odom_child, laser):
            res.replay_problems.append(
                f"no TF between {odom_child!r} and the laser frame {laser!r}: laser mount unknown"
            )
    dets_type = reader.topics[roles["detections"]].msgtype if "detections" in roles else ""
    if "image" not in roles and "image" not in res.ambiguous and not dets_type:
        res.fusion_problems.append("no camera images or recorded tag detections: tag fusion "
                                   "unavailable")
    # recorded poses (ROS1 apriltag_ros, Isaac ROS) need no intrinsics
    posed = dets_type and "apriltag_msgs" not in dets_type and "image" not in roles
    if "camera_info" not in roles and "camera_info" not in res.ambiguous and not posed:
        res.fusion_problems.append("no camera_info: tag fusion unavailable")
    if res.camera is not None:
        if not res.camera.get("decodes", False):
            res.fusion_problems.append(f"first image cannot be decoded: {res.camera.get('error')}")
        cam_frame = res.camera["frame_id"]
        if odom_child and not tf.can_transform(odom_child, cam_frame):
            res.fusion_problems.append(
                f"no TF between {odom_child!r} and the camera frame {cam_frame!r}: camera mount unknown"
            )
        if res.camera_info is not None and res.camera.get("decodes"):
            from tagloc_cli.tags.camera import check_image_size

            info = res.camera_info
            try:
                check_image_size((info["width"], info["height"]),
                                 (res.camera["width"], res.camera["height"]),
                                 f"the CameraInfo on {info['topic']!r}", repr(res.camera["topic"]))
            except CameraError as e:
                res.fusion_problems.append(str(e))
    if "ground_truth" not in roles and "ground_truth" not in res.ambiguous:
        if "scan" in roles or "scan" in res.ambiguous:
            res.evaluation_notes.append(
                "no ground truth: evaluate judges a run by map agreement only (its scans at its "
                "poses against the map, suspect segments), not accuracy; accuracy needs "
                "--ground-truth (a TUM file or LOG:/topic)")
        else:
            res.evaluation_problems.append("no ground truth (and no laser scan for map "
                                           "agreement): evaluation needs a TUM file or topic")


def _no_tf_odometry(tf: Any, odom_frame: str, base_frame: str | None, laser_frame: str | None) -> str:
    """Why there is no TF odometry, and what to pass when there is a choice."""
    children = dynamic_children(tf, odom_frame)
    if base_frame is not None:
        return (f"no odometry: no dynamic TF from {odom_frame!r} to --base-frame {base_frame!r} (nor to a frame "
                f"with a static chain to it); dynamic children of {odom_frame!r}: {children}")
    if len(children) > 1:
        # The base is the child the sensors hang below; name it when the laser says which.
        below = [c for c in children if laser_frame and tf.is_ancestor(c, laser_frame)]
        hint = f" (the laser {laser_frame!r} hangs below {below[0]!r})" if len(below) == 1 else ""
        pick = below[0] if len(below) == 1 else children[0]
        return (f"no odometry topic, and {odom_frame!r} has several dynamic children in TF {children}: "
                f"choose the robot's base with --base-frame, e.g. --base-frame {pick}{hint}")
    return (f"no odometry (nav_msgs/Odometry, nor a dynamic TF from {odom_frame!r} to one base frame): "
            "replay impossible")


def _odom_child(reader: LogReader) -> str:
    topic = reader.roles.get("odom")
    if topic is None:
        return ""
    msg = _first(reader, topic)
    return "" if msg is None else ev.frame(msg.child_frame_id)
