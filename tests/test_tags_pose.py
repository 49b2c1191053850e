"""Tag pose from corners: official frame, both IPPE solutions, covariance vs Monte Carlo."""

import numpy as np
import pytest

from tagloc_cli.errors import ParamError
from tagloc_cli.tags.camera import CameraModel
from tagloc_cli.tags.detect import make_detector
from tagloc_cli.tags.detection import Detection, quad_center
from tagloc_cli.tags.pose import (
    DegenerateTagError,
    estimate_tag_pose,
    pose_difference,
    tag_object_points,
)
from tagrender import TagSpec, default_K, look_at_tag, project_official, render

K = default_K(640, 480)
PINHOLE = CameraModel(K, np.zeros(5), "plumb_bob", 640, 480)
DISTORTED = CameraModel(K, np.array([-0.25, 0.08, 5e-4, -5e-4, -0.01]), "plumb_bob", 640, 480)


def _corners(cam: CameraModel, T: np.ndarray, size_m: float) -> np.ndarray:
    """Exact official-convention corners of a tag seen by ``cam`` (with its distortion)."""
    obj = tag_object_points(size_m)
    return cam.project(obj @ T[:3, :3].T + T[:3, 3]) + 0.5


def _det(px: np.ndarray, tag_id: int = 4) -> Detection:
    return Detection(tag_id, px, quad_center(px), 55.0, 0)


@pytest.mark.parametrize("cam", [PINHOLE, DISTORTED], ids=["pinhole", "distorted"])
def test_exact_corners_give_the_exact_pose(cam):
    T = look_at_tag(1.7, yaw_rad=0.6, pitch_rad=-0.25, roll_rad=0.4, offset_xy_m=(0.3, -0.2))
    est = estimate_tag_pose(_det(_corners(cam, T, 0.16)), cam, 0.16)
    np.testing.assert_allclose(est.T_cam_tag, T, atol=1e-7)
    assert est.reprojection_error_px < 1e-6
    assert est.alt_reprojection_error_px > 1.0
    assert est.distance_m == pytest.approx(np.linalg.norm(T[:3, 3]))
    assert est.tag_id == 4 and est.decision_margin == 55.0 and est.hamming == 0


def test_official_frame_x_right_y_down_z_into_the_tag():
    # A frontal upright tag: its frame is the camera's optical frame turned by nothing.
    img, _ = render(640, 480, K, [TagSpec(6, 0.2, look_at_tag(1.0))])
    det = make_detector().detect(img)[0]
    est = estimate_tag_pose(det, PINHOLE, 0.2)
    R = est.T_cam_tag[:3, :3]
    assert R[:, 0] @ [1, 0, 0] > 0.999  # tag x: camera right
    assert R[:, 1] @ [0, 1, 0] > 0.999  # tag y: camera down
    assert R[:, 2] @ [0, 0, 1] > 0.999  # tag z: away from the camera, into the tag
    np.testing.assert_allclose(est.T_cam_tag[:3, 3], [0, 0, 1.0], atol=0.01)


def test_pose_from_a_rendered_image():
    T = look_at_tag(2.0, yaw_rad=-0.7, pitch_rad=0.2, offset_xy_m=(-0.3, 0.15))
    img, _ = render(640, 480, K, [TagSpec(21, 0.2, T)])
    det = make_detector().detect(img)[0]
    est = estimate_tag_pose(det, PINHOLE, 0.2)
    np.testing.assert_allclose(est.T_cam_tag[:3, 3], T[:3, 3], atol=0.02)
    d = pose_difference(est.T_cam_tag, T)
    assert np.linalg.norm(d[3:]) < np.radians(2.0)


