"""Tiny logs for the log tests: the same content written in every format."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import cv2
import numpy as np
import yaml

from tagloc_cli.logs import LogWriter, build, typestore_for

#: (fmt, writer kwargs, file name)
ALL_FORMATS = [
    ("ros1", {}, "log.bag"),
    ("ros1", {"compression": "bz2"}, "log.bag"),
    ("ros1", {"compression": "lz4"}, "log.bag"),
    ("ros2-sqlite3", {}, "log"),
    ("ros2-mcap", {}, "log"),
    ("ros2-mcap", {"max_messages_per_file": 12}, "log"),
    ("ros2-sqlite3", {"max_messages_per_file": 12}, "log"),
    ("mcap", {}, "log.mcap"),
    ("mcap-ros1", {}, "log.mcap"),
]

FORMAT_IDS = [
    f"{f}{'-' + '-'.join(f'{k}{v}' for k, v in kw.items()) if kw else ''}" for f, kw, _ in ALL_FORMATS
]

T0 = 1_700_000_000_000_000_000
DT = 100_000_000  # 10 Hz
N_SCANS = 6
SCAN_INC = np.pi / 179  # 180 beams over 180 degrees, as real drivers do
RANGE_MIN, RANGE_MAX = 0.1, 10.0

K = np.array([[60.0, 0.0, 32.0], [0.0, 60.0, 24.0], [0.0, 0.0, 1.0]])
D = np.array([0.01, -0.02, 0.0, 0.0, 0.0])
OPTICAL_Q = (-0.5, 0.5, -0.5, 0.5)


def scan_ranges(i: int) -> np.ndarray:
    r = np.linspace(0.5, 9.5, 180) + 0.01 * i
    # REP-117 specials at fixed beams
    r[0] = np.nan
    r[1] = -np.inf
    r[2] = 0.05  # below range_min -> invalid
    r[3] = RANGE_MIN  # exactly range_min -> valid
    r[4] = RANGE_MAX  # exactly range_max -> kept
    r[5] = 10.5  # beyond range_max -> +inf
    r[6] = np.inf
    return r


def room_ranges(x: float, y: float, yaw: float | np.ndarray, angles: np.ndarray,
                inset_m: float = 0.05) -> np.ndarray:
    """Ranges from (x, y) along yaw + angles to the inner walls of a 4 m x 3 m room whose walls'
    inner faces are ``inset_m`` in from its edges (0.05: the room of the replay and de-skew
    tests)."""
    a = yaw + angles
    c, sn = np.cos(a), np.sin(a)
    lo, hx, hy = inset_m, 4.0 - inset_m, 3.0 - inset_m
    with np.errstate(divide="ignore"):
        tx = np.where(c > 0, (hx - x) / c, np.where(c < 0, (lo - x) / c, np.inf))
        ty = np.where(sn > 0, (hy - y) / sn, np.where(sn < 0, (lo - y) / sn, np.inf))
    return np.minimum(tx, ty)


def gray_image(i: int) -> np.ndarray:
    yy, xx = np.mgrid[0:48, 0:64]
    return ((xx * 3 + yy * 2 + i * 7) % 256).astype(np.uint8)


def odom_pose(i: int) -> tuple[float, float, float]:
    return (0.1 * i, 0.02 * i, 0.05 * i)


def write_log(path: Path, fmt: str, *, image: str = "raw", **kw: object) -> Path:
    """Scans, odom, /tf (odom->base_link), /tf_static (base_link->laser, camera chain),
    an image topic (raw mono8 with padded rows, or compressed png), camera_info and
    ground truth (PoseStamped) on their usual names."""
    s = typestore_for(fmt)
    with LogWriter(path, fmt, **kw) as w:  # type: ignore[arg-type]
        w.add_topic("/tf_static", "tf2_msgs/msg/TFMessage", latching=True)
        w.add_topic("/scan", "sensor_msgs/msg/LaserScan")
        w.add_topic("/odom", "nav_msgs/msg/Odometry")
        w.add_topic("/tf", "tf2_msgs/msg/TFMessage")
        img_topic = "/camera/image_raw" if image == "raw" else "/camera/image_raw/compressed"
        img_type = "sensor_msgs/msg/Image" if image == "raw" else "sensor_msgs/msg/CompressedImage"
        w.add_topic(img_topic, img_type)
        w.add_topic("/camera/camera_info", "sensor_msgs/msg/CameraInfo")
        w.add_topic("/ground_truth", "geometry_msgs/msg/PoseStamped")
        w.write(
            "/tf_static",
            T0,
            build.tf_message(
                s,
                [
                    (T0, "base_link", "laser", (0.2, 0.0, 0.3), (0, 0, 0, 1)),
                    (T0, "base_link", "camera_link", (0.1, 0.0, 0.5), (0, 0, 0, 1)),
                    (T0, "camera_link", "camera_optical_frame", (0, 0, 0), OPTICAL_Q),
                ],
            ),
        )
        for i in range(N_SCANS):
            t = T0 + i * DT
            w.write(
                "/scan",
                t,
                build.laser_scan(
                    s,
                    t,
                    "laser",
                    -np.pi / 2,
                    SCAN_INC,
                    scan_ranges(i),
                    RANGE_MIN,
                    RANGE_MAX,
                    scan_time_s=0.1,
                ),
            )
            w.write(
                "/odom",
                t,
                build.odometry(
                    s,
                    t,
                    "odom",
                    "base_link",
                    odom_pose(i),
                    twist=(1.0, 0.0, 0.5),
                    pose_cov=np.diag([0.01, 0.01, 0, 0, 0, 0.02]),
                ),
            )
            x, y, yaw = odom_pose(i)
            w.write(
                "/tf",
                t,
                build.tf_message(
                    s, [(t, "odom", "base_link", (x, y, 0.0), (0, 0, np.sin(yaw / 2), np.cos(yaw / 2)))]
                ),
            )
            w.write("/ground_truth", t, build.pose_stamped(s, t, "map", (1.0 + x, y, yaw)))
            if i % 2 == 0:
                if image == "raw":
                    msg = build.image(
                        s, t, "camera_optical_frame", gray_image(i), "mono8", row_padding_bytes=4
                    )
                else:
                    ok, buf = cv2.imencode(".png", gray_image(i))
                    assert ok
                    msg = build.compressed_image(s, t, "camera_optical_frame", buf.tobytes(), "png")
                w.write(img_topic, t, msg)
                w.write(
                    "/camera/camera_info", t, build.camera_info(s, t, "camera_optical_frame", 64, 48, K, D)
                )
    return path


def _strip_definitions(bag: Path) -> None:
    db = next(bag.glob("*.db3"))
    con = sqlite3.connect(db)
    con.execute("DELETE FROM message_definitions")
    con.execute("UPDATE topics SET type_description_hash = ''")
    con.commit()
    con.close()
    meta = bag / "metadata.yaml"
    info = yaml.safe_load(meta.read_text())
    for t in info["rosbag2_bagfile_information"]["topics_with_message_count"]:
        t["topic_metadata"].pop("type_description_hash", None)
    meta.write_text(yaml.safe_dump(info))


def _custom_type_log(path: Path) -> None:
    """A db3 with a LaserScan and a custom type, definitions stripped."""
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Bag2Writer
    from rosbags.typesys import get_types_from_msg

    store = typestore_for("ros2-sqlite3")
    scan = build.laser_scan(store, T0, "laser", 0.0, 0.1, [1.0, 2.0], 0.1, 5.0)
    custom_def = "float64 value"
    with Bag2Writer(path, version=9, storage_plugin=StoragePlugin.SQLITE3) as w:
        c1 = w.add_connection("/scan", "sensor_msgs/msg/LaserScan", typestore=store)
        c2 = w.add_connection("/custom", "tagloc_test/msg/Reading", msgdef=custom_def, rihs01="x")
        w.write(c1, T0, store.serialize_cdr(scan, "sensor_msgs/msg/LaserScan"))
        w.write(c2, T0, b"\x00\x01\x00\x00" + np.float64(1.5).tobytes())
    assert get_types_from_msg(custom_def, "tagloc_test/msg/Reading")
    _strip_definitions(path)


def sim_corridor_config(d: Path, seed: int, duration_s: float) -> object:
    """A short run of the simulator's corridor world (its maps written into ``d``), 0.6 m/s and a
    5 m laser: the config, for a test to adjust before ``simulate``."""
    from tagloc_cli.sim.config import SimConfig
    from tagloc_cli.sim.run import write_world_maps

    write_world_maps("corridor", d)
    cfg = SimConfig(world="corridor", seed=seed, format="ros1", speed_mps=0.6, duration_s=duration_s)
    cfg.laser.range_max_m = 5.0
    return cfg


def count_read_ahead_batches(monkeypatch: object) -> list[int]:
    """A list that gets each read-ahead batch's frame count (fusion.fixes.FrameFixes._build)."""
    from tagloc_cli.fusion.fixes import FrameFixes

    built: list[int] = []
    real = FrameFixes._build

    def counted(self: FrameFixes, chunk_events: list[object], detected: list[object] | None = None) -> None:
        built.append(len(chunk_events))
        real(self, chunk_events, detected)

    monkeypatch.setattr(FrameFixes, "_build", counted)  # type: ignore[attr-defined]
    return built


def spoil_images_ahead(monkeypatch: object, forecast: str, corrupt: bool) -> None:
    """The read-ahead tests' two troubles: ``forecast == "wrong"`` forecasts an update 0.1 s after
    each (so every foreseen frame is missed), ``corrupt`` makes every image whose stamp in ms is a
    multiple of 3 fail to decode."""
    import tagloc_cli.fusion.ahead as ahead_mod
    from tagloc_cli.errors import LogError
    from tagloc_cli.logs.events import ImageEvent

    if forecast == "wrong":
        monkeypatch.setattr(ahead_mod, "update_forecast",  # type: ignore[attr-defined]
                            lambda *a: lambda stamp, pose, limit: np.array([stamp + 100_000_000]))
    if corrupt:
        real_gray = ImageEvent.gray

        def gray(self: ImageEvent) -> np.ndarray:
            if (self.stamp_ns // 1_000_000) % 3 == 0:
                raise LogError(f"image at {self.stamp_ns}: corrupt (test)")
            return real_gray(self)

        monkeypatch.setattr(ImageEvent, "gray", gray)  # type: ignore[attr-defined]
