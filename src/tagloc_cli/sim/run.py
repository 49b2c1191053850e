"""``simulate(config, out_path)``: one world, one trajectory, all sensors, one ROS log.

Topics (ROS1 / ROS2 type names as the format needs):

==============================  ===========================  ===============================
topic                           type                         frames
==============================  ===========================  ===============================
/tf_static (once, at start)     tf2_msgs/TFMessage           base_link -> laser,
                                                             base_link -> camera_link ->
                                                             camera_optical_frame
/tf                             tf2_msgs/TFMessage           odom -> base_link (odom rate)
/odom                           nav_msgs/Odometry            odom / base_link
/scan                           sensor_msgs/LaserScan        laser
/camera/image_raw/compressed    sensor_msgs/CompressedImage  camera_optical_frame
  (or /camera/image_raw, Image)
/camera/camera_info             sensor_msgs/CameraInfo       camera_optical_frame
/camera/detections (optional)   camera.detections' type      camera_optical_frame
  (sim.detections; camera.images false drops the images)
/ground_truth                   nav_msgs/Odometry            map / base_link (as Gazebo p3d)
==============================  ===========================  ===============================

Randomness: one ``numpy.random.default_rng(seed)``, split with ``Generator.spawn`` into four
child streams in a fixed order: laser, odometry, camera, spare (the spare's first child draws the
recorded detections' corner noise, so the images are the same with or without them). Each sensor draws the same
amount per message whatever its settings, so two runs that differ only in, say, the laser range
share the exact same odometry noise and image noise (the paper's low/high-range pair).

Record times: every message is recorded ``latency_ms`` after its header stamp (a fixed
per-sensor delay, as a real driver's processing adds); the log is written in record-time order.
"""

from __future__ import annotations

import heapq
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tagloc_cli import geometry as geo
from tagloc_cli.errors import OutputError, SimError
from tagloc_cli.io_utils import check_writable, make_parents
from tagloc_cli.log_files import LOG_SUFFIXES
from tagloc_cli.logs import build
from tagloc_cli.logs.writer import WRITE_FORMATS, LogWriter
from tagloc_cli.sim.camera import CameraRenderer, base_to_link
from tagloc_cli.sim.config import SimConfig
from tagloc_cli.sim.detections import DETECTION_TYPES, detection_array, seen_tags
from tagloc_cli.sim.laser import LaserSim
from tagloc_cli.sim.odometry import simulate_odometry
from tagloc_cli.sim.raycast import GridRaycaster
from tagloc_cli.sim.trajectory import Trajectory
from tagloc_cli.sim.worlds import World, get_world

Progress = Callable[[float, float], None]  # (simulated seconds done, total seconds)

# diff_drive_controller's default pose / twist covariance diagonals (x y z roll pitch yaw).
_ODOM_POSE_COV = np.diag([1e-3, 1e-3, 1e6, 1e6, 1e6, 3e-2]).reshape(36)
_ODOM_TWIST_COV = np.diag([1e-3, 1e-3, 1e6, 1e6, 1e6, 3e-2]).reshape(36)

@dataclass
class StageStats:
    frames: int = 0
    frames_with_tag: int = 0  # a tag drawn with its black square >= 12 px and >= 90% unhidden


@dataclass
class SimResult:
    out_path: Path
    format: str
    world: str
    duration_s: float
    wall_s: float
    bytes: int
    counts: dict[str, int]
    stages: dict[str, StageStats] = field(default_factory=dict)

    @property
    def realtime_factor(self) -> float:
        return self.duration_s / self.wall_s if self.wall_s > 0 else float("inf")


# The formats written as one file, and the suffix that file carries; the others are rosbag2 folders.
_FILE_SUFFIX = {"ros1": ".bag", "mcap": ".mcap", "mcap-ros1": ".mcap"}