def test_small_frontal_tag_far_away_is_ambiguous_oblique_near_one_is_not():
    far = estimate_tag_pose(_det(_corners(PINHOLE, look_at_tag(4.0, yaw_rad=0.15), 0.16)),
                            PINHOLE, 0.16)
    near = estimate_tag_pose(_det(_corners(PINHOLE, look_at_tag(1.0, yaw_rad=0.7), 0.16)),
                             PINHOLE, 0.16)
    assert far.ambiguous and not near.ambiguous
    # The alternative is the planar flip: same position, tilted the other way.
    assert np.linalg.norm(far.alt_T_cam_tag[:3, 3] - far.T_cam_tag[:3, 3]) < 0.1
    assert np.linalg.norm(pose_difference(far.alt_T_cam_tag, far.T_cam_tag)[3:]) > 0.1
    # A tighter noise model makes the same far view decisive.
    assert not estimate_tag_pose(_det(_corners(PINHOLE, look_at_tag(4.0, yaw_rad=0.15), 0.16)),
                                 PINHOLE, 0.16, sigma_px=0.01).ambiguous


@pytest.mark.parametrize("cam", [PINHOLE, DISTORTED], ids=["pinhole", "distorted"])
def test_covariance_matches_monte_carlo(cam):
    T = look_at_tag(1.0, yaw_rad=0.7, pitch_rad=0.3, offset_xy_m=(0.2, 0.1))
    px = _corners(cam, T, 0.2)
    sigma = 0.8
    est = estimate_tag_pose(_det(px), cam, 0.2, sigma_px=sigma)
    assert not est.ambiguous and not est.cov_singular
    rng = np.random.default_rng(12)
    samples = np.array([
        pose_difference(
            estimate_tag_pose(_det(px + rng.normal(0.0, sigma, px.shape)), cam, 0.2).T_cam_tag,
            est.T_cam_tag)
        for _ in range(300)
    ])
    sample_cov = np.cov(samples.T)
    ratio = np.diag(sample_cov) / np.diag(est.cov_cam_tag)
    assert np.all((ratio > 0.7) & (ratio < 1.3)), ratio
    # The dominant correlation (depth with the others) has the right size too.
    np.testing.assert_allclose(sample_cov[:3, :3], est.cov_cam_tag[:3, :3],
                               atol=0.3 * est.cov_cam_tag[2, 2])
    # Covariance scales with sigma².
    est2 = estimate_tag_pose(_det(px), cam, 0.2, sigma_px=2 * sigma)
    np.testing.assert_allclose(est2.cov_cam_tag, 4 * est.cov_cam_tag, rtol=1e-6, atol=1e-15)


def test_bad_inputs():
    px = _corners(PINHOLE, look_at_tag(1.0), 0.2)
    with pytest.raises(ParamError, match="tag size"):
        estimate_tag_pose(_det(px), PINHOLE, -0.2)
    with pytest.raises(ParamError, match="sigma_px"):
        estimate_tag_pose(_det(px), PINHOLE, 0.2, sigma_px=0.0)
    line = np.array([[100.0, 100.0], [200.0, 100.0], [300.0, 100.0], [400.0, 100.0]])
    with pytest.raises(DegenerateTagError):
        estimate_tag_pose(_det(line), PINHOLE, 0.2)


def test_ground_truth_helper_matches_the_pose_convention():
    # The renderer's truth and the pose module's object points agree on the corner order.
    T = look_at_tag(1.3, yaw_rad=0.2)
    np.testing.assert_allclose(project_official(K, T, 0.2), _corners(PINHOLE, T, 0.2), atol=1e-9)


def test_our_tag_frame_is_the_official_librarys():
    pytest.importorskip("pupil_apriltags")
    T = look_at_tag(1.4, yaw_rad=0.5, pitch_rad=0.2, roll_rad=0.8, offset_xy_m=(-0.2, 0.1))
    img, _ = render(640, 480, K, [TagSpec(0, 0.2, T)])
    det = make_detector(backend="apriltag")
    # The official library's own pose (apriltag_ros uses it); its corners, and so its
    # principal point, are in the official pixel convention: cx + 0.5.
    raw = det._detector.detect(  # type: ignore[attr-defined]
        img, estimate_tag_pose=True, tag_size=0.2,
        camera_params=(K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5))[0]
    T_lib = np.eye(4)
    T_lib[:3, :3] = raw.pose_R
    T_lib[:3, 3] = np.ravel(raw.pose_t)
    ours = estimate_tag_pose(det.detect(img)[0], PINHOLE, 0.2).T_cam_tag
    assert np.abs(pose_difference(ours, T_lib)).max() < 2e-3
    assert np.abs(pose_difference(ours, T)).max() < 1e-2
