from __future__ import annotations

import math

import numpy as np
import pytest

from tagloc_cli import geometry
from tagloc_cli.evaluation.metrics import (
    ErrorStats,
    compute_metrics,
    hold_weights,
    position_errors,
    rpe_pairs,
    time_fraction,
    time_to_converge,
    travelled_distance,
    yaw_errors,
)

S = 1_000_000_000


def test_error_stats_by_hand():
    s = ErrorStats.of([3.0, 4.0, 0.0, 1.0])
    assert s.n == 4
    assert s.mean == pytest.approx(2.0)
    assert s.median == pytest.approx(2.0)
    assert s.rmse == pytest.approx(math.sqrt(26 / 4))
    assert s.std == pytest.approx(math.sqrt((1 + 4 + 4 + 1) / 4))  # population std, as evo
    assert (s.min, s.max) == (0.0, 4.0)
    empty = ErrorStats.of([])
    assert empty.n == 0 and empty.to_dict()["mean"] is None


def test_position_and_wrapped_yaw_errors():
    est = np.array([[3.0, 4.0, 3.1], [0.0, 0.0, -np.pi]])
    gt = np.array([[0.0, 0.0, -3.1], [0.0, 0.0, np.pi]])
    np.testing.assert_allclose(position_errors(est, gt), [5.0, 0.0])
    np.testing.assert_allclose(yaw_errors(est, gt), [2 * np.pi - 6.2, 0.0], atol=1e-12)


def test_time_to_converge():
    t = np.arange(0, 100) * S // 10  # 10 Hz, 10 s
    err = np.full(100, 2.0)
    err[20:30] = 0.1  # 0.9 s below: too short
    err[50:100] = 0.1  # from 5.0 s to the end: 4.9 s
    assert time_to_converge(t, err, 0.3, 2.0, start_ns=0) == pytest.approx(5.0)
    assert time_to_converge(t, err, 0.3, 2.0, start_ns=-S) == pytest.approx(6.0)
    assert time_to_converge(t, err, 0.3, 0.9, start_ns=0) == pytest.approx(2.0)
    assert time_to_converge(t, err, 0.3, 5.0, start_ns=0) is None
    assert time_to_converge(t, err, 0.05, 1.0, start_ns=0) is None


def test_lost_fraction_is_time_weighted():
    t = np.array([0, 1, 2, 6, 7]) * S  # the third sample stands for 4 s
    lost = np.array([False, False, True, False, False])
    w = hold_weights(t)
    np.testing.assert_allclose(w, [1, 1, 4, 1, 0])
    assert time_fraction(lost, w) == pytest.approx(4 / 7)
    assert time_fraction(lost, np.zeros(5)) == pytest.approx(1 / 5)  # no time: by count
    assert time_fraction(lost, w, within=np.array([0, 0, 1, 1, 0], bool)) == pytest.approx(0.8)


def test_rpe_consecutive_pairs_by_hand():
    # Samples every 0.5 m on a line. evo's consecutive rule marks a pose each time 1 m of path
    # has accumulated since the last mark (the first mark at 1 m, not at the start) and pairs
    # neighbouring marks; no tolerance.
    xy = np.column_stack([np.arange(0, 5.01, 0.5), np.zeros(11)])
    np.testing.assert_allclose(travelled_distance(xy)[-1], 5.0)
    i, j = rpe_pairs(xy, 1.0, "consecutive")
    np.testing.assert_array_equal(i, [2, 4, 6, 8])
    np.testing.assert_array_equal(j, [4, 6, 8, 10])
    # 0.7 m: a mark at every 1.0 m of path (the accumulator restarts at each mark).
    i, j = rpe_pairs(xy, 0.7, "consecutive")
    np.testing.assert_array_equal(i, [2, 4, 6, 8])
    # Uneven steps 0.6, 0.6, 0.3, 0.3, 0.6, 0.6: 1.2 m at pose 2 (mark, restart), then
    # 0.3 + 0.3 + 0.6 = 1.2 m at pose 5 (mark), 0.6 m left over: one pair (2, 5).
    x = np.cumsum([0.0, 0.6, 0.6, 0.3, 0.3, 0.6, 0.6])
    i, j = rpe_pairs(np.column_stack([x, np.zeros(7)]), 1.0, "consecutive")
    np.testing.assert_array_equal(i, [2])
    np.testing.assert_array_equal(j, [5])


