"""A kept ROS1 Odometry topic turned into events at once (logs.fastodom) gives the events the
per-message parser and rosbags' decoding give, bit for bit, and falls back when the messages differ."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from tagloc_cli.logs import LogWriter, build, fastodom, open_log, tf_pass, typestore_for
from tagloc_cli.logs import events as ev
from tagloc_cli.logs.fastmsg import odom_parser

FIELDS = ("pose", "pose_se3", "twist", "pose_cov")


def _same(a: ev.OdomEvent, b: ev.OdomEvent) -> None:
    assert (a.stamp_ns, a.topic, a.frame_id, a.child_frame_id) == (b.stamp_ns, b.topic, b.frame_id,
                                                                   b.child_frame_id)
    for f in FIELDS:
        x, y = getattr(a, f), getattr(b, f)
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), f


def _raw_odom(stamp_ns: int, fid: bytes, child: bytes, values: np.ndarray) -> bytes:
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    return (struct.pack("<IiII", 7, sec, nsec, len(fid)) + fid + struct.pack("<I", len(child)) + child
            + struct.pack("<85d", *values))


def test_topic_at_once_is_the_per_message_parser() -> None:
    """Random poses, unnormalized and unset (all-zero) quaternions, large and tiny values."""
    rng = np.random.default_rng(3)
    raws = []
    for i in range(300):
        v = rng.normal(size=85) * rng.choice([1e-3, 1.0, 1e3])
        if i % 7 == 0:
            v[3:7] = 0.0  # unset orientation: the identity
        if i % 5 == 0:
            v[3:7] *= 40.0  # not normalized
        raws.append(_raw_odom(1_700_000_000_000_000_000 + i * 20_000_000, b"/odom", b"base_link", v))
    found = fastodom.odom_topic_ros1(raws)
    assert found is not None
    parse, build_event = found
    one = odom_parser("ros1")
    for raw in raws:
        fields = parse(raw)
        ref = one(raw)
        assert ref is not None and fields[0] == ref[0]
        _same(build_event("/odom", fields[0], fields), ev.odom_event_from_fields("/odom", ref[0], ref))


def test_messages_that_differ_are_read_one_by_one() -> None:
    v = np.zeros(85)
    v[6] = 1.0
    a = _raw_odom(1_000, b"odom", b"base_link", v)
    assert fastodom.odom_topic_ros1([a, _raw_odom(2_000, b"odom", b"base_lank", v)]) is None  # a frame changes
    assert fastodom.odom_topic_ros1([a, _raw_odom(2_000, b"odom", b"base", v)]) is None  # lengths differ
    assert fastodom.odom_topic_ros1([a, a[:-8]]) is None
    assert fastodom.odom_topic_ros1([a]) is None  # not worth it
    tiny = v.copy()
    tiny[3:7] = 1e-200  # its norm underflows: the per-message path refuses it, so not here
    assert fastodom.odom_topic_ros1([a, _raw_odom(2_000, b"odom", b"base_link", tiny)]) is None


def _bag(path: Path, child_of: dict[int, str] | None = None) -> Path:
    s, t0 = typestore_for("ros1"), 1_700_000_000_000_000_000
    with LogWriter(path, "ros1") as w:
        w.add_topic("/odom", "nav_msgs/msg/Odometry")
        w.add_topic("/scan", "sensor_msgs/msg/LaserScan")
        for i in range(40):
            t = t0 + i * 25_000_000
            child = (child_of or {}).get(i, "base_link")
            w.write("/odom", t, build.odometry(s, t, "odom", child, (0.01 * i, -0.02 * i, 0.05 * i - 0.9),
                                               twist=(0.3, 0.0, 0.1 * i), pose_cov=np.eye(6) * (i + 1)))
            if i % 4 == 0:
                w.write("/scan", t, build.laser_scan(s, t, "laser", -1.0, 0.25, np.full(8, 1.5 + 0.01 * i),
                                                     0.1, 10.0))
    return path


@pytest.mark.parametrize("child_of", [None, {17: "base_footprint"}])
def test_replay_pass_gives_rosbags_events(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                          child_of: dict[int, str] | None) -> None:
    """The events pass over kept messages (as the replay reads) uses the topic at once when the
    messages are alike, and gives rosbags' events either way."""
    path = _bag(tmp_path / "log.bag", child_of)
    calls: list[bool] = []
    real = fastodom.odom_arrays_ros1

    def spy(raws: list[bytes]) -> object:
        out = real(raws)
        calls.append(out is not None)
        return out

    monkeypatch.setattr(tf_pass, "odom_arrays_ros1", spy)
    with open_log(path) as r:
        r.keep_for_events({"scan", "odom"})
        r.tf_buffer()
        first = next(iter(r.events({"odom"})))
        got = [e for e in r.events({"scan", "odom"}) if isinstance(e, ev.OdomEvent)]
        again = [e for e in r.events({"odom"}) if isinstance(e, ev.OdomEvent)]
        slow = [ev.odom_event(m, t, ev.stamp_of(m.header)) for t, _, m in r.messages(["/odom"])]
    # the topic is parsed at once a single time for the reader's three passes
    assert calls == [child_of is None]
    assert len(got) == len(again) == len(slow) == 40
    _same(first, slow[0])
    for a, b, c in zip(got, again, slow, strict=True):
        _same(a, c)
        _same(b, c)
    if child_of is None:  # the passes share the arrays, which nothing may write into
        assert not got[0].pose.flags.writeable
        with pytest.raises(ValueError):
            got[0].pose[0] = 1.0
