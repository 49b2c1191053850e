"""LogWriter and build: all formats round-trip through rosbags / mcap, atomic, deterministic."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader

from tagloc_cli.errors import LogError
from tagloc_cli.logs import LogWriter, build, typestore_for

FORMATS = [
    ("ros1", {}, "log.bag"),
    ("ros1", {"compression": "bz2"}, "log.bag"),
    ("ros1", {"compression": "lz4"}, "log.bag"),
    ("ros2-sqlite3", {}, "log"),
    ("ros2-mcap", {}, "log"),
    ("ros2-mcap", {"max_messages_per_file": 4}, "log"),
    ("ros2-sqlite3", {"max_messages_per_file": 4}, "log"),
    ("mcap", {}, "log.mcap"),
    ("mcap-ros1", {}, "log.mcap"),
]


def _write(path: Path, fmt: str, **kw: object) -> None:
    s = typestore_for(fmt)
    with LogWriter(path, fmt, **kw) as w:  # type: ignore[arg-type]
        w.add_topic("/scan", "sensor_msgs/LaserScan")
        w.add_topic("/odom", "nav_msgs/msg/Odometry")
        w.add_topic("/tf", "tf2_msgs/msg/TFMessage")
        w.add_topic("/camera_info", "sensor_msgs/msg/CameraInfo")
        for i in range(3):
            t = 1_000_000_000 + i * 100_000_000
            ranges = np.linspace(0.5, 2.0, 11) + i
            w.write("/scan", t, build.laser_scan(s, t, "laser", -1.0, 0.2, ranges, 0.1, 10.0))
            w.write("/odom", t, build.odometry(s, t, "odom", "base_link", (0.1 * i, 0.0, 0.2 * i)))
            w.write(
                "/tf",
                t,
                build.tf_message(s, [(t, "odom", "base_link", (0.1 * i, 0, 0), (0, 0, 0, 1))]),
            )
        w.write(
            "/camera_info",
            t,
            build.camera_info(s, t, "cam", 64, 48, np.diag([50.0, 50.0, 1.0]), [0.1, 0, 0, 0, 0]),
        )


def _digest(p: Path) -> str:
    h = hashlib.sha256()
    for f in sorted([p] if p.is_file() else p.rglob("*")):
        if f.is_file():
            h.update(f.name.encode())
            h.update(f.read_bytes())
    return h.hexdigest()


def _read_raw(path: Path, fmt: str) -> list[tuple[str, int, object]]:
    s = typestore_for(fmt)
    if fmt == "mcap-ros1":
        out = []
        with path.open("rb") as f:
            reader = make_reader(f)
            assert reader.get_header().profile == "ros1"
            for schema, channel, message in reader.iter_messages():
                assert schema is not None and schema.encoding == "ros1msg"
                assert channel.message_encoding == "ros1"
                pkg, name = schema.name.split("/")
                out.append(
                    (
                        channel.topic,
                        message.log_time,
                        s.deserialize_ros1(message.data, f"{pkg}/msg/{name}"),
                    )
                )
        return out
    with AnyReader([path], default_typestore=s) as r:
        return [(c.topic, t, r.deserialize(raw, c.msgtype)) for c, t, raw in r.messages()]


@pytest.mark.parametrize(("fmt", "kw", "name"), FORMATS)
def test_round_trip_and_determinism(tmp_path: Path, fmt: str, kw: dict, name: str) -> None:
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    pa, pb = tmp_path / "a" / name, tmp_path / "b" / name
    _write(pa, fmt, **kw)
    _write(pb, fmt, **kw)
    assert _digest(pa) == _digest(pb)
    # nothing but the target is left beside it
    assert sorted(x.name for x in (tmp_path / "a").iterdir()) == [name]
    if kw.get("max_messages_per_file"):
        files = sorted(x.name for x in pa.iterdir())
        suffix = ".mcap" if fmt == "ros2-mcap" else ".db3"
        assert files == [f"log_{i}{suffix}" for i in range(3)] + ["metadata.yaml"]
    msgs = _read_raw(pa, fmt)
    assert [m[0] for m in msgs[:3]] == ["/scan", "/odom", "/tf"]
    assert len(msgs) == 10
    scans = [m for topic, _, m in msgs if topic == "/scan"]
    np.testing.assert_allclose(scans[2].ranges, np.linspace(0.5, 2.0, 11) + 2, rtol=1e-6)  # type: ignore[attr-defined]
    assert scans[1].header.stamp.sec == 1 and scans[1].header.stamp.nanosec == 100_000_000  # type: ignore[attr-defined]
    odom = [m for topic, _, m in msgs if topic == "/odom"][2]
    assert odom.child_frame_id == "base_link"  # type: ignore[attr-defined]
    assert odom.pose.pose.orientation.z == pytest.approx(np.sin(0.2))  # type: ignore[attr-defined]
    info = next(m for topic, _, m in msgs if topic == "/camera_info")
    k = info.K if fmt in {"ros1", "mcap-ros1"} else info.k  # type: ignore[attr-defined]
    assert k[0] == 50.0


@pytest.mark.parametrize(("fmt", "name"), [("ros1", "x.bag"), ("ros2-mcap", "x"), ("mcap-ros1", "x.mcap")])
def test_exception_leaves_nothing(tmp_path: Path, fmt: str, name: str) -> None:
    s = typestore_for(fmt)
    with pytest.raises(RuntimeError), LogWriter(tmp_path / name, fmt) as w:
        w.add_topic("/scan", "sensor_msgs/msg/LaserScan")
        w.write("/scan", 5, build.laser_scan(s, 5, "laser", 0.0, 0.1, [1.0, 2.0], 0.1, 5.0))
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_writer_errors(tmp_path: Path) -> None:
    with pytest.raises(LogError, match="unknown log format 'ros3'"):
        LogWriter(tmp_path / "x", "ros3")
    with pytest.raises(LogError, match="max_messages_per_file needs a ros2"):
        LogWriter(tmp_path / "x.bag", "ros1", max_messages_per_file=3)
    s = typestore_for("ros2-mcap")
    with pytest.raises(LogError, match="not added"), LogWriter(tmp_path / "y", "ros2-mcap") as w:
        w.write("/scan", 1, build.header(s, 1, "x"))
    with (
        pytest.raises(LogError, match="expected 'sensor_msgs/msg/LaserScan'"),
        LogWriter(tmp_path / "z", "ros2-mcap") as w,
    ):
        w.add_topic("/scan", "sensor_msgs/LaserScan")
        w.write("/scan", 1, build.header(s, 1, "x"))
    assert sorted(x.name for x in tmp_path.iterdir()) == []


def test_build_hides_ros_differences() -> None:
    s1, s2 = typestore_for("ros1"), typestore_for("mcap")
    assert build.header(s1, 1_500_000_000, "a").seq == 0
    assert not hasattr(build.header(s2, 1_500_000_000, "a"), "seq")
    ci1 = build.camera_info(s1, 0, "c", 4, 3, np.eye(3), [0.0] * 5)
    ci2 = build.camera_info(s2, 0, "c", 4, 3, np.eye(3), [0.0] * 5)
    np.testing.assert_array_equal(ci1.P, ci2.p)
    assert ci1.P.reshape(3, 4)[2, 2] == 1.0 and ci1.P.reshape(3, 4)[2, 3] == 0.0
    img = build.image(
        s2,
        0,
        "c",
        np.arange(12, dtype=np.uint16).reshape(3, 4) * 300,
        "mono16",
        row_padding_bytes=2,
        is_bigendian=True,
    )
    assert img.step == 4 * 2 + 2 and img.data.size == 3 * img.step
    assert int(img.data[2]) * 256 + int(img.data[3]) == 300  # big-endian second pixel
    ps = build.pose_with_covariance_stamped(s1, 0, "map", ((1.0, 2.0, 0.5), (0, 0, 0, 1)), np.eye(6))
    assert ps.pose.pose.position.z == 0.5 and ps.pose.covariance[7] == 1.0


@pytest.mark.parametrize("fmt, kw", [("ros2-mcap", {}), ("ros2-sqlite3", {}),
                                     ("ros2-mcap", {"max_messages_per_file": 2})])
def test_rosbag2_latched_topics_offer_transient_local(tmp_path: Path, fmt: str, kw: dict) -> None:
    # tf2's static listener subscribes transient_local: 'ros2 bag play' republishes a topic with
    # the QoS recorded in metadata.yaml, so a /tf_static without it never reaches the listener
    import yaml

    T0 = 1_700_000_000_000_000_000

    s = typestore_for(fmt)
    path = tmp_path / "log"
    with LogWriter(path, fmt, **kw) as w:
        w.add_topic("/tf_static", "tf2_msgs/msg/TFMessage", latching=True)
        w.add_topic("/odom", "nav_msgs/msg/Odometry")
        w.write("/tf_static", T0, build.tf_message(s, [(T0, "base_link", "laser", (0.1, 0, 0.2), (0, 0, 0, 1))]))
        for i in range(3):
            w.write("/odom", T0 + i, build.odometry(s, T0 + i, "odom", "base_link", (0.1 * i, 0.0, 0.0)))
    meta = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    qos = {t["topic_metadata"]["name"]: t["topic_metadata"]["offered_qos_profiles"]
           for t in meta["topics_with_message_count"]}
    assert [(q["durability"], q["reliability"], q["history"], q["depth"]) for q in qos["/tf_static"]] == [
        ("transient_local", "reliable", "keep_last", 1)]
    assert qos["/odom"] == []  # volatile topics as before: rosbag2's default
    with AnyReader([path]) as r:  # rosbags reads it back
        assert {c.topic for c in r.connections} == {"/tf_static", "/odom"}
