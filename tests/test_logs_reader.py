"""open_log / LogReader: every format gives the same events; roles; ordering; bad logs."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np
import pytest

from logbuild import (
    ALL_FORMATS,
    DT,
    FORMAT_IDS,
    N_SCANS,
    RANGE_MAX,
    RANGE_MIN,
    SCAN_INC,
    T0,
    K,
    _custom_type_log,
    _strip_definitions,
    gray_image,
    odom_pose,
    scan_ranges,
    write_log,
)
from tagloc_cli import geometry
from tagloc_cli.errors import LogError
from tagloc_cli.logs import (
    CameraInfoEvent,
    GroundTruthEvent,
    ImageEvent,
    LogWriter,
    OdomEvent,
    ScanEvent,
    TfEvent,
    build,
    open_log,
    typestore_for,
)
from tagloc_cli.logs.events import AngleCache, scan_event

EXPECTED_ROLES = {
    "scan": "/scan",
    "odom": "/odom",
    "image": "/camera/image_raw",
    "camera_info": "/camera/camera_info",
    "tf": "/tf",
    "tf_static": "/tf_static",
    "ground_truth": "/ground_truth",
}


def _summary(events: list) -> list[tuple]:
    """Comparable digest of an event list (NaN-safe)."""
    out = []
    for e in events:
        if isinstance(e, ScanEvent):
            out.append(("scan", e.stamp_ns, e.frame_id, np.nan_to_num(e.ranges_m, nan=-1).tobytes()))
        elif isinstance(e, OdomEvent):
            out.append(("odom", e.stamp_ns, e.frame_id, e.child_frame_id, e.pose.round(9).tobytes()))
        elif isinstance(e, GroundTruthEvent):
            out.append(("gt", e.stamp_ns, e.frame_id, e.pose.round(9).tobytes()))
        elif isinstance(e, ImageEvent):
            out.append(("img", e.stamp_ns, e.frame_id, e.gray().tobytes()))
        elif isinstance(e, CameraInfoEvent):
            out.append(("info", e.stamp_ns, e.K.tobytes(), e.D.tobytes()))
        elif isinstance(e, TfEvent):
            out.append(("tf", e.stamp_ns, e.static, tuple((s, p, c) for s, p, c, _ in e.transforms)))
    return out


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> list[tuple]:
    path = write_log(tmp_path_factory.mktemp("ref") / "ref", "ros2-mcap")
    with open_log(path) as r:
        return _summary(list(r.events()))


@pytest.mark.parametrize(("fmt", "kw", "name"), ALL_FORMATS, ids=FORMAT_IDS)
def test_every_format_reads_the_same_events(
    tmp_path: Path, fmt: str, kw: dict, name: str, reference: list[tuple]
) -> None:
    path = write_log(tmp_path / name, fmt, **kw)
    with open_log(path) as r:
        assert r.format == fmt
        assert r.roles == EXPECTED_ROLES
        assert r.topics["/scan"].count == N_SCANS
        assert r.topics["/scan"].msgtype == "sensor_msgs/msg/LaserScan"
        events = list(r.events())
        assert _summary(events) == reference
        stamps = [e.stamp_ns for e in events if not (isinstance(e, TfEvent) and e.static)]
        assert stamps == sorted(stamps)
        assert isinstance(events[0], TfEvent) and events[0].static
        assert r.stats.warnings == []


def test_event_contents(tmp_path: Path) -> None:
    path = write_log(tmp_path / "log.bag", "ros1")
    with open_log(path) as r:
        evs = list(r.events())
    scans = [e for e in evs if isinstance(e, ScanEvent)]
    assert [s.stamp_ns for s in scans] == [T0 + i * DT for i in range(N_SCANS)]
    s = scans[3]
    assert s.frame_id == "laser" and s.range_min_m == pytest.approx(RANGE_MIN)
    # odd increment pi/179 over 180 beams: the last beam is at +pi/2
    assert s.angles_rad.shape == (180,)
    np.testing.assert_allclose(s.angles_rad[[0, -1]], [-np.pi / 2, np.pi / 2], atol=1e-6)
    np.testing.assert_allclose(np.diff(s.angles_rad), np.float32(SCAN_INC), rtol=1e-12)
    # REP-117: nan, -inf, below min -> nan; min and max kept; beyond max and +inf -> +inf
    assert np.isnan(s.ranges_m[:3]).all()
    assert s.ranges_m[3] == pytest.approx(RANGE_MIN) and s.ranges_m[4] == pytest.approx(RANGE_MAX)
    assert s.ranges_m[5] == np.inf and s.ranges_m[6] == np.inf
    np.testing.assert_allclose(s.ranges_m[7:], scan_ranges(3)[7:], rtol=1e-6)
    assert s.ranges_m.dtype == np.float64 and s.angles_rad.dtype == np.float64

    odom = [e for e in evs if isinstance(e, OdomEvent)][4]
    np.testing.assert_allclose(odom.pose, odom_pose(4), atol=1e-9)
    np.testing.assert_allclose(odom.pose_se3, geometry.se3_from_se2(odom_pose(4)), atol=1e-9)
    np.testing.assert_allclose(odom.twist, [1.0, 0.0, 0.5])
    assert odom.pose_cov.shape == (6, 6) and odom.pose_cov[5, 5] == 0.02
    assert (odom.frame_id, odom.child_frame_id) == ("odom", "base_link")

    gt = [e for e in evs if isinstance(e, GroundTruthEvent)][2]
    np.testing.assert_allclose(gt.pose, [1.0 + 0.2, 0.04, 0.1], atol=1e-9)
    assert gt.frame_id == "map" and gt.child_frame_id == ""

    img = next(e for e in evs if isinstance(e, ImageEvent))
    assert (img.encoding, img.width, img.height, img.step) == ("mono8", 64, 48, 68)
    np.testing.assert_array_equal(img.gray(), gray_image(0))
    np.testing.assert_array_equal(img.bgr()[:, :, 1], gray_image(0))

    info = next(e for e in evs if isinstance(e, CameraInfoEvent))
    np.testing.assert_array_equal(info.K, K)
    assert info.P.shape == (3, 4) and info.distortion_model == "plumb_bob"
    assert (info.width, info.height) == (64, 48)


@pytest.mark.parametrize("fmt", ["ros1", "mcap"])
def test_fast_scan_path_matches_rosbags_decoding(tmp_path: Path, fmt: str) -> None:
    path = write_log(tmp_path / ("log.bag" if fmt == "ros1" else "log.mcap"), fmt)
    with open_log(path) as r:
        fast = list(r.events({"scan"}))
        cache = AngleCache()
        slow = [
            scan_event(m, t, m.header.stamp.sec * 10**9 + m.header.stamp.nanosec, cache)
            for t, _, m in r.messages(["/scan"])
        ]
    assert len(fast) == len(slow) == N_SCANS
    for a, b in zip(fast, slow, strict=True):
        assert (a.stamp_ns, a.frame_id, a.range_min_m, a.range_max_m) == (
            b.stamp_ns,
            b.frame_id,
            b.range_min_m,
            b.range_max_m,
        )
        assert (a.angle_min_rad, a.angle_increment_rad) == (b.angle_min_rad, b.angle_increment_rad)
        np.testing.assert_array_equal(a.ranges_m, b.ranges_m)
        np.testing.assert_array_equal(a.angles_rad, b.angles_rad)


def test_time_range_and_role_subset(tmp_path: Path) -> None:
    path = write_log(tmp_path / "log", "ros2-sqlite3")
    with open_log(path) as r:
        evs = list(r.events({"scan", "odom"}, start_ns=T0 + 2 * DT, end_ns=T0 + 4 * DT))
    assert sorted({type(e).__name__ for e in evs}) == ["OdomEvent", "ScanEvent"]
    assert sorted({e.stamp_ns for e in evs}) == [T0 + 2 * DT, T0 + 3 * DT]


def test_log_without_definitions_reads_through_default_typestore(
    tmp_path: Path, reference: list[tuple]
) -> None:
    path = write_log(tmp_path / "log", "ros2-sqlite3")
    _strip_definitions(path)
    from rosbags.highlevel import AnyReader

    with pytest.raises(Exception, match="no type definitions"), AnyReader([path]):
        pass
    with open_log(path) as r:
        assert r.roles == EXPECTED_ROLES
        assert _summary(list(r.events())) == reference


def test_type_without_definition(tmp_path: Path) -> None:
    path = tmp_path / "custom"
    _custom_type_log(path)
    with open_log(path) as r:
        assert r.topics["/custom"].has_definition is False
        assert r.topics["/scan"].has_definition is True
        assert r.roles == {"scan": "/scan"}
        with pytest.raises(LogError, match=r"'tagloc_test/msg/Reading' of topic '/custom' has no definition"):
            list(r.messages(["/custom"]))
    with pytest.raises(LogError, match="has no definition"):
        open_log(path, topics={"scan": "/custom"})


def _two_scans(path: Path) -> None:
    s = typestore_for("mcap")
    with LogWriter(path, "mcap") as w:
        for topic in ("/front/scan", "/rear/scan"):
            w.add_topic(topic, "sensor_msgs/msg/LaserScan")
            w.write(topic, T0, build.laser_scan(s, T0, "laser", 0.0, 0.1, [1.0, 2.0], 0.1, 5.0))
        w.add_topic("/chatter", "std_msgs/msg/String")
        w.write("/chatter", T0, s.types["std_msgs/msg/String"](data="hi"))


def test_roles_ambiguous_absent_and_chosen(tmp_path: Path) -> None:
    path = tmp_path / "two.mcap"
    _two_scans(path)
    with open_log(path) as r:
        assert "scan" not in r.roles
        assert r.ambiguous == {"scan": ["/front/scan", "/rear/scan"]}
        with pytest.raises(LogError, match=r"ambiguous.*'/front/scan', '/rear/scan'.*--scan-topic"):
            r.topic_for("scan")
        with pytest.raises(LogError, match="ambiguous"):
            list(r.events({"scan"}))
        with pytest.raises(LogError, match="no odom topic"):
            r.topic_for("odom")
    with open_log(path, topics={"scan": "/rear/scan"}) as r:
        assert r.roles["scan"] == "/rear/scan"
        (e,) = list(r.events({"scan"}))
        assert e.topic == "/rear/scan"
    with open_log(path) as r:  # chosen after opening: the same roles, the same checks
        r.choose("scan", "/front/scan")
        assert r.roles["scan"] == "/front/scan" and "scan" not in r.ambiguous
        assert r.chosen == {"scan": "/front/scan"}
        (e,) = list(r.events({"scan"}))
        assert e.topic == "/front/scan"
        with pytest.raises(LogError, match="is 'std_msgs/msg/String'; role 'scan' needs"):
            r.choose("scan", "/chatter")
    with pytest.raises(LogError, match=r"topic '/side/scan' \(scan\) not in .*available: \['/chatter'"):
        open_log(path, topics={"scan": "/side/scan"})
    with pytest.raises(LogError, match="is 'std_msgs/msg/String'; role 'scan' needs"):
        open_log(path, topics={"scan": "/chatter"})
    with pytest.raises(LogError, match="unknown role 'lidar'"):
        open_log(path, topics={"lidar": "/rear/scan"})


def test_role_rules() -> None:
    from tagloc_cli.logs.roles import detect_roles

    roles, amb = detect_roles(
        {
            "/scan": "sensor_msgs/LaserScan",
            "/scan_filtered": "sensor_msgs/msg/LaserScan",
            "/odom": "nav_msgs/Odometry",
            "/odometry/filtered": "nav_msgs/msg/Odometry",
            "/base_pose_ground_truth": "nav_msgs/msg/Odometry",
            "/amcl_pose": "geometry_msgs/msg/PoseWithCovarianceStamped",
            "/cam/image_raw": "sensor_msgs/msg/Image",
            "/cam/image_raw/compressed": "sensor_msgs/msg/CompressedImage",
            "/cam/depth/image_raw": "sensor_msgs/msg/Image",
            "/cam/camera_info": "sensor_msgs/msg/CameraInfo",
            "/cam/depth/camera_info": "sensor_msgs/msg/CameraInfo",
            "/tf": "tf2_msgs/msg/TFMessage",
            "/tf_static": "tf2_msgs/TFMessage",
        }
    )
    assert amb == {}
    assert roles == {
        "scan": "/scan",
        "odom": "/odom",
        "ground_truth": "/base_pose_ground_truth",
        "image": "/cam/image_raw",
        "camera_info": "/cam/camera_info",
        "tf": "/tf",
        "tf_static": "/tf_static",
    }
    roles, amb = detect_roles(
        {
            "/mocap/robot/pose": "geometry_msgs/msg/PoseStamped",
            "/goal_pose": "geometry_msgs/msg/PoseStamped",
            "/a/odom": "nav_msgs/msg/Odometry",
            "/b/odom": "nav_msgs/msg/Odometry",
            "/cam/image_raw/compressed": "sensor_msgs/msg/CompressedImage",
        }
    )
    assert roles == {"ground_truth": "/mocap/robot/pose", "image": "/cam/image_raw/compressed"}
    assert amb == {"odom": ["/a/odom", "/b/odom"]}


def _lagged_log(path: Path, lag_ns: int, n: int = 20) -> None:
    """Scans on time; odom stamped lag_ns before its record time."""
    s = typestore_for("ros2-mcap")
    with LogWriter(path, "ros2-mcap") as w:
        w.add_topic("/scan", "sensor_msgs/msg/LaserScan")
        w.add_topic("/odom", "nav_msgs/msg/Odometry")
        for i in range(n):
            t = T0 + i * 50_000_000
            w.write("/scan", t, build.laser_scan(s, t, "laser", 0.0, 0.1, [1.0, 2.0], 0.1, 5.0))
            w.write("/odom", t, build.odometry(s, t - lag_ns, "odom", "base_link", (i, 0, 0)))


def test_stamp_reordering_within_window(tmp_path: Path) -> None:
    path = tmp_path / "lag"
    _lagged_log(path, lag_ns=230_000_000)
    with open_log(path) as r:
        evs = list(r.events({"scan", "odom"}))
        assert len(evs) == 40
        stamps = [e.stamp_ns for e in evs]
        assert stamps == sorted(stamps)
        # record order would put odom i after scan i; stamp order interleaves them
        assert isinstance(evs[0], OdomEvent) and evs[0].stamp_ns == T0 - 230_000_000
        assert r.stats.late_dropped == {} and r.stats.stamp_mismatch == {}


def test_late_messages_dropped_counted_and_window_grows(tmp_path: Path) -> None:
    path = tmp_path / "lag"
    _lagged_log(path, lag_ns=1_200_000_000, n=60)
    with open_log(path) as r:
        evs = list(r.events({"scan", "odom"}))
        stamps = [e.stamp_ns for e in evs]
        assert stamps == sorted(stamps)
        dropped = r.stats.late_dropped.get("/odom", 0)
        assert 0 < dropped < 30  # only the first odom messages, until the window covers the lag
        assert len(evs) == 120 - dropped
        assert r.stats.stamp_mismatch["/odom"] == 60
        text = " ".join(r.stats.warnings)
        assert "differ by -1.200 s" in text and "dropped" in text
        assert len(r.stats.warnings) == 2  # reported once per kind and topic


def test_backwards_stamps_counted(tmp_path: Path) -> None:
    s = typestore_for("mcap")
    path = tmp_path / "back.mcap"
    with LogWriter(path, "mcap") as w:
        w.add_topic("/scan", "sensor_msgs/msg/LaserScan")
        for i, st in enumerate([0, 100, 50, 200, 300]):
            t = T0 + i * 100_000_000
            w.write("/scan", t, build.laser_scan(s, T0 + st * 1_000_000, "l", 0.0, 0.1, [1.0], 0.1, 5.0))
    with open_log(path) as r:
        evs = list(r.events({"scan"}))
        assert [e.stamp_ns - T0 for e in evs] == [0, 50_000_000, 100_000_000, 200_000_000, 300_000_000]
        assert r.stats.backwards == {"/scan": 1}


def test_scan_topics_fills_stamps_frames(tmp_path: Path) -> None:
    path = write_log(tmp_path / "log.mcap", "mcap-ros1")
    with open_log(path) as r:
        infos = r.scan_topics()
    assert infos["/scan"].first_stamp_ns == T0 and infos["/scan"].last_stamp_ns == T0 + 5 * DT
    assert infos["/scan"].frame_ids == ("laser",)
    assert infos["/camera/image_raw"].count == 3
    assert infos["/tf_static"].frame_ids == ("base_link", "camera_link")


def test_tf_buffer_from_log(tmp_path: Path) -> None:
    path = write_log(tmp_path / "log.bag", "ros1", compression="lz4")
    with open_log(path) as r:
        tf = r.tf_buffer()
        assert tf is r.tf_buffer()
    assert ("base_link", "laser", True) in tf.edges() and ("odom", "base_link", False) in tf.edges()
    T = tf.lookup("base_link", "camera_optical_frame", None)
    # optical z axis (forward) is base_link +x
    np.testing.assert_allclose(T[:3, 2], [1.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(T[:3, 3], [0.1, 0.0, 0.5], atol=1e-12)
    mid = tf.lookup("odom", "laser", T0 + DT // 2)
    np.testing.assert_allclose(mid[0, 3], 0.05 + 0.2 * np.cos(0.025), atol=1e-9)


# --------------------------------------------------------------------------- bad logs


def test_missing_and_not_a_log(tmp_path: Path) -> None:
    with pytest.raises(LogError, match="does not exist"):
        open_log(tmp_path / "nope.bag")
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"hello world, not a bag")
    with pytest.raises(LogError, match="is not a ROS log"):
        open_log(junk)
    (tmp_path / "folder").mkdir()
    with pytest.raises(LogError, match=r"without metadata\.yaml"):
        open_log(tmp_path / "folder")


@pytest.mark.parametrize(
    ("fmt", "name"),
    [
        ("ros1", "log.bag"),
        ("ros2-sqlite3", "log"),
        ("ros2-mcap", "log"),
        ("mcap", "log.mcap"),
        ("mcap-ros1", "log.mcap"),
    ],
)
def test_truncated_log_fails_with_one_line(tmp_path: Path, fmt: str, name: str) -> None:
    path = write_log(tmp_path / name, fmt)
    data_file = path if path.is_file() else next(p for p in path.iterdir() if p.suffix in {".db3", ".mcap"})
    data = data_file.read_bytes()
    data_file.write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(LogError) as info, open_log(path) as r:
        list(r.events())
    msg = str(info.value)
    assert "\n" not in msg and str(path.name) in msg
    assert "truncated or corrupted" in msg or "malformed" in msg


@pytest.mark.parametrize("topic", ["/odom", "/scan"])
def test_corrupt_message_is_log_error(tmp_path: Path, topic: str) -> None:
    path = write_log(tmp_path / "log", "ros2-sqlite3")
    con = sqlite3.connect(next(path.glob("*.db3")))
    con.execute(
        "UPDATE messages SET data = substr(data, 1, 30) WHERE id = (SELECT MIN(m.id) FROM "
        "messages m JOIN topics t ON m.topic_id = t.id WHERE t.name = ?)",
        (topic,),
    )
    con.commit()
    con.close()
    with open_log(path) as r, pytest.raises(LogError, match=f"topic '{topic}': corrupt message"):
        list(r.events())


def test_zero_header_stamp_takes_record_time(tmp_path: Path) -> None:
    s = typestore_for("ros1")
    path = tmp_path / "zero.bag"
    with LogWriter(path, "ros1") as w:
        w.add_topic("/odom", "nav_msgs/msg/Odometry")
        for i in range(3):
            w.write("/odom", T0 + i * DT, build.odometry(s, 0, "odom", "base_link", (i, 0, 0)))
    with open_log(path) as r:
        evs = list(r.events({"odom"}))
        assert [e.stamp_ns for e in evs] == [T0, T0 + DT, T0 + 2 * DT]
        assert r.stats.zero_stamp == {"/odom": 3} and len(r.stats.warnings) == 1
