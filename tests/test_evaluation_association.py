from __future__ import annotations

import numpy as np
import pytest

from tagloc_cli import geometry
from tagloc_cli.errors import EvaluationError
from tagloc_cli.evaluation.association import associate
from tagloc_cli.trajectory.types import Trajectory

S = 1_000_000_000


def traj(stamps_s, poses, name="t"):
    return Trajectory.from_arrays(np.round(np.asarray(stamps_s) * S).astype(np.int64), poses,
                                  source=name)


def test_linear_interpolation_and_yaw_wrap():
    gt = traj([0.0, 0.1, 0.2], [[0, 0, 3.0], [1, 2, -3.0], [2, 2, -3.0]], "gt")
    est = traj([0.05, 0.15, 0.2], np.zeros((3, 3)), "est")
    a = associate(gt, est, max_gap_ns=S // 10)
    np.testing.assert_array_equal(a.est_index, [0, 1, 2])
    np.testing.assert_allclose(a.gt_poses[:, :2], [[0.5, 1.0], [1.5, 2.0], [2.0, 2.0]])
    # 3.0 -> -3.0 the short way goes through π, not through 0.
    assert abs(abs(a.gt_poses[0, 2]) - np.pi) < 1e-12
    # The slerped quaternion agrees with the wrapped yaw.
    np.testing.assert_allclose(
        geometry.wrap_angle(geometry.yaw_from_quat(a.gt_quats) - a.gt_poses[:, 2]), 0, atol=1e-12)
    np.testing.assert_allclose(a.gt_positions[:, 2], 0)


def test_unmatched_outside_range_and_in_gaps():
    gt = traj([1.0, 1.1, 1.2, 2.0, 2.1], np.zeros((5, 3)), "gt")
    est = traj([0.5, 1.0, 1.05, 1.5, 2.0, 2.05, 2.1, 2.5], np.zeros((8, 3)), "est")
    a = associate(gt, est, max_gap_ns=S // 10)
    # 0.5 before; 1.5 in the 0.8 s gap; 2.5 after; 1.0, 2.0, 2.1 exact stamps.
    np.testing.assert_array_equal(a.est_index, [1, 2, 4, 5, 6])
    assert (a.n_before, a.n_after, a.n_in_gaps, a.n_unmatched) == (1, 1, 1, 3)
    # The same gap is bridged with a larger max gap.
    a2 = associate(gt, est, max_gap_ns=S)
    np.testing.assert_array_equal(a2.est_index, [1, 2, 3, 4, 5, 6])


def test_gap_equal_to_max_gap_is_matched():
    gt = traj([0.0, 0.1], [[0, 0, 0], [1, 0, 0]])
    est = traj([0.025], [[0, 0, 0]])
    assert associate(gt, est, max_gap_ns=S // 10).n_matched == 1
    assert associate(gt, est, max_gap_ns=S // 10 - 1, require_match=False).n_matched == 0


def test_exact_match_at_last_sample_and_single_sample_gt():
    gt = traj([5.0], [[1, 2, 0.3]])
    est = traj([4.9, 5.0, 5.1], np.zeros((3, 3)))
    a = associate(gt, est, max_gap_ns=0)
    np.testing.assert_array_equal(a.est_index, [1])
    np.testing.assert_allclose(a.gt_poses, [[1, 2, 0.3]])


def test_matches_a_per_sample_reference():
    rng = np.random.default_rng(3)
    g_s = np.cumsum(rng.uniform(0.01, 0.2, 300))
    gp = np.column_stack([rng.normal(size=300), rng.normal(size=300),
                          rng.uniform(-np.pi, np.pi, 300)])
    e_s = np.sort(rng.uniform(g_s[0] - 1, g_s[-1] + 1, 400))
    gt, est = traj(g_s, gp), traj(e_s, np.zeros((400, 3)))
    max_gap = S // 10
    a = associate(gt, est, max_gap_ns=max_gap)
    g, t = gt.stamps_ns, est.stamps_ns
    want_idx, want = [], []
    for k, tk in enumerate(t):  # the obvious loop, for comparison
        if tk < g[0] or tk > g[-1]:
            continue
        i = np.flatnonzero(g <= tk)[-1]
        if g[i] == tk:
            want_idx.append(k)
            want.append(gp[i])
            continue
        if g[i + 1] - g[i] > max_gap:
            continue
        f = (tk - g[i]) / (g[i + 1] - g[i])
        d = geometry.wrap_angle(gp[i + 1, 2] - gp[i, 2])
        want_idx.append(k)
        want.append([*(gp[i, :2] + f * (gp[i + 1, :2] - gp[i, :2])),
                     geometry.wrap_angle(gp[i, 2] + f * d)])
    np.testing.assert_array_equal(a.est_index, want_idx)
    np.testing.assert_allclose(a.gt_poses, np.array(want), atol=1e-12)
    assert 0 < a.n_matched < 400


def test_disjoint_time_ranges_are_said_to_be_disjoint_not_a_gap_setting():
    # D8: no --max-gap can match a ground truth that starts after the estimate ends.
    gt = traj([100.0, 100.05, 100.1], np.zeros((3, 3)), "gt.tum")
    est = traj([1.0, 2.0], np.zeros((2, 3)), "est.tum")
    for a, b, how in ((gt, est, "starts 98.000 s after the estimate ends"),
                      (traj([-5.0, -4.5], np.zeros((2, 3)), "gt.tum"), est,
                       "ends 5.500 s before the estimate starts")):
        with pytest.raises(EvaluationError) as e:
            associate(a, b, max_gap_ns=S // 10)
        msg = str(e.value)
        assert "do not overlap at all" in msg and how in msg, msg
        assert "1.000..2.000 s" in msg and "est.tum" in msg and "gt.tum" in msg
        assert "--max-gap" not in msg and "\n" not in msg
    with pytest.raises(EvaluationError, match=r"ground truth covers 100\.000\.\.100\.100 s"):
        associate(gt, est, max_gap_ns=S)


def test_no_match_inside_the_range_names_both_ranges_and_option():
    gt = traj([0.0, 5.0, 10.0], np.zeros((3, 3)), "gt.tum")
    est = traj([1.0, 2.0], np.zeros((2, 3)), "est.tum")  # inside, but between samples 5 s apart
    with pytest.raises(EvaluationError) as e:
        associate(gt, est, max_gap_ns=S // 10)
    msg = str(e.value)
    assert "1.000..2.000 s" in msg and "0.000..10.000 s" in msg and "largest gap 5.000 s" in msg
    assert "--max-gap 0.1 s" in msg and "est.tum" in msg and "gt.tum" in msg
    assert "do not overlap" not in msg and "\n" not in msg


def test_auto_gap_follows_the_ground_truths_rate():
    from tagloc_cli.evaluation.association import auto_max_gap_s

    # 8 Hz (0.125 s apart, as a real reflector localization): 1.5 periods.
    gt8 = traj(np.arange(0, 5, 0.125), np.zeros((40, 3)), "gt8")
    assert auto_max_gap_s(gt8) == pytest.approx(0.1875)
    # Sparse, irregular (a SLAM-corrected ground truth, one pose per corrected scan): the median.
    sparse = traj([0.0, 0.3, 0.9, 1.4, 3.4, 3.8], np.zeros((6, 3)), "sparse")
    assert auto_max_gap_s(sparse) == pytest.approx(1.5 * 0.5)  # periods 0.3 0.4 0.5 0.6 2.0
    # Dense motion capture keeps the 0.1 s floor; equal stamps do not count as periods.
    mocap = traj([0.0, 0.01, 0.01, 0.02, 0.03], np.zeros((5, 3)), "mocap")
    assert auto_max_gap_s(mocap) == pytest.approx(0.1)
    assert auto_max_gap_s(traj([1.0], np.zeros((1, 3)), "one")) == pytest.approx(0.1)


def test_evaluate_matches_an_8hz_ground_truth_by_default():
    from tagloc_cli.evaluation.api import evaluate_trajectory

    gt = traj(np.arange(0, 5, 0.125), np.c_[np.arange(40) * 0.1, np.zeros((40, 2))], "gt8")
    stamps = np.arange(0.06, 4.8, 0.1)  # never on a ground-truth stamp
    est = traj(stamps, np.c_[stamps * 0.8 + 0.01, np.zeros((len(stamps), 2))], "est")
    # A fixed 0.1 s gap is shorter than the ground truth's period: nothing matches.
    with pytest.raises(EvaluationError, match="could be matched"):
        evaluate_trajectory(gt, est, max_gap_s=0.1)
    ev = evaluate_trajectory(gt, est)
    assert ev.association.n_matched == len(stamps)
    assert ev.max_gap_s == pytest.approx(0.1875)
    np.testing.assert_allclose(ev.position_error_m, 0.01, atol=1e-9)
