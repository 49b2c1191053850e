"""run.mcap, streamed while the replay runs: the whole run for Foxglove in one file.

:class:`RunMcap` is the replay loop's sink (:class:`tagloc_cli.replay.config.ReplaySink`): the loop
hands it every ground-truth event and every filter update; nothing is held for the end but the
two paths (a few floats per pose). ``ros2`` profile, CDR messages from rosbags' ROS2 typestore,
chunks compressed with zstd. Topics (every stamp is the log's header stamp):

==================================  ===========================================  =====================
``/map``                            nav_msgs/OccupancyGrid                       once (latched)
``/tf_static``                      tf2_msgs/TFMessage: the laser's mounts from  once (latched)
                                    the log's static TF (base -> ... -> laser)
``/tf``                             map -> odom (REP-105: estimate ∘ odometry⁻¹)  every update
                                    and odom -> base (the odometry at the scan)
``/tagloc/scan``                    sensor_msgs/LaserScan, the scan the update   every update
                                    used, in the laser frame
``/tagloc/pose``                    geometry_msgs/PoseWithCovarianceStamped      every update
``/tagloc/particles``               geometry_msgs/PoseArray                      every update
``/tagloc/path``                    nav_msgs/Path of the estimate                once (latched)
``/tagloc/ground_truth/path``       nav_msgs/Path of the ground truth            once (latched)
``/tagloc/ground_truth/pose``       geometry_msgs/PoseStamped, the ground truth  every update
                                    at the update's stamp
``/tagloc/error/position_m``        std_msgs/Float64, estimate - ground truth    every update
``/tagloc/error/yaw_rad``           std_msgs/Float64, absolute, wrapped          every update
``/tagloc/tags``                    visualization_msgs/MarkerArray: each tag     once (latched)
                                    (a square) and its id
``/tagloc/tag_fixes``               visualization_msgs/MarkerArray: each fix of  updates with fixes
                                    the update, ns = its outcome (accepted,
                                    rejected, injected, reinitialized)
==================================  ===========================================  =====================

The ground-truth topics exist when the log has a ground truth, ``/tagloc/tags`` when the run has
a tag map, ``/tagloc/tag_fixes`` in fused mode. The latched messages and both paths carry the
first update's stamp, so every panel has them from the start of playback (the paths are written
when the file is closed: the MCAP index orders them by time).

The Foxglove layout shipped beside this module (:func:`layout_path`) shows the map, particles,
scan, both paths and the error plot.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import IO, Any

import numpy as np
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

from tagloc_cli import geometry as geo
from tagloc_cli.errors import OutputError
from tagloc_cli.replay import mcap_messages as msgs

LAYOUT_FILE = "foxglove_layout.json"
_LIBRARY = "tagloc"
# Latched topics: rosbag2 records a transient_local publisher's QoS in the channel metadata.
_LATCHED_QOS = ("- history: 3\n  depth: 0\n  reliability: 1\n  durability: 1\n"
                "  deadline:\n    sec: 2147483647\n    nsec: 4294967295\n"
                "  lifespan:\n    sec: 2147483647\n    nsec: 4294967295\n  liveliness: 1\n"
                "  liveliness_lease_duration:\n    sec: 2147483647\n    nsec: 4294967295\n"
                "  avoid_ros_namespace_conventions: false\n")
# A fix marker stays this long after its update (log time).
_FIX_LIFETIME_NS = 2_000_000_000
# The ground-truth path keeps a sample once it is this far from the last one kept.
_GT_PATH_STEP_M = 0.01
_GT_PATH_STEP_RAD = math.radians(0.5)
_GT_RECENT = 512  # ground-truth samples kept for interpolation at update stamps
_OUTCOME_COLOURS = {"accepted": (0.2, 0.85, 0.2), "rejected": (0.9, 0.15, 0.15),
                    "injected": (1.0, 0.6, 0.0), "reinitialized": (0.65, 0.3, 0.95)}

TOPICS = {
    "/map": "nav_msgs/msg/OccupancyGrid",
    "/tf_static": "tf2_msgs/msg/TFMessage",
    "/tf": "tf2_msgs/msg/TFMessage",
    "/tagloc/scan": "sensor_msgs/msg/LaserScan",
    "/tagloc/pose": "geometry_msgs/msg/PoseWithCovarianceStamped",
    "/tagloc/particles": "geometry_msgs/msg/PoseArray",
    "/tagloc/path": "nav_msgs/msg/Path",
    "/tagloc/ground_truth/path": "nav_msgs/msg/Path",
    "/tagloc/ground_truth/pose": "geometry_msgs/msg/PoseStamped",
    "/tagloc/error/position_m": "std_msgs/msg/Float64",
    "/tagloc/error/yaw_rad": "std_msgs/msg/Float64",
    "/tagloc/tags": "visualization_msgs/msg/MarkerArray",
    "/tagloc/tag_fixes": "visualization_msgs/msg/MarkerArray",
}
_LATCHED = {"/map", "/tf_static", "/tagloc/path", "/tagloc/ground_truth/path", "/tagloc/tags"}
_GT_TOPICS = {"/tagloc/ground_truth/path", "/tagloc/ground_truth/pose", "/tagloc/error/position_m",
              "/tagloc/error/yaw_rad"}


def layout_path() -> Path:
    """The Foxglove layout shipped in the package (map, particles, scan, paths, error plot)."""
    return Path(str(resources.files("tagloc_cli") / LAYOUT_FILE))


@dataclass(frozen=True)
class McapSummary:
    """What writing run.mcap cost: the file's size and the time spent serializing and writing
    (inside the replay's wall time)."""

    path: Path
    size_bytes: int
    write_s: float
    messages: int


def fix_outcome(action: str, tag_update: str) -> str:
    """A fix's outcome as a user reads it, from the update policy's action: weighted in
    (``accept``), refused by the gate (``reject``), particles drawn around it (``inject``, and
    ``lost`` in hybrid mode) or the filter restarted at it (``lost`` in weight mode)."""
    if action == "accept":
        return "accepted"
    if action == "reject":
        return "rejected"
    if action == "lost" and tag_update == "weight":
        return "reinitialized"
    return "injected"


class _Clock:
    """Adds the time spent inside a ``with`` block to ``owner.write_s``."""

    def __init__(self, owner: RunMcap) -> None:
        self.owner = owner

    def __enter__(self) -> None:
        self.t0 = time.perf_counter()

    def __exit__(self, *exc: object) -> None:
        self.owner.write_s += time.perf_counter() - self.t0


class RunMcap:
    """Streams run.mcap at ``path`` while the replay runs; see the module docstring.

    ``path`` must not exist (it lives inside the run's temporary folder, which is renamed only
    once everything is written). Call :meth:`close` after the replay, or :meth:`abort`."""

    def __init__(self, path: Path, *, map_frame: str = "map", odom_frame: str = "odom",
                 tags_path: Path | None = None, fused: bool = False,
                 compression: CompressionType = CompressionType.ZSTD) -> None:
        from tagloc_cli.logs.typestores import ros2_typestore

        t0 = time.perf_counter()
        self.path = Path(path)
        self.store = ros2_typestore()  # built once per process: part of the writer's cost
        self.map_frame = map_frame
        self.odom_frame = odom_frame
        self.tags_path = tags_path
        self.fused = fused
        self.write_s = 0.0
        self.messages = 0
        self._clock = _Clock(self)
        try:
            self._file: IO[bytes] = self.path.open("xb")
        except OSError as exc:
            raise OutputError(f"cannot write {str(self.path)!r}: {exc.strerror or exc}") from None
        self._w = McapWriter(self._file, compression=compression)
        self._w.start(profile="ros2", library=_LIBRARY)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self._closed = False
        # set by start() / the first update
        self._has_gt = False
        self._occ_map: Any = None
        self._tf: Any = None
        self._first_ns: int | None = None
        self._mounts: dict[str, list[tuple[str, str]]] = {}  # laser frame -> its dynamic edges
        self._static_sent: set[tuple[str, str]] = set()
        # the paths, and ground truth for the errors
        self._est: list[tuple[int, float, float, float]] = []
        self._gt_path: list[tuple[int, float, float, float]] = []
        self._gt_recent: deque[tuple[int, np.ndarray]] = deque(maxlen=_GT_RECENT)
        self._gt_periods: list[int] = []
        self._gap_ns: float | None = None
        self._pending: deque[tuple[int, np.ndarray]] = deque()
        self._fixes_seen = 0
        self._fix_id = 0
        self.write_s = time.perf_counter() - t0

    # ------------------------------------------------------------------ the sink protocol

    def roles(self, available: set[str] | dict[str, Any]) -> set[str]:
        """The log roles the sink wants to see besides the loop's own: the ground truth."""
        return {"ground_truth"} & set(available)

    def start(self, occ_map: Any, tf: Any, roles: dict[str, Any]) -> None:
        """Before the first event: the map, the log's TF buffer and its roles."""
        with self._clock:
            self._occ_map = occ_map
            self._tf = tf
            self._has_gt = "ground_truth" in roles
            for topic, msgtype in TOPICS.items():
                if topic in _GT_TOPICS and not self._has_gt:
                    continue
                if topic == "/tagloc/tags" and self.tags_path is None:
                    continue
                if topic == "/tagloc/tag_fixes" and not self.fused:
                    continue
                self._channel(topic, msgtype)

    def ground_truth(self, ev: Any) -> None:
        """One ground-truth event (the loop's stream, in stamp order)."""
        with self._clock:
            t = int(ev.stamp_ns)
            pose = np.asarray(ev.pose, dtype=np.float64)
            if self._gt_recent and t <= self._gt_recent[-1][0]:
                return  # a duplicate or late sample: the stream is already past it
            if self._gt_recent and len(self._gt_periods) < 64:
                self._gt_periods.append(t - self._gt_recent[-1][0])
            self._gt_recent.append((t, pose))
            last = self._gt_path[-1] if self._gt_path else None
            if (last is None or math.hypot(pose[0] - last[1], pose[1] - last[2]) >= _GT_PATH_STEP_M
                    or abs(geo.wrap_angle(pose[2] - last[3])) >= _GT_PATH_STEP_RAD):
                self._gt_path.append((t, float(pose[0]), float(pose[1]), float(pose[2])))
            while self._pending and self._pending[0][0] <= t:
                stamp, est = self._pending.popleft()
                self._errors(stamp, est)

    def update(self, rec: Any, scan: Any, amcl: Any, fusion: Any, base_frame: str) -> None:
        """One filter update: its record, the scan it used, the filter (particles) and fusion."""
        with self._clock:
            t = int(rec.stamp_ns)
            if self._first_ns is None:
                self._first_ns = t
                self._latched(t)
            laser = scan.frame_id.lstrip("/")
            if laser not in self._mounts:
                self._mounts[laser] = self._mount(base_frame, laser, t)
            self._write_tf(t, rec, base_frame, laser)
            self._write_raw("/tagloc/scan", t, msgs.scan_cdr(scan))
            self._write_raw("/tagloc/pose", t, msgs.pose_cov_cdr(t, self.map_frame, rec.pose, rec.cov))
            self._write_raw("/tagloc/particles", t, msgs.pose_array_cdr(t, self.map_frame, amcl.filter.poses))
            pose = np.asarray(rec.pose, dtype=np.float64)
            self._est.append((t, float(pose[0]), float(pose[1]), float(pose[2])))
            if self._has_gt:
                if self._gt_recent and t <= self._gt_recent[-1][0]:
                    self._errors(t, pose)
                else:
                    self._pending.append((t, pose))
            if fusion is not None:
                self._fixes(t, fusion)

    def close(self) -> McapSummary:
        """Write the paths and the summary; the file is complete."""
        with self._clock:
            if self._first_ns is not None:
                t0 = self._first_ns
                self._write_raw("/tagloc/path", t0, msgs.path_cdr(t0, self.map_frame, self._est))
                if self._has_gt:
                    self._write_raw("/tagloc/ground_truth/path", t0,
                                    msgs.path_cdr(t0, self.map_frame, self._gt_path))
            self._closed = True
            self._w.finish()
            self._file.close()
        return McapSummary(self.path, self.path.stat().st_size, self.write_s, self.messages)

    def abort(self) -> None:
        if not self._closed:
            self._closed = True
            self._file.close()

    # ------------------------------------------------------------------ channels

    def _channel(self, topic: str, msgtype: str) -> None:
        if msgtype not in self._schemas:
            text, _ = self.store.generate_msgdef(msgtype, ros_version=2)
            self._schemas[msgtype] = self._w.register_schema(name=msgtype, encoding="ros2msg",
                                                             data=text.encode())
        meta = {"offered_qos_profiles": _LATCHED_QOS if topic in _LATCHED else ""}
        self._channels[topic] = self._w.register_channel(topic=topic, message_encoding="cdr",
                                                         schema_id=self._schemas[msgtype], metadata=meta)
        self._seq[topic] = 0

    def _write(self, topic: str, t: int, msg: Any) -> None:
        self._write_raw(topic, t, self.store.serialize_cdr(msg, TOPICS[topic]))

    def _write_raw(self, topic: str, t: int, data: bytes | memoryview) -> None:
        self._w.add_message(self._channels[topic], t, bytes(data), t, sequence=self._seq[topic])
        self._seq[topic] += 1
        self.messages += 1

    # ------------------------------------------------------------------ messages

    def _latched(self, t: int) -> None:
        from tagloc_cli.tagmap import load_tagmap

        self._write("/map", t, msgs.grid_msg(self.store, t, self.map_frame, self._occ_map))
        if "/tagloc/tags" in self._channels:
            assert self.tags_path is not None
            self._write("/tagloc/tags", t, msgs.tags_msg(self.store, t, self.map_frame, load_tagmap(self.tags_path)))

    def _mount(self, base: str, laser: str, t: int) -> list[tuple[str, str]]:
        """The log's TF edges from the base down to the laser: static ones go to /tf_static now
        (with the first laser, every static edge of the log: the camera's mount too, but none
        that ends in the map, odom or base frame, which run.mcap's own /tf places), dynamic ones
        (a moving mount) are returned to be sent with every update."""
        from tagloc_cli.logs.tf import TfError

        tf = self._tf
        if tf is None or not tf.can_transform(base, laser):
            return []
        parents = {c: (p, s) for p, c, s in tf.edges()}
        chain: list[tuple[str, str, bool]] = []
        frame = laser
        while frame != base and frame in parents:
            p, s = parents[frame]
            chain.append((p, frame, s))
            frame = p
        if frame != base:
            # the base is not above the laser in the log's tree: one edge base -> laser
            chain = [(base, laser, bool(tf.is_static_chain(base, laser)))]
        if not self._static_sent:
            own = {self.map_frame, self.odom_frame, base}
            chain += [(p, c, True) for p, c, s in tf.edges() if s and c not in own and (p, c, True) not in chain]
        static, dynamic = [], []
        for p, c, s in chain:
            if s and (p, c) not in self._static_sent:
                try:
                    static.append((p, c, tf.lookup(p, c, t)))
                except TfError:
                    continue
                self._static_sent.add((p, c))
            elif not s:
                dynamic.append((p, c))
        if static:
            self._write_raw("/tf_static", t, msgs.tf_cdr(t, static))
        return dynamic

    def _write_tf(self, t: int, rec: Any, base: str, laser: str) -> None:
        from tagloc_cli.logs.tf import TfError

        x, y, yaw = (float(v) for v in rec.pose)
        ox, oy, oyaw = (float(v) for v in rec.odom_pose)
        # map -> odom = (map -> base) ∘ (odom -> base)⁻¹, in plain floats (one update's worth)
        dyaw = yaw - oyaw
        c, s = math.cos(dyaw), math.sin(dyaw)
        map_odom = (x - (c * ox - s * oy), y - (s * ox + c * oy), math.atan2(math.sin(dyaw), math.cos(dyaw)))
        edges: list[tuple[str, str, Any]] = [(self.map_frame, self.odom_frame, map_odom),
                                             (self.odom_frame, base, (ox, oy, oyaw))]
        for p, ch in self._mounts.get(laser, []):
            try:
                edges.append((p, ch, self._tf.lookup(p, ch, t)))
            except TfError:
                continue
        self._write_raw("/tf", t, msgs.tf_cdr(t, edges))

    # ------------------------------------------------------------------ ground truth, errors

    def _gt_at(self, t: int) -> np.ndarray | None:
        """The ground truth at ``t`` from the recent samples: exact, or interpolated between two
        samples at most 1.5 of its median periods apart (the evaluation's automatic gap)."""
        from tagloc_cli.evaluation.association import AUTO_GAP_PERIODS, MIN_AUTO_MAX_GAP_S

        recent = self._gt_recent
        # update stamps trail the newest ground truth by little: search from the end
        i = len(recent) - 1
        while i >= 0 and recent[i][0] > t:
            i -= 1
        if i < 0:
            return None
        s0, p0 = recent[i]
        if s0 == t:
            return p0
        if i + 1 >= len(recent):
            return None
        s1, p1 = recent[i + 1]
        if self._gap_ns is None or len(self._gt_periods) < 64:
            periods = [d for d in self._gt_periods if d > 0]
            self._gap_ns = max(MIN_AUTO_MAX_GAP_S * 1e9,
                               AUTO_GAP_PERIODS * float(np.median(periods)) if periods else 0.0)
        if s1 - s0 > self._gap_ns:
            return None
        return np.asarray(geo.se2_interpolate(p0, p1, (t - s0) / (s1 - s0)), dtype=np.float64)

    def _errors(self, t: int, est: np.ndarray) -> None:
        gt = self._gt_at(t)
        if gt is None:
            return
        self._write_raw("/tagloc/ground_truth/pose", t, msgs.pose_stamped_cdr(t, self.map_frame, gt))
        self._write_raw("/tagloc/error/position_m", t, msgs.float64_cdr(math.hypot(est[0] - gt[0], est[1] - gt[1])))
        self._write_raw("/tagloc/error/yaw_rad", t, msgs.float64_cdr(abs(float(geo.wrap_angle(est[2] - gt[2])))))

    # ------------------------------------------------------------------ tags

    def _fixes(self, t: int, fusion: Any) -> None:
        log = fusion.policy.fixes_log
        new = log[self._fixes_seen:]
        self._fixes_seen = len(log)
        if not new:
            return
        markers = []
        mode = fusion.p.tag_update
        for f in new:
            outcome = fix_outcome(str(f.get("action", "")), mode)
            r, g, b = _OUTCOME_COLOURS[outcome]
            p = np.asarray(f["pose"], dtype=np.float64)
            self._fix_id += 1
            markers.append(msgs.marker(self.store, t, self.map_frame, outcome, self._fix_id, msgs.MARKER_ARROW,
                                       msgs.pose_msg(self.store, p), (0.5, 0.08, 0.08), (r, g, b, 1.0),
                                       lifetime_ns=_FIX_LIFETIME_NS))
            ids = ",".join(str(i) for i in f.get("tags", []))
            label = msgs.pose_msg(self.store, (np.array([p[0], p[1], 0.3]), np.array([0.0, 0.0, 0.0, 1.0])))
            markers.append(msgs.marker(self.store, t, self.map_frame, f"{outcome}_label", self._fix_id,
                                       msgs.MARKER_TEXT, label, (0.0, 0.0, 0.15), (r, g, b, 1.0),
                                       text=f"tag {ids}: {outcome}", lifetime_ns=_FIX_LIFETIME_NS))
        self._write("/tagloc/tag_fixes", t, self.store.types["visualization_msgs/msg/MarkerArray"](markers=markers))
