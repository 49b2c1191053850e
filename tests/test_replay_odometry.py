"""Odometry as real robots record it: holes, freezes, bursts, resets and disorder (issue 13).

Each case takes one short simulated office log (a 40 s drive with a turn at 33-36 s) and rewrites
its /odom the way a real log was found to be: a 3 s hole across the turn, odometry frozen for 2 s
then catching up, odometry in bursts 0.8 s apart, a driver restart at zero, messages recorded out
of order. The replay must keep the motion that really happened, and call a reset only what no
robot could have driven.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tagloc_cli import geometry as geo
from tagloc_cli.diagnostics import Counters
from tagloc_cli.logs import LogWriter, build, open_log, typestore_for
from tagloc_cli.replay import InitialPose, ReplayConfig, run_replay
from tagloc_cli.replay.odometry import (
    RESET_NONE,
    RESET_ORIGIN,
    RESET_SPEED,
    RESET_TURN,
    OdomFeed,
    odometry_resets,
    reset_reasons,
)
from tagloc_cli.sim.config import SimConfig
from tagloc_cli.sim.run import simulate, write_world_maps

S = 1_000_000_000
TURN_S = 33.4  # the drive turns 1.58 rad (and moves 1.25 m) in the 3 s from here


@pytest.fixture(scope="module")
def office(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("odom_office")
    cfg = SimConfig(world="office", seed=3, format="ros1", duration_s=40.0)
    cfg.camera.rate_hz = 0.0
    cfg.odom.publish_tf = False  # the odometry is the /odom topic alone
    simulate(cfg, d / "log.bag")
    write_world_maps("office", d)
    return d


Rewrite = Callable[[float, Any], Iterator[tuple[int, Any]]]


def _rewrite(src: Path, dst: Path, odom: Rewrite) -> Path:
    """Copy ``src`` to ``dst``, passing each /odom message (time since the first, message) through
    ``odom``, which yields the (record time, message) pairs to write instead."""
    store = typestore_for("ros1")
    with open_log(src) as reader:
        topics = {t: i.msgtype for t, i in reader.topics.items()}
        items = list(reader.messages(list(topics)))
    t0 = min(t for topic, t, _ in items if topic == "/odom")
    with LogWriter(dst, "ros1") as w:
        for topic, msgtype in topics.items():
            w.add_topic(topic, msgtype, latching=topic == "/tf_static")
        out: list[tuple[int, int, str, Any]] = []
        for k, (topic, t_rec, msg) in enumerate(items):
            if topic != "/odom":
                out.append((t_rec, k, topic, msg))
                continue
            for t_new, m in odom((t_rec - t0) / S, msg):
                out.append((t_new, k, topic, m))
        for t_rec, _k, topic, msg in sorted(out, key=lambda x: (x[0], x[1])):
            w.write(topic, t_rec, msg)
    del store
    return dst


def _stamp(msg: Any) -> int:
    return int(msg.header.stamp.sec) * S + int(msg.header.stamp.nanosec)


def _pose(msg: Any) -> np.ndarray:
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    return np.array([p.x, p.y, geo.yaw_from_quat(np.array([q.x, q.y, q.z, q.w]))])


def _with_pose(msg: Any, pose: np.ndarray) -> Any:
    store = typestore_for("ros1")
    return build.odometry(store, _stamp(msg), msg.header.frame_id, msg.child_frame_id, tuple(pose))


def _replay(office: Path, log: Path, **kw: Any) -> Any:
    cfg = ReplayConfig(log, office / "office.yaml", seed=1, initial=InitialPose.parse("gt"), **kw)
    return run_replay(cfg)


def _errors(result: Any, office: Path) -> tuple[float, float]:
    """(mean, max) position error against the log's ground truth."""
    from tagloc_cli.evaluation.api import evaluate_trajectory, read_log_ground_truth
    from tagloc_cli.trajectory import Trajectory

    gt = read_log_ground_truth(str(office / "log.bag"), None)
    est = Trajectory(result.stamps_ns(), result.poses(), source="run")
    m = evaluate_trajectory(gt, est).metrics.position_m
    return float(m.mean), float(m.max)


@pytest.fixture(scope="module")
def baseline(office: Path) -> Any:
    return _replay(office, office / "log.bag")


def test_a_hole_across_a_turn_is_one_increment_not_a_reset(office: Path, baseline: Any, tmp_path: Path) -> None:
    """aces: a 2.95 s hole in /odom in which the robot turned 1.06 rad was taken for a reset."""

    def hole(t: float, msg: Any) -> Iterator[tuple[int, Any]]:
        if not TURN_S < t < TURN_S + 3.0:
            yield _stamp(msg), msg

    res = _replay(office, _rewrite(office / "log.bag", tmp_path / "hole.bag", hole))
    c = res.counters.counts
    assert not any(k.startswith("odom_reset") for k in c), c
    assert "odom_jump" not in c
    # The ~30 scans in the hole are interpolated across it, as tf2 does within its buffer.
    assert c.get("scan_odom_gap_bridged", 0) >= 25, c
    assert any("interpolated across odometry gaps" in w and "longest 3.0" in w for w in res.counters.warnings)
    # Linear interpolation across a turn cuts the corner (as tf2's does), so the error grows in
    # the hole, but nothing like a reset's: with the hole taken for a reset (tagloc's earlier
    # rule) this log gave 0.22 m mean and 1.48 m max, against 0.105 / 0.23 m with the full odometry.
    mean, worst = _errors(res, office)
    base_mean, _ = _errors(baseline, office)
    assert worst < 0.7 and mean < base_mean + 0.04, (mean, worst, base_mean)