def infer_format(path: Path | str, fmt: str | None = None) -> str:
    """The format to write at ``path``: ``fmt`` when given and consistent with the suffix,
    else from the suffix (ros1 for ``.bag``, mcap for ``.mcap``, a rosbag2 MCAP folder for no
    suffix). A suffix that names no log format, or contradicts ``fmt``, is refused: a
    ``--out x.txt`` silently becoming a rosbag2 folder named ``x.txt`` surprises everyone."""
    suffix = Path(path).suffix.lower()
    if fmt is not None and fmt not in WRITE_FORMATS:
        return fmt  # SimConfig.validate names the known formats
    if fmt is not None:
        want = _FILE_SUFFIX.get(fmt)
        if want is not None and suffix != want:
            raise SimError(f"output {str(path)!r}: --format {fmt} writes a {want} file; "
                           f"name it *{want} or drop --format")
        if want is None and suffix in LOG_SUFFIXES:
            raise SimError(f"output {str(path)!r}: --format {fmt} writes a rosbag2 folder, "
                           f"not a {suffix} file; drop the {suffix} suffix")
        return fmt
    if suffix == ".bag":
        return "ros1"
    if suffix == ".mcap":
        return "mcap"
    if suffix == ".db3":
        raise SimError(f"output {str(path)!r}: a rosbag2 sqlite3 log is a folder; drop the .db3 "
                       "suffix and pass --format ros2-sqlite3")
    if suffix:
        raise SimError(f"output {str(path)!r}: suffix {suffix!r} names no log format; expected .bag "
                       "(ROS1), .mcap (MCAP file) or no suffix (a rosbag2 folder), or pass --format")
    return "ros2-mcap"


def path_size(path: Path) -> int:
    if path.is_dir():
        return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
    return path.stat().st_size if path.exists() else 0


def _stamps(rate_hz: float, duration_ns: int) -> np.ndarray:
    n = int(np.floor(duration_ns * rate_hz / 1e9 + 1e-9)) + 1
    return np.rint(np.arange(n) * (1e9 / rate_hz)).astype(np.int64)


def _check_trajectory(world: World, traj: Trajectory, stamps_ns: np.ndarray) -> None:
    """The true poses must stay in free space (a bad kidnap or world edit would show here)."""
    m = world.occupancy_map()
    poses = traj.truth(stamps_ns)
    cells = m.world_to_cell(poses[:, :2])
    inside = m.in_bounds(cells)
    ok = np.zeros(len(poses), dtype=bool)
    ok[inside] = m.free[cells[inside, 1], cells[inside, 0]]
    clear = m.distance_at(poses[:, :2], 1.0) >= 0.25
    bad = np.nonzero(~(ok & clear))[0]
    if bad.size:
        i = int(bad[0])
        # A world from files (sim.map_world, no rectangles) has no --kidnap: its route is at fault.
        hint = ("shorten --duration or move --kidnap" if world.free else
                "keep the route 0.25 m from obstacles (rounded corners cut inside them)")
        raise SimError(
            f"world {world.name!r}: the robot would leave free space at t={stamps_ns[i] / 1e9:.2f} s "
            f"(pose {np.round(poses[i], 2).tolist()}); {hint}"
        )


def build_trajectory(config: SimConfig, world: World) -> Trajectory:
    kidnap_ns = None
    if config.kidnap_s is not None:
        if world.kidnap_transform is None:
            raise SimError(f"world {world.name!r} has no kidnap target; --kidnap works with the "
                           "symmetric world")
        kidnap_ns = round(config.kidnap_s * 1e9)
    return Trajectory(world.path, config.speed_mps, kidnap_ns=kidnap_ns,
                      kidnap_transform=world.kidnap_transform if kidnap_ns is not None else None)


