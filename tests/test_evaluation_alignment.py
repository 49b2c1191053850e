from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tagloc_cli import geometry
from tagloc_cli.errors import EvaluationError
from tagloc_cli.evaluation.alignment import (
    alignment_transform,
    apply_transform,
    origin_transform,
    se2_umeyama_transform,
)
from tagloc_cli.evaluation.metrics import position_errors, yaw_errors


def _path(rng, n=60):
    xy = np.cumsum(rng.normal(0, 0.5, (n, 2)), axis=0)
    return np.column_stack([xy, rng.uniform(-np.pi, np.pi, n)])


def test_se2_recovers_known_transform_exactly():
    rng = np.random.default_rng(1)
    gt = _path(rng)
    t_true = np.array([3.0, -1.5, 2.5])
    est = geometry.se2_compose(geometry.se2_inverse(t_true)[None, :], gt)  # gt = t_true ∘ est
    t = se2_umeyama_transform(est[:, :2], gt[:, :2])
    np.testing.assert_allclose(t[:2], t_true[:2], atol=1e-12)
    assert abs(geometry.wrap_angle(t[2] - t_true[2])) < 1e-12
    aligned = apply_transform(t, est)
    np.testing.assert_allclose(position_errors(aligned, gt), 0, atol=1e-10)
    np.testing.assert_allclose(yaw_errors(aligned, gt), 0, atol=1e-10)


def test_se2_has_no_scale():
    rng = np.random.default_rng(2)
    gt = _path(rng)
    est = gt.copy()
    est[:, :2] *= 1.2  # a scaled copy cannot be aligned away without scale
    t = se2_umeyama_transform(est[:, :2], gt[:, :2])
    assert abs(t[2]) < 1e-9
    assert position_errors(apply_transform(t, est), gt).max() > 0.05


def test_origin_moves_first_pose_onto_ground_truth():
    rng = np.random.default_rng(4)
    gt = _path(rng)
    est = gt + rng.normal(0, 0.3, gt.shape)
    t = origin_transform(est, gt)
    aligned = apply_transform(t, est)
    np.testing.assert_allclose(aligned[0, :2], gt[0, :2], atol=1e-12)
    assert abs(geometry.wrap_angle(aligned[0, 2] - gt[0, 2])) < 1e-12
    # Rigid: distances between estimates are unchanged.
    np.testing.assert_allclose(np.linalg.norm(np.diff(aligned[:, :2], axis=0), axis=1),
                               np.linalg.norm(np.diff(est[:, :2], axis=0), axis=1))


def test_none_is_identity_and_unknown_mode_rejected():
    np.testing.assert_array_equal(alignment_transform("none", np.ones((3, 3)), np.ones((3, 3))),
                                  np.zeros(3))
    with pytest.raises(EvaluationError, match="'sim3'"):
        alignment_transform("sim3", np.ones((3, 3)), np.ones((3, 3)))


def test_degenerate_inputs_rejected():
    with pytest.raises(EvaluationError, match="at least 2"):
        se2_umeyama_transform(np.zeros((1, 2)), np.zeros((1, 2)))
    with pytest.raises(EvaluationError, match="undetermined"):
        se2_umeyama_transform(np.ones((5, 2)), np.arange(10.0).reshape(5, 2))
    with pytest.raises(EvaluationError, match="no matched"):
        origin_transform(np.zeros((0, 3)), np.zeros((0, 3)))


@settings(max_examples=40, deadline=None)
@given(st.integers(min_value=0, max_value=2**32 - 1))
def test_se2_is_the_least_squares_optimum(seed):
    rng = np.random.default_rng(seed)
    gt = _path(rng, 30)
    est = geometry.se2_compose(rng.normal(0, 2, 3)[None, :], gt)
    est[:, :2] += rng.normal(0, 0.2, (30, 2))
    best = np.sum(position_errors(apply_transform(se2_umeyama_transform(est[:, :2], gt[:, :2]),
                                                  est), gt) ** 2)
    for _ in range(5):  # any perturbed transform does no better
        t = se2_umeyama_transform(est[:, :2], gt[:, :2]) + rng.normal(0, 0.01, 3)
        assert np.sum(position_errors(apply_transform(t, est), gt) ** 2) >= best - 1e-9
    origin = np.sum(position_errors(apply_transform(origin_transform(est, gt), est), gt) ** 2)
    assert origin >= best - 1e-9