def test_frozen_odometry_that_catches_up_is_motion(office: Path, baseline: Any, tmp_path: Path) -> None:
    """A real log: odometry frozen 0.8 s, then caught up by 0.47 m and 1.49 rad in one message."""
    frozen: list[Any] = []

    def freeze(t: float, msg: Any) -> Iterator[tuple[int, Any]]:
        if TURN_S + 0.5 < t < TURN_S + 2.5:
            if not frozen:
                frozen.append(_pose(msg))
            yield _stamp(msg), _with_pose(msg, frozen[0])  # fresh stamps, the same pose
        else:
            yield _stamp(msg), msg

    res = _replay(office, _rewrite(office / "log.bag", tmp_path / "frozen.bag", freeze))
    c = res.counters.counts
    assert not any(k.startswith("odom_reset") for k in c) and "odom_jump" not in c, (c, res.counters.warnings)
    mean, worst = _errors(res, office)
    base_mean, base_worst = _errors(baseline, office)
    assert worst < base_worst + 0.3 and mean < base_mean + 0.05, (mean, worst, base_mean, base_worst)


def test_bursty_odometry_is_bridged_not_dropped(office: Path, baseline: Any, tmp_path: Path) -> None:
    """intel: /odom in bursts, 0.5-2 s apart; scans in gaps over 0.5 s were dropped (15 %)."""

    def bursts(t: float, msg: Any) -> Iterator[tuple[int, Any]]:
        if (t % 0.8) < 0.1:  # three messages, then 0.7 s of nothing
            yield _stamp(msg), msg

    res = _replay(office, _rewrite(office / "log.bag", tmp_path / "bursty.bag", bursts))
    c = res.counters.counts
    assert c.get("scan_odom_gap", 0) == 0, c
    assert c["scan_odom_gap_bridged"] > 200, c
    # As many filter updates as with the full odometry, within a few.
    assert abs(len(res.records) - len(baseline.records)) <= 0.1 * len(baseline.records)
    mean, _ = _errors(res, office)
    assert mean < _errors(baseline, office)[0] + 0.05


def test_gap_longer_than_the_limit_is_skipped_and_reported(office: Path, tmp_path: Path) -> None:
    def hole(t: float, msg: Any) -> Iterator[tuple[int, Any]]:
        if not 10.0 < t < 14.0:
            yield _stamp(msg), msg

    log = _rewrite(office / "log.bag", tmp_path / "hole4.bag", hole)
    res = _replay(office, log, odom_max_gap_s=2.0)
    c = res.counters.counts
    assert 35 <= c["scan_odom_gap"] <= 41, c  # 4 s of 10 Hz scans
    (line,) = [w for w in res.counters.warnings if "longer than --odom-max-gap 2 s" in w]
    assert "longest 4.0" in line and "t=10.0" in line, line
    # With tf2's 10 s the same hole is bridged.
    assert _replay(office, log).counters.counts.get("scan_odom_gap", 0) == 0


def test_a_driver_restart_at_zero_is_a_reset(office: Path, baseline: Any, tmp_path: Path) -> None:
    anchor: list[np.ndarray] = []

    def restart(t: float, msg: Any) -> Iterator[tuple[int, Any]]:
        if t < 20.0:
            yield _stamp(msg), msg
            return
        if not anchor:
            anchor.append(_pose(msg))
        yield _stamp(msg), _with_pose(msg, geo.se2_between(anchor[0], _pose(msg)))

    res = _replay(office, _rewrite(office / "log.bag", tmp_path / "restart.bag", restart))
    c = res.counters.counts
    assert c.get("odom_reset_snap_to_the_origin") == 1, c
    (line,) = [w for w in res.counters.warnings if "treated as a reset" in w]
    assert "trigger: snap to the origin" in line
    mean, _ = _errors(res, office)
    assert mean < _errors(baseline, office)[0] + 0.05


def test_out_of_order_odometry_is_sorted_and_counted(office: Path, baseline: Any, tmp_path: Path) -> None:
    """Pairs of /odom messages recorded in swapped order: the reader sorts them within its
    reorder window, the replay says so once, and the estimate is the in-order one, bit for bit."""
    held: list[Any] = []

    def swap(t: float, msg: Any) -> Iterator[tuple[int, Any]]:
        if not held:
            held.append(msg)
            return
        first = held.pop()
        yield _stamp(first) + 1, msg  # the later message is recorded first
        yield _stamp(first) + 2, first

    res = _replay(office, _rewrite(office / "log.bag", tmp_path / "swapped.bag", swap))
    assert res.counters.counts["odom_out_of_order"] >= 500
    assert sum("out of stamp order" in w for w in res.counters.warnings) == 1
    assert res.poses().tobytes() == baseline.poses().tobytes()


