"""Eq. 1: robot pose from a tag, its covariance, and fusion of the tags of one frame."""

import numpy as np
import pytest

from tagloc_cli import geometry as geo
from tagloc_cli.errors import ParamError
from tagloc_cli.tagmap import wall_tag_orientation
from tagloc_cli.tags.camera import CameraModel
from tagloc_cli.tags.detection import Detection, quad_center
from tagloc_cli.tags.fix import TagFix, combine_fixes, fixes_for_frame, robot_pose_from_tag
from tagloc_cli.tags.pose import estimate_tag_pose, tag_object_points
from tagrender import default_K

CAM = CameraModel(default_K(640, 480), np.zeros(5), "plumb_bob", 640, 480)
# Camera 0.2 m ahead, 0.05 m left, 0.3 m up, looking forward (optical frame), pitched 5° down.
T_BASE_CAM = geo.se3_from_tq(
    [0.2, 0.05, 0.3],
    geo.matrix_to_quat(geo.quat_to_matrix(geo.quat_from_rpy(0.0, np.radians(5), 0.0))
                       @ geo.quat_to_matrix(geo.OPTICAL_FROM_BODY_QUAT_XYZW)),
)


def _scene(robot, tag_in_base_xyz, wall_normal_offset):
    """A tag on a wall, seen from the robot pose: returns (T_map_tag, T_cam_tag)."""
    T_map_base = geo.se3_from_se2(robot)
    p_tag = (T_map_base @ np.append(tag_in_base_xyz, 1.0))[:3]
    T_map_tag = geo.se3_from_tq(p_tag, wall_tag_orientation(robot[2] + np.pi + wall_normal_offset))
    T_cam_tag = geo.se3_inverse(T_BASE_CAM) @ geo.se3_inverse(T_map_base) @ T_map_tag
    return T_map_tag, T_cam_tag


def _estimate(T_cam_tag, size_m=0.2, noise=None, tag_id=1):
    obj = tag_object_points(size_m)
    px = CAM.project(obj @ T_cam_tag[:3, :3].T + T_cam_tag[:3, 3]) + 0.5
    if noise is not None:
        px = px + noise
    return estimate_tag_pose(Detection(tag_id, px, quad_center(px), 80.0, 0), CAM, size_m)


@pytest.mark.parametrize(
    "robot", [np.array([1.0, 2.0, 0.5]), np.array([-3.0, 0.4, 3.1]), np.array([0.0, 0.0, -2.0])]
)
def test_known_robot_pose_is_recovered_exactly(robot):
    T_map_tag, T_cam_tag = _scene(robot, [1.3, 0.3, 0.45], -0.4)
    fix = robot_pose_from_tag(T_map_tag, T_BASE_CAM, _estimate(T_cam_tag), stamp_ns=123)
    np.testing.assert_allclose(fix.pose[:2], robot[:2], atol=1e-8)
    assert abs(geo.wrap_angle(fix.pose[2] - robot[2])) < 1e-8
    assert abs(fix.z_m) < 1e-8 and fix.tilt_rad < 1e-6
    assert fix.stamp_ns == 123 and fix.tag_id == 1 and fix.tag_ids == (1,)
    assert fix.decision_margin == 80.0
    assert fix.distance_m == pytest.approx(np.linalg.norm(T_cam_tag[:3, 3]))


def test_fix_covariance_matches_monte_carlo():
    robot = np.array([1.0, 2.0, 0.5])
    T_map_tag, T_cam_tag = _scene(robot, [1.2, 0.25, 0.45], -0.5)
    fix = robot_pose_from_tag(T_map_tag, T_BASE_CAM, _estimate(T_cam_tag))
    assert not _estimate(T_cam_tag).ambiguous
    rng = np.random.default_rng(3)
    poses = np.array([
        robot_pose_from_tag(T_map_tag, T_BASE_CAM,
                            _estimate(T_cam_tag, noise=rng.normal(0, 1.0, (4, 2)))).pose
        for _ in range(300)
    ])
    d = poses - fix.pose
    d[:, 2] = geo.wrap_angle(d[:, 2])
    sample = np.cov(d.T)
    ratio = np.diag(sample) / np.diag(fix.cov)
    assert np.all((ratio > 0.7) & (ratio < 1.3)), ratio
    corr_model = fix.cov[0, 1] / np.sqrt(fix.cov[0, 0] * fix.cov[1, 1])
    corr_sample = sample[0, 1] / np.sqrt(sample[0, 0] * sample[1, 1])
    assert abs(corr_model - corr_sample) < 0.15