def test_rpe_all_pairs_by_hand():
    xy = np.column_stack([np.arange(0, 5.01, 0.5), np.zeros(11)])
    # 1.04 m: the pose 1.0 m further is the closest (0.04 <= 10 % of 1.04); the last two poses
    # have no later pose within 0.104 m of 1.04 m.
    i, j = rpe_pairs(xy, 1.04, "all")
    np.testing.assert_array_equal(i, np.arange(9))
    np.testing.assert_array_equal(j, np.arange(9) + 2)
    i, j = rpe_pairs(xy, 0.7, "all")  # 0.5 or 1.0 m away: 0.2 m off, outside the 10 %
    assert i.size == 0
    # A standstill (repeated positions): the earliest of the equally close poses.
    x = np.array([0.0, 0.0, 1.0, 1.0, 1.0, 2.0])
    i, j = rpe_pairs(np.column_stack([x, np.zeros(6)]), 1.0, "all")
    np.testing.assert_array_equal(i, [0, 1, 2, 3, 4])
    np.testing.assert_array_equal(j, [2, 2, 5, 5, 5])


def test_rpe_zero_for_rigid_offset_and_known_for_scale():
    n = 41
    gt = np.column_stack([np.linspace(0, 10, n), np.zeros(n), np.zeros(n)])
    off = geometry.se2_compose(np.array([1.0, 2.0, 0.5])[None, :], gt)
    m = compute_metrics(np.arange(n) * S, off, gt, n_estimates=n, start_ns=0, delta_m=1.0,
                        rpe_pair_mode="all")
    assert m.rpe.n_pairs == n - 4
    assert m.rpe.pairs == "all"
    assert m.rpe.translation.max == pytest.approx(0.0, abs=1e-12)
    assert m.rpe.yaw.max == pytest.approx(0.0, abs=1e-12)
    assert m.position_m.min > 1.0  # the absolute error sees the offset
    scaled = gt.copy()
    scaled[:, 0] *= 1.1
    # Pairs along the estimate's path (evo's rule): 1.1 m of it per 1 m of ground truth.
    m = compute_metrics(np.arange(n) * S, scaled, gt, n_estimates=n, start_ns=0, delta_m=1.1,
                        rpe_pair_mode="all")
    assert m.rpe.n_pairs == n - 4
    assert m.rpe.translation.mean == pytest.approx(0.1)


def test_compute_metrics_segments_and_lost():
    n = 100
    t = np.arange(n) * S // 10
    gt = np.column_stack([np.linspace(0, 9.9, n), np.zeros(n), np.zeros(n)])
    est = gt.copy()
    est[:50, 1] = 2.0  # lost for the first half
    est[50:, 1] = 0.1
    seg = ["no_tags"] * 50 + ["tags"] * 50
    m = compute_metrics(t, est, gt, n_estimates=n, start_ns=0,
                        lost_threshold_m=1.0, converge_threshold_m=0.3, converge_hold_s=2.0,
                        segments=seg)
    assert m.converge_time_s == pytest.approx(5.0)
    assert m.lost_fraction == pytest.approx(50 / 99)
    assert set(m.segments) == {"tags", "no_tags"}
    assert m.segments["no_tags"].position_m.mean == pytest.approx(2.0)
    assert m.segments["tags"].position_m.mean == pytest.approx(0.1)
    assert m.segments["no_tags"].lost_fraction == pytest.approx(1.0)
    assert m.segments["tags"].lost_fraction == pytest.approx(0.0)
    assert m.segments["tags"].n == 50
    d = m.to_dict()
    assert d["segments"]["tags"]["position_m"]["mean"] == pytest.approx(0.1)
    assert d["n_matched"] == n