def simulate(
    config: SimConfig,
    out_path: Path | str,
    progress: Progress | None = None,
    *,
    force: bool = False,
    world: World | None = None,
) -> SimResult:
    """Simulate ``config`` and write the log to ``out_path`` (atomically); returns statistics.

    ``world`` replaces the built-in world ``config.world`` names (``sim.map_world``: a map, a
    tag map and a route from files). Refuses an existing ``out_path`` unless ``force``. On any
    failure nothing is left under ``out_path`` (an existing file there is kept).
    """
    wall0 = time.perf_counter()
    config.validate()
    if world is None:
        world = get_world(config.world)
    out = Path(out_path)
    if (out.exists() or out.is_symlink()) and not force:
        raise OutputError(f"output {str(out)!r} exists; pass --force to overwrite it")
    check_writable(out)
    occ = world.occupancy_map()
    rc = GridRaycaster(occ)
    tagmap = world.tag_map()
    traj = build_trajectory(config, world)
    duration_s = config.duration_s if config.duration_s is not None else traj.natural_duration_s
    duration_ns = round(duration_s * 1e9)
    if config.kidnap_s is not None and config.kidnap_s >= duration_s:
        raise SimError(f"--kidnap {config.kidnap_s} s is not before the end of the run "
                       f"({duration_s:.1f} s)")

    laser_cfg, odom_cfg, cam_cfg, gt_cfg = config.laser, config.odom, config.camera, config.ground_truth
    t_scan = _stamps(laser_cfg.rate_hz, duration_ns)
    t_odom = _stamps(odom_cfg.rate_hz, duration_ns)
    t_gt = _stamps(gt_cfg.rate_hz, duration_ns)
    t_cam = _stamps(cam_cfg.rate_hz, duration_ns) if cam_cfg.rate_hz > 0 else np.zeros(0, np.int64)
    _check_trajectory(world, traj, np.union1d(t_gt, t_odom))

    rng = np.random.default_rng(config.seed)
    laser_rng, odom_rng, cam_rng, _spare = rng.spawn(4)

    laser = LaserSim(laser_cfg, rc)
    renderer = CameraRenderer(cam_cfg, rc, tagmap, world.wall_height_m) if t_cam.size else None
    odom_poses, odom_twists = simulate_odometry(odom_cfg, traj.kinematic(t_odom), t_odom, odom_rng)
    gt_poses = traj.truth(t_gt)
    gt_twists = traj.twist(t_gt)
    scan_poses = traj.truth(t_scan)
    # A camera clock running ahead by clock_offset_ms stamps at t the image taken at t - offset.
    cam_offset_ns = round(cam_cfg.clock_offset_ms * 1e6)
    cam_poses = traj.truth(t_cam - cam_offset_ns)
    blur_poses = _exposure_poses(traj, t_cam - cam_offset_ns, cam_cfg.motion_blur_exposure_ms)
    cam_s = traj.arc_length(t_cam)

    t0 = round(config.start_time_s * 1e9)
    base = config.base_frame
    cam_prefix = cam_cfg.topic_prefix.rstrip("/")
    raw_image = cam_cfg.image_format == "raw"
    image_topic = f"{cam_prefix}/image_raw" if raw_image else f"{cam_prefix}/image_raw/compressed"
    info_topic = f"{cam_prefix}/camera_info"
    tf_on = odom_cfg.publish_tf
    dets_kind = cam_cfg.detections
    dets_topic = f"{cam_prefix}/detections"
    # The detections' noise has a stream of its own: the images are the same with or without.
    dets_rng = _spare.spawn(1)[0]
    # The degradations' draws (spurious max-range beams, exposure gain, dropped frames): the
    # spare's second child, so that every sensor's own noise is the same with or without them.
    deg_laser_rng, deg_cam_rng = _spare.spawn(1)[0].spawn(2)
    sizes = {tid: t.size_m for tid, t in tagmap.tags.items()}
    dets_cam = None
    if dets_kind != "none" and renderer is not None:
        from tagloc_cli.tags.camera import CameraModel

        dets_cam = CameraModel(renderer.K, renderer.D, "plumb_bob", cam_cfg.width, cam_cfg.height)

    # Event queue: (record_ns, order, stream, index); order breaks ties deterministically.
    streams: list[tuple[str, np.ndarray, float]] = [
        ("odom", t_odom, odom_cfg.latency_ms),
        ("gt", t_gt, 0.0),
        ("scan", t_scan, laser_cfg.latency_ms),
        ("cam", t_cam, cam_cfg.latency_ms),
    ]
    heads: list[tuple[int, int, str, int]] = []
    lat_ns = {name: round(lat * 1e6) for name, _, lat in streams}
    stamps = {name: st for name, st, _ in streams}
    for order, (name, st, _lat) in enumerate(streams):
        if st.size:
            heads.append((t0 + int(st[0]) + lat_ns[name], order, name, 0))
    heapq.heapify(heads)

    counts: dict[str, int] = {}
    stages: dict[str, StageStats] = {name: StageStats() for name, _ in world.stages}
    K = renderer.K if renderer is not None else None

    def emit(w: LogWriter, topic: str, rec_ns: int, msg: Any) -> None:
        w.write(topic, rec_ns, msg)
        counts[topic] = counts.get(topic, 0) + 1

    try:
        with LogWriter(out, config.format, compression=(
                config.ros1_compression if config.format == "ros1" else None)) as w:
            s = w.store
            w.add_topic("/tf_static", "tf2_msgs/msg/TFMessage", latching=True)
            if tf_on:
                w.add_topic("/tf", "tf2_msgs/msg/TFMessage")
            w.add_topic(odom_cfg.topic, "nav_msgs/msg/Odometry")
            w.add_topic(laser_cfg.topic, "sensor_msgs/msg/LaserScan")
            if renderer is not None:
                if cam_cfg.images:
                    w.add_topic(image_topic, "sensor_msgs/msg/Image" if raw_image
                                else "sensor_msgs/msg/CompressedImage")
                if dets_kind != "none":
                    w.add_topic(dets_topic, DETECTION_TYPES[dets_kind])
                w.add_topic(info_topic, "sensor_msgs/msg/CameraInfo")
            w.add_topic(gt_cfg.topic, "nav_msgs/msg/Odometry")

            static: list[tuple[int, str, str, Any, Any]] = [(t0, base, laser_cfg.frame_id,
                       (laser_cfg.mount_x_m, laser_cfg.mount_y_m, laser_cfg.mount_z_m),
                       geo.quat_from_yaw(np.deg2rad(laser_cfg.mount_yaw_deg)))]
            if renderer is not None:
                t_link, q_link = base_to_link(cam_cfg)
                static.append((t0, base, cam_cfg.link_frame_id, t_link, q_link))
                static.append((t0, cam_cfg.link_frame_id, cam_cfg.frame_id, (0.0, 0.0, 0.0),
                               geo.OPTICAL_FROM_BODY_QUAT_XYZW))
            emit(w, "/tf_static", t0, build.tf_message(s, static))

            next_report = 0.0
            while heads:
                rec_ns, order, name, k = heapq.heappop(heads)
                st = stamps[name]
                if k + 1 < st.size:
                    heapq.heappush(heads, (t0 + int(st[k + 1]) + lat_ns[name], order, name, k + 1))
                stamp = t0 + int(st[k])
                if name == "odom":
                    p = odom_poses[k]
                    emit(w, odom_cfg.topic, rec_ns, build.odometry(
                        s, stamp, odom_cfg.frame_id, base, p, twist=odom_twists[k],
                        pose_cov=_ODOM_POSE_COV, twist_cov=_ODOM_TWIST_COV))
                    if tf_on:
                        emit(w, "/tf", rec_ns, build.tf_message(s, [(
                            stamp, odom_cfg.frame_id, base, (p[0], p[1], 0.0),
                            geo.quat_from_yaw(p[2]))]))
                elif name == "gt":
                    emit(w, gt_cfg.topic, rec_ns, build.odometry(
                        s, stamp, "map", base, gt_poses[k], twist=gt_twists[k]))
                elif name == "scan":
                    ranges = laser.scan(scan_poses[k], laser_rng, deg_laser_rng)
                    emit(w, laser_cfg.topic, rec_ns, build.laser_scan(
                        s, stamp, laser_cfg.frame_id, laser.angle_min, laser.angle_inc, ranges,
                        laser_cfg.range_min_m, laser_cfg.range_max_m,
                        scan_time_s=1.0 / laser_cfg.rate_hz))
                else:
                    assert renderer is not None and K is not None
                    # Two draws per frame whatever the settings: the gain, the drop.
                    gain = max(0.05, 1.0 + cam_cfg.exposure_noise * deg_cam_rng.standard_normal())
                    if deg_cam_rng.random() < cam_cfg.frame_drop_prob:
                        # Dropped: only its noise is drawn (the image noise stays aligned).
                        renderer.skip(cam_rng)
                        counts["camera_frames_dropped"] = counts.get("camera_frames_dropped", 0) + 1
                        continue
                    img, drawn = renderer.render(
                        cam_poses[k], cam_rng, gain=gain,
                        blur_poses=None if blur_poses is None else blur_poses[k])
                    if dets_kind != "none":
                        seen = seen_tags(drawn, sizes, K, renderer.D, cam_cfg.width,
                                         cam_cfg.height, cam_cfg.detection_sigma_px,
                                         cam_cfg.detection_min_side_px, dets_rng)
                        emit(w, dets_topic, rec_ns, detection_array(
                            s, dets_kind, stamp, cam_cfg.frame_id, tagmap.family, seen, dets_cam))
                    if cam_cfg.images:
                        if raw_image:
                            msg = build.image(s, stamp, cam_cfg.frame_id, img, "mono8")
                        else:
                            fmt = "png" if cam_cfg.image_format == "png" else "jpeg"
                            data = build.encode_image(img, fmt, cam_cfg.jpeg_quality)
                            msg = build.compressed_image(s, stamp, cam_cfg.frame_id, data, fmt)
                        emit(w, image_topic, rec_ns, msg)
                    emit(w, info_topic, rec_ns, build.camera_info(
                        s, stamp, cam_cfg.frame_id, cam_cfg.width, cam_cfg.height, K,
                        renderer.D, "plumb_bob"))
                    if stages:
                        stage = stages.setdefault(world.stage_at(float(cam_s[k])), StageStats())
                        stage.frames += 1
                        stage.frames_with_tag += any(
                            d.min_side_px >= 12 and d.visible_fraction >= 0.9 for d in drawn)
                done_s = (rec_ns - t0) / 1e9
                if progress is not None and done_s >= next_report:
                    progress(min(done_s, duration_s), duration_s)
                    next_report = done_s + 1.0
    except OSError as exc:
        reason = exc.strerror or str(exc)
        raise OutputError(f"cannot write log {str(out)!r}: {reason}") from None
    if progress is not None:
        progress(duration_s, duration_s)
    return SimResult(
        out_path=out,
        format=config.format,
        world=world.name,
        duration_s=duration_s,
        wall_s=time.perf_counter() - wall0,
        bytes=path_size(out),
        counts=counts,
        stages={k: v for k, v in stages.items() if v.frames},
    )


