"""The TF and Odometry fast paths (logs.fastmsg, events.se3_scalar) give what rosbags' decoding and
numpy's geometry give, bit for bit; the replay's scalar odometry rules match their array forms."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from logbuild import write_log
from tagloc_cli import geometry
from tagloc_cli.logs import events as ev
from tagloc_cli.logs import open_log
from tagloc_cli.logs.fastmsg import odom_parser, tf_parser
from tagloc_cli.replay.odometry import (
    OdomHistory,
    reset_reason,
    reset_reasons,
)

FORMATS = [("ros1", "log.bag"), ("mcap", "log.mcap"), ("ros2-sqlite3", "log")]


def _raw(reader, topic: str) -> list[tuple[bytes, object]]:
    dec = reader.decoder(topic)
    return [(bytes(raw), dec(raw)) for _t, _rec, raw in reader._raw([topic], None, None)]


@pytest.mark.parametrize(("fmt", "name"), FORMATS)
def test_odometry_fast_path_is_rosbags_decoding(tmp_path: Path, fmt: str, name: str) -> None:
    path = write_log(tmp_path / name, fmt)
    with open_log(path) as r:
        fast = list(r.events({"odom"}))
        slow = [ev.odom_event(m, t, ev.stamp_of(m.header)) for t, _, m in r.messages(["/odom"])]
        parse = odom_parser(r.topics["/odom"].encoding)
        raws = _raw(r, "/odom")
    assert len(fast) == len(slow) > 3
    for a, b in zip(fast, slow, strict=True):
        assert (a.stamp_ns, a.topic, a.frame_id, a.child_frame_id) == (b.stamp_ns, b.topic, b.frame_id,
                                                                       b.child_frame_id)
        for f in ("pose", "pose_se3", "twist", "pose_cov"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    raw, _msg = raws[0]
    assert parse(raw) is not None
    # anything but the exact layout goes to rosbags
    assert parse(raw[:-9]) is None and parse(raw + bytes(16)) is None


@pytest.mark.parametrize(("fmt", "name"), FORMATS)
def test_odometry_ground_truth_fast_path_is_rosbags_decoding(tmp_path: Path, fmt: str, name: str) -> None:
    """Ground truth of type nav_msgs/Odometry (the simulator's) goes through the Odometry parser:
    the same events as rosbags' decoding, without building its deserializer."""
    from tagloc_cli.logs import LogWriter, build, typestore_for

    s, t0 = typestore_for(fmt), 1_700_000_000_000_000_000
    with LogWriter(tmp_path / name, fmt) as w:
        w.add_topic("/ground_truth", "nav_msgs/msg/Odometry")
        for i in range(6):
            t = t0 + i * 100_000_000
            w.write("/ground_truth", t, build.odometry(s, t, "map", "base_link",
                                                       (0.3 * i, -0.1 * i, 0.7 - 0.4 * i)))
    with open_log(tmp_path / name) as r:
        fast = list(r.events({"ground_truth"}))
        assert "/ground_truth" not in r._decoders  # no rosbags deserializer was needed
        slow = [ev.ground_truth_event(m, t, ev.stamp_of(m.header)) for t, _, m in r.messages(["/ground_truth"])]
    assert len(fast) == len(slow) == 6
    for a, b in zip(fast, slow, strict=True):
        assert type(a) is type(b) is ev.GroundTruthEvent
        assert (a.stamp_ns, a.topic, a.frame_id, a.child_frame_id) == (b.stamp_ns, b.topic, b.frame_id,
                                                                       b.child_frame_id)
        np.testing.assert_array_equal(a.pose, b.pose)
        np.testing.assert_array_equal(a.pose_se3, b.pose_se3)


@pytest.mark.parametrize(("fmt", "name"), FORMATS)
def test_tf_fast_path_is_rosbags_decoding(tmp_path: Path, fmt: str, name: str) -> None:
    path = write_log(tmp_path / name, fmt)
    with open_log(path) as r:
        parse = tf_parser(r.topics["/tf"].encoding)
        raws = _raw(r, "/tf") + _raw(r, "/tf_static")
        tf = r.tf_buffer()
    assert raws
    for raw, msg in raws:
        assert parse(raw) == ev.tf_rows(msg)
        assert parse(raw[:-1]) is None and parse(raw + bytes(16)) is None
        # the buffer holds each message's matrices as numpy's geometry builds them
        for ts in msg.transforms:
            tr = ts.transform
            T = geometry.se3_from_tq([tr.translation.x, tr.translation.y, tr.translation.z],
                                     [tr.rotation.x, tr.rotation.y, tr.rotation.z, tr.rotation.w])
            stamp = ev.stamp_of(ts.header)
            got = tf.lookup(ev.frame(ts.header.frame_id), ev.frame(ts.child_frame_id),
                            stamp if stamp else None)
            np.testing.assert_array_equal(got, T)


def test_se3_scalar_and_tf_matrices_are_numpys_bits() -> None:
    rng = np.random.default_rng(3)
    q = rng.standard_normal((500, 4)) * np.exp(rng.uniform(-8, 8, (500, 1)))
    q[::9, :3] *= 1e-7  # nearly yaw-only, as robots' quaternions are
    t = rng.uniform(-50, 50, (500, 3))
    ref = np.array([geometry.se3_from_tq(t[i], q[i]) for i in range(500)])
    one = np.array([ev.se3_scalar(*t[i], *q[i]) for i in range(500)])
    np.testing.assert_array_equal(one, ref)
    rows = [(0, "a", "b", *t[i], *q[i]) for i in range(500)]
    np.testing.assert_array_equal(ev.tf_matrices(rows), ref)
    # an unset (all-zero) orientation is the identity, in both
    np.testing.assert_array_equal(ev.se3_scalar(1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 0.0)[:3, :3], np.eye(3))
    np.testing.assert_array_equal(ev.tf_matrices([(0, "a", "b", 1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 0.0)])[0, :3, :3],
                                  np.eye(3))
    pose, m = ev.pose_from_tq(*t[0], *q[0])
    assert pose[2] == geometry.yaw_from_matrix(ref[0][:3, :3]) and pose[0] == t[0, 0]
    np.testing.assert_array_equal(m, ref[0])


def test_tf_matrices_are_silent_on_absurd_quaternions_as_se3_scalar_is() -> None:
    # a norm that overflows (components >= 1e154), inf components (inf / inf): numpy would warn,
    # the per-message Python floats do not; the batch path must not print what the other does not
    quats = [(1e154, 0.0, 0.0, 1.0), (1e200, 1e200, 0.0, 0.0), (-1e300, 0.0, 1e300, 1e300),
             (np.inf, 0.0, 0.0, 1.0), (0.0, 0.0, np.inf, -np.inf), (np.nan, 0.0, 0.0, 1.0)]
    rows = [(0, "a", "b", 1.0, -2.0, 3.0, *q) for q in quats]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        got = ev.tf_matrices(rows)
        one = np.array([ev.se3_scalar(*r[3:]) for r in rows])
    assert got.tobytes() == one.tobytes()
    # zero length and not zero is still refused
    with pytest.raises(ValueError, match="zero-length"):
        ev.tf_matrices([(0, "a", "b", 1.0, 2.0, 3.0, 1e-200, 0.0, 0.0, 0.0)])


def test_scalar_odometry_rules_match_the_array_forms() -> None:
    rng = np.random.default_rng(4)
    n = 4000
    a = rng.uniform(-40, 40, n)
    a[:4] = [np.pi, -np.pi, 3 * np.pi, 0.0]
    np.testing.assert_array_equal([geometry.wrap_scalar(float(v)) for v in a], geometry.wrap_angle(a))
    dist = np.abs(rng.standard_normal(n)) * rng.choice([0.01, 1.0, 10.0], n)
    dyaw = rng.uniform(-np.pi, np.pi, n) * rng.choice([0.01, 1.0], n)
    dt = rng.integers(0, 3_000_000_000, n)
    pose = rng.uniform(-1, 1, (n, 3)) * rng.choice([1e-5, 1.0], (n, 1))
    want = reset_reasons(dist, dyaw, dt, pose)
    got = [reset_reason(float(dist[i]), float(dyaw[i]), int(dt[i]), *map(float, pose[i])) for i in range(n)]
    np.testing.assert_array_equal(got, want)
    assert len(set(want.tolist())) == 4  # every verdict was exercised


def test_history_interpolation_is_se2_interpolate() -> None:
    rng = np.random.default_rng(5)
    h = OdomHistory(max_len=8)
    stamps = np.cumsum(rng.integers(1, 50_000_000, 20))
    poses = rng.uniform(-3.2, 3.2, (20, 3))
    for s, p in zip(stamps, poses, strict=True):
        h.push(int(s), p)
    assert len(h) == 8 and h.first_stamp_ns == stamps[12]  # the oldest leave, as from a deque
    assert h.at(int(stamps[11])) is None
    for i in range(12, 19):
        q = int(rng.integers(stamps[i], stamps[i + 1]))
        f = (q - int(stamps[i])) / (int(stamps[i + 1]) - int(stamps[i]))
        np.testing.assert_array_equal(h.at(q), geometry.se2_interpolate(poses[i], poses[i + 1], f))
        assert h.bracket_gap_ns(q) == (0 if q == stamps[i] else stamps[i + 1] - stamps[i])
    np.testing.assert_array_equal(h.at(int(stamps[15])), poses[15])
    assert h.at(int(stamps[15]) + 1, max_gap_ns=0) is None


def _digest(events: list) -> list[tuple]:
    out = []
    for e in events:
        arr = e.ranges_m if hasattr(e, "ranges_m") else getattr(e, "pose", np.zeros(0))
        out.append((type(e).__name__, e.topic, e.stamp_ns, np.nan_to_num(arr, nan=-1.0).tobytes()))
    return out


def test_kept_messages_give_the_events_a_second_pass_gives(tmp_path: Path, monkeypatch) -> None:
    from tagloc_cli.logs import tf_pass

    path = write_log(tmp_path / "log.bag", "ros1", compression="bz2")
    with open_log(path) as r:
        want = _digest(list(r.events({"scan", "odom"})))
        want_img = _digest(list(r.events({"scan", "image"})))
        want_first = _digest(list(r.events({"scan"}, start_ns=None)))[:1]
    with open_log(path) as r:
        r.keep_for_events({"scan", "odom", "ground_truth"})
        r.tf_buffer()
        assert r._stash is not None and r._stash[0] == {"/scan", "/odom", "/ground_truth"}
        r._src.items = None  # a pass over the file now would fail: the kept messages serve
        assert _digest(list(r.events({"scan", "odom"}))) == want
        assert _digest(list(r.events({"scan"})))[:1] == want_first
    with open_log(path) as r:
        r.keep_for_events({"scan", "odom"})
        r.tf_buffer()
        assert _digest(list(r.events({"scan", "image"}))) == want_img  # images were not kept
    monkeypatch.setattr(tf_pass, "KEEP_BUDGET_BYTES", 2000)
    with open_log(path) as r:
        r.keep_for_events({"scan", "odom"})
        r.tf_buffer()
        assert r._stash is None  # over the budget: nothing kept, the log is read again
        assert _digest(list(r.events({"scan", "odom"}))) == want
    with open_log(write_log(tmp_path / "log.mcap", "mcap")) as r:
        r.keep_for_events({"scan", "odom"})
        r.tf_buffer()
        assert r._stash is None  # ROS1 bags only


def test_definitions_parsed_once_per_process_give_the_same_typestore(tmp_path: Path) -> None:
    from tagloc_cli.logs.formats import definitions

    path = write_log(tmp_path / "log.bag", "ros1")
    with open_log(path) as r1:
        before = definitions._parse_msgdef.cache_info().hits
        with open_log(path) as r2:
            assert definitions._parse_msgdef.cache_info().hits > before  # the second open reused them
            assert r1._src.store.fielddefs == r2._src.store.fielddefs
            a = definitions.parse_msgdef("msg", "float64 x\nstring name", "my_msgs/msg/T")
            a["extra"] = None  # a caller's update does not reach the cache
            assert "extra" not in definitions.parse_msgdef("msg", "float64 x\nstring name", "my_msgs/msg/T")
            assert _digest(list(r1.events({"scan", "odom"}))) == _digest(list(r2.events({"scan", "odom"})))