def test_reset_rule_is_physical() -> None:
    # 1.06 rad and 0.38 m in 2.95 s (aces): motion. A 2 rad heading jump in one 30 Hz period: a reset.
    assert reset_reasons(0.38, 1.06, int(2.95 * S), [5.0, 1.0, 0.3]) == RESET_NONE
    assert reset_reasons(0.38, 2.0, S // 30, [5.0, 1.0, 0.3]) == RESET_TURN
    # 7.4 m in 50 ms: a speed reset; 7.4 m in 5 s (a fast robot after a hole): motion.
    assert reset_reasons(7.4, 0.0, S // 20, [9.0, 0.0, 0.0]) == RESET_SPEED
    assert reset_reasons(7.4, 0.0, 5 * S, [9.0, 0.0, 0.0]) == RESET_NONE
    # intel: odometry stamped on arrival in bursts, content that caught up by 0.92 m and 0.91 rad
    # stamped 1 ms after the last message: judged over the reader's 0.5 s window, it is motion.
    assert reset_reasons(0.92, 0.91, 1_000_000, [1.0, 8.0, 2.0]) == RESET_NONE
    # Back at exactly zero from 3 m away, however slowly: a driver restart.
    assert reset_reasons(3.0, 0.2, 60 * S, [0.0, 0.0, 0.0]) == RESET_ORIGIN
    # Starting from zero and creeping away from it is not.
    assert reset_reasons(0.01, 0.0, S // 30, [0.0, 0.0, 0.0]) == RESET_NONE


def test_array_rule_equals_the_feed() -> None:
    """The calibration's vectorized rule and the replay's message-by-message one agree, freezes
    included."""
    rng = np.random.default_rng(5)
    n = 400
    stamps = np.cumsum(rng.integers(5, 80, n) * 1_000_000).astype(np.int64)
    steps = rng.normal(0, [0.02, 0.02, 0.03], (n, 3))
    steps[rng.random(n) < 0.2] = 0.0  # frozen stretches
    steps[[50, 200]] = [[6.0, 0, 0], [0, 0, 2.0]]  # a jump, a spin
    poses = np.cumsum(steps, axis=0)
    poses[300] = 0.0  # a restart at zero
    poses[:, 2] = geo.wrap_angle(poses[:, 2])
    codes = odometry_resets(stamps, poses)
    feed = OdomFeed(Counters())
    verdicts = [feed.push(int(s), p, "/odom") for s, p in zip(stamps, poses, strict=True)]
    assert [v == "reset" for v in verdicts[1:]] == (codes != RESET_NONE).tolist()
    assert {50, 200, 300} <= {int(i) + 1 for i in np.flatnonzero(codes)}


def test_the_run_records_the_longest_reading(office: Path, baseline: Any, tmp_path: Path) -> None:
    """The range label comes from what the laser reached (issue 13: a 250 m scanner indoors)."""
    import json

    from tagloc_cli.evaluation.api import laser_range_label
    from tagloc_cli.replay import write_run

    seen = baseline.laser_max_reading_m
    assert seen is not None and 3.0 < seen < 20.0  # the office's walls, a 20 m laser
    write_run(baseline, tmp_path / "run", {})
    doc = json.loads((tmp_path / "run" / "run.json").read_text())
    assert doc["laser_max_reading_m"] == seen and doc["laser_range_m"] == 20.0
    label = laser_range_label(doc["laser_range_m"], seen)
    kind = "Low" if seen <= 7 else "High"
    assert label == ("High (20 m)" if seen >= 16.0 else f"{kind} ({int(np.ceil(seen))} m seen, 20 m rated)")


def test_another_localizers_map_to_odom_is_ignored(office: Path, baseline: Any, tmp_path: Path) -> None:
    """A log that recorded the robot's own localization as TF map -> odom: replay estimates
    map -> odom itself, bit for bit as without it."""
    store = typestore_for("ros1")
    src, dst = office / "log.bag", tmp_path / "localized.bag"
    with open_log(src) as reader:
        topics = {t: i.msgtype for t, i in reader.topics.items()}
        items = list(reader.messages(list(topics)))
    with LogWriter(dst, "ros1") as w:
        for topic, msgtype in topics.items():
            w.add_topic(topic, msgtype, latching=topic == "/tf_static")
        w.add_topic("/tf", "tf2_msgs/msg/TFMessage")
        last = 0
        for topic, t_rec, msg in items:
            w.write(topic, t_rec, msg)
            if topic == "/scan" and t_rec - last > S // 8:
                last = t_rec
                w.write("/tf", t_rec, build.tf_message(store, [(t_rec - 50_000_000, "map", "odom",
                                                                (14.5, -1.8, 0.0), (0, 0, 0.0157, 0.9999))]))
    res = _replay(office, dst)
    assert res.poses().tobytes() == baseline.poses().tobytes()