def _fix(pose, cov, tag_id, stamp_ns=7, **kw):
    return TagFix(tag_id=tag_id, stamp_ns=stamp_ns, pose=np.asarray(pose, float),
                  cov=np.asarray(cov, float), distance_m=kw.get("d", 2.0),
                  reprojection_error_px=kw.get("e", 0.1), ambiguous=kw.get("a", False),
                  decision_margin=kw.get("m", 50.0))


def test_combine_fixes_is_information_weighted_and_wraps_yaw():
    a = _fix([1.0, 2.0, np.pi - 0.02], np.diag([0.01, 0.04, 0.001]), 3, d=1.5, m=40.0)
    b = _fix([1.3, 2.2, -np.pi + 0.04], np.diag([0.04, 0.01, 0.002]), 8, a=True, e=0.4, d=3.0)
    f = combine_fixes([a, b])
    assert f.tag_ids == (3, 8) and f.tag_id == -1
    np.testing.assert_allclose(f.pose[0], (1.0 / 0.01 + 1.3 / 0.04) / (1 / 0.01 + 1 / 0.04))
    np.testing.assert_allclose(f.pose[1], (2.0 / 0.04 + 2.2 / 0.01) / (1 / 0.04 + 1 / 0.01))
    # Yaws -0.02 and +0.04 from π, weights 1000 and 500: mean 0.0 offset from π.
    assert abs(geo.wrap_angle(f.pose[2] - np.pi)) < 1e-9
    np.testing.assert_allclose(np.diag(f.cov), [0.008, 0.008, 1 / 1500])
    assert f.ambiguous and f.distance_m == 1.5 and f.reprojection_error_px == 0.4
    assert f.decision_margin == 40.0
    assert combine_fixes([a]) is a


def test_combine_fixes_from_real_estimates_beats_each_alone():
    robot = np.array([0.5, -1.0, 1.2])
    fixes = []
    for tid, (pos, off) in enumerate([([1.4, 0.5, 0.4], -0.5), ([1.6, -0.6, 0.5], 0.5)]):
        T_map_tag, T_cam_tag = _scene(robot, pos, off)
        fixes.append(robot_pose_from_tag(T_map_tag, T_BASE_CAM, _estimate(T_cam_tag, tag_id=tid)))
    f = combine_fixes(fixes)
    np.testing.assert_allclose(f.pose, robot, atol=1e-7)
    for one in fixes:
        assert np.trace(f.cov) < np.trace(one.cov)


def test_fixes_for_frame_uses_only_mapped_tags():
    robot = np.array([1.0, 2.0, 0.5])
    T_map_tag, T_cam_tag = _scene(robot, [1.3, 0.3, 0.45], -0.4)
    known = _estimate(T_cam_tag, tag_id=1)
    unknown = _estimate(T_cam_tag, tag_id=2)
    fixes = fixes_for_frame([known, None, unknown], {1: T_map_tag}, T_BASE_CAM, 99)
    assert [f.tag_id for f in fixes] == [1] and fixes[0].stamp_ns == 99


def test_bad_inputs():
    with pytest.raises(ParamError, match="at least one"):
        combine_fixes([])
    with pytest.raises(ParamError, match="different frames"):
        combine_fixes([_fix([0, 0, 0], np.eye(3), 1, stamp_ns=1),
                       _fix([0, 0, 0], np.eye(3), 2, stamp_ns=2)])
    _, T_cam_tag = _scene(np.zeros(3), [1.3, 0.3, 0.45], 0.0)
    est = _estimate(T_cam_tag)
    with pytest.raises(ParamError, match="T_map_tag"):
        robot_pose_from_tag(np.eye(3), T_BASE_CAM, est)
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(ParamError, match="rotation"):
        robot_pose_from_tag(np.eye(4), bad, est)


def test_closed_form_jacobian_is_the_central_difference_one():
    from tagloc_cli.tags.fix import fix_jacobian, fix_jacobian_numeric
    from tagloc_cli.tags.pose import so3_exp

    rng = np.random.default_rng(8)
    for _ in range(30):
        mats = []
        for scale in (5.0, 0.3, 1.0):
            T = np.eye(4)
            T[:3, :3] = so3_exp(rng.normal(size=3))
            T[:3, 3] = rng.normal(size=3) * scale
            mats.append(T)
        mats[2][2, 3] += 3.0  # the tag in front of the camera
        J, Jn = fix_jacobian(*mats), fix_jacobian_numeric(*mats)
        np.testing.assert_allclose(J, Jn, rtol=0, atol=1e-6 * np.abs(Jn).max())
        assert np.all(J[2, :3] == 0.0) and np.abs(J[:2, :3]).max() > 0.1