# Scenes averaged for a motion-blurred frame: the centre pose and these many others over the
# exposure (at 0.5 rad/s and 20 ms the image moves ~4 px; 7 samples keep each step under 1 px).
_BLUR_SAMPLES = 6  # even: the centre is the middle of _BLUR_SAMPLES + 1 evenly spaced times


def _exposure_poses(traj: Trajectory, capture_ns: np.ndarray, exposure_ms: float) -> np.ndarray | None:
    """(N, _BLUR_SAMPLES, 3) true poses over each frame's exposure, centred on its capture time
    (the centre itself excluded); None without motion blur."""
    if exposure_ms <= 0 or capture_ns.size == 0:
        return None
    half = 0.5 * exposure_ms * 1e6
    offsets = np.delete(np.linspace(-half, half, _BLUR_SAMPLES + 1), _BLUR_SAMPLES // 2)
    t = np.rint(capture_ns[:, None] + offsets[None, :]).astype(np.int64)
    return traj.truth(t.reshape(-1)).reshape(capture_ns.size, -1, 3)


def write_world_maps(world_name: str, out_dir: Path | str) -> list[Path]:
    """Write ``<world>.yaml`` + ``<world>.pgm`` and ``<world>_tags.yaml`` into ``out_dir``."""
    from tagloc_cli.maps import save_map
    from tagloc_cli.tagmap import save_tagmap

    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise OutputError(f"maps folder {str(out)!r} is a file, not a folder")
    make_parents(out / "maps")
    world = get_world(world_name)
    try:
        save_map(world.occupancy_map(), out / f"{world.name}.yaml")
        save_tagmap(world.tag_map(), out / f"{world.name}_tags.yaml")
    except OSError as exc:
        raise OutputError(f"cannot write maps into {str(out)!r}: {exc.strerror or exc}") from None
    return [out / f"{world.name}.yaml", out / f"{world.name}.pgm", out / f"{world.name}_tags.yaml"]


__all__ = ["SimResult", "StageStats", "infer_format", "simulate", "write_world_maps"]
