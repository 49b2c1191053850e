"""Rendered tags: detected by OpenCV's AprilTag detector, and PnP recovers the true pose."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tagloc_cli import geometry as geo
from tagloc_cli.maps import OCCUPIED, UNKNOWN, OccupancyMap
from tagloc_cli.sim.camera import CameraRenderer, T_base_optical, intrinsics
from tagloc_cli.sim.config import CameraConfig
from tagloc_cli.sim.raycast import GridRaycaster
from tagloc_cli.sim.trajectory import Trajectory
from tagloc_cli.sim.worlds import get_world
from tagloc_cli.tagmap import TagMap, TagPose, wall_tag_orientation

_PARAMS = cv2.aruco.DetectorParameters()
_PARAMS.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_APRILTAG
_DETECTOR = cv2.aruco.ArucoDetector(
    cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11), _PARAMS)


def detect(img: np.ndarray) -> dict[int, np.ndarray]:
    """Official-order corners (4, 2) per id, in the OpenCV pixel convention (centre at i)."""
    corners, ids, _ = _DETECTOR.detectMarkers(img)
    out: dict[int, np.ndarray] = {}
    if ids is None:
        return out
    for c, i in zip(corners, ids.ravel(), strict=True):
        c = c.reshape(4, 2)
        # OpenCV's bitmaps are the official ones turned 180 degrees; its APRILTAG refinement
        # puts pixel centres at i + 0.5 like the official library.
        out[int(i)] = c[[1, 0, 3, 2]] - 0.5
    return out


def pnp(corners: np.ndarray, size: float, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    h = size / 2
    obj = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], dtype=np.float64)
    ok, rvec, tvec = cv2.solvePnP(obj, corners.astype(np.float64), K, D,
                                  flags=cv2.SOLVEPNP_IPPE_SQUARE)
    assert ok
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.ravel()
    return T


def room(tag_size: float = 0.2) -> tuple[OccupancyMap, TagMap]:
    """A closed 8 m x 6 m room (walls at x = 0, 8 and y = 0, 6), tags on its walls, a pillar."""
    res = 0.05
    grid = np.full((140, 180), UNKNOWN, np.int8)
    grid[10:130, 10:170] = OCCUPIED
    grid[14:126, 14:166] = 0  # interior: x in [0, 7.6] ... see origin below
    grid[60:70, 100:104] = OCCUPIED  # a pillar in the middle of the room
    m = OccupancyMap(grid=grid, resolution_m=res, origin=np.array([-0.7, -0.7, 0.0]))
    # Interior spans x = -0.7 + 14*0.05 = 0 .. 7.6, y = 0 .. 5.6.
    tags = {
        0: TagPose(0, tag_size, np.array([7.6, 2.8, 0.45]), wall_tag_orientation(np.pi)),
        1: TagPose(1, tag_size, np.array([7.6, 4.0, 0.9]), wall_tag_orientation(np.pi)),
        2: TagPose(2, tag_size, np.array([3.0, 5.6, 0.8]), wall_tag_orientation(-np.pi / 2)),
    }
    return m, TagMap(default_size_m=tag_size, tags=tags)


def true_pose_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    dt = float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]))
    ang = float(np.rad2deg(geo.rotation_angle(T_est[:3, :3].T @ T_true[:3, :3])))
    return dt, ang


def view_from(angle_rad: float, dist_m: float, cam: CameraConfig) -> np.ndarray:
    """base_link pose whose camera is ``dist_m`` from tag 0, ``angle_rad`` off its normal."""
    tag_xy = np.array([7.6, 2.8])
    cam_xy = tag_xy - dist_m * np.array([np.cos(angle_rad), np.sin(angle_rad)])
    yaw = angle_rad - np.deg2rad(cam.mount_yaw_deg)
    base_xy = cam_xy - np.array([np.cos(yaw), np.sin(yaw)]) * cam.mount_x_m \
        + np.array([np.sin(yaw), -np.cos(yaw)]) * cam.mount_y_m
    return np.array([base_xy[0], base_xy[1], yaw])


@pytest.mark.parametrize("angle_deg", [-40.0, 35.0, 50.0])
def test_pnp_on_detected_corners_recovers_the_true_pose_at_3m(angle_deg: float) -> None:
    # A camera with the pixel density the tolerance needs: the 0.2 m tag spans ~70 px at 3 m.
    # (OpenCV's corners carry ~0.3 px of error whatever the renderer does; see the next test.)
    cam = CameraConfig(width=1280, height=960, hfov_deg=60.0)
    m, tm = room()
    r = CameraRenderer(cam, GridRaycaster(m), tm, wall_height_m=2.5)
    pose = view_from(np.deg2rad(angle_deg), 3.0, cam)
    img, drawn = r.render(pose, np.random.default_rng(1))
    truth = {d.tag_id: d for d in drawn}
    found = detect(img)
    assert 0 in found, (sorted(found), sorted(truth))
    assert np.linalg.norm(truth[0].T_cam_tag[:3, 3]) == pytest.approx(3.0, abs=0.06)
    K = intrinsics(cam)
    T = pnp(found[0], tm.size_of(0), K, np.zeros(5))
    dt, ang = true_pose_error(T, truth[0].T_cam_tag)
    assert dt < 0.02 and ang < 1.0, (dt, ang)
    # The true pose is the map's tag pose seen from the camera: T_cam_tag = T_cam_map T_map_tag.
    T_map_cam = geo.se3_from_se2(pose) @ T_base_optical(cam)
    np.testing.assert_allclose(geo.se3_inverse(T_map_cam) @ tm.tags[0].T_map_tag,
                               truth[0].T_cam_tag, atol=1e-12)


def test_default_camera_detects_at_3m_and_pnp_is_close() -> None:
    # 640x480, 80 deg: the tag is 25 px wide at 3 m; OpenCV's corners are then biased outward
    # by up to ~0.5 px, so the range comes out a few cm short. Checked loosely here.
    cam = CameraConfig()
    m, tm = room()
    r = CameraRenderer(cam, GridRaycaster(m), tm, wall_height_m=2.5)
    pose = view_from(np.deg2rad(20.0), 3.0, cam)
    img, drawn = r.render(pose, np.random.default_rng(1))
    truth = {d.tag_id: d for d in drawn}
    found = detect(img)
    assert 0 in found
    T = pnp(found[0], tm.size_of(0), intrinsics(cam), np.zeros(5))
    dt, ang = true_pose_error(T, truth[0].T_cam_tag)
    assert dt < 0.08 and ang < 5.0, (dt, ang)


def test_a_skipped_frame_draws_what_a_rendered_one_draws() -> None:
    """A dropped frame is not rendered, but the frames after it get the same noise."""
    cam = CameraConfig(width=64, height=48, noise_std=2.0)
    m, tm = room()
    r = CameraRenderer(cam, GridRaycaster(m), tm, wall_height_m=2.5)
    pose = view_from(0.0, 2.0, cam)
    rendered, skipped = np.random.default_rng(3), np.random.default_rng(3)
    r.render(pose, rendered)
    r.skip(skipped)
    np.testing.assert_array_equal(r.render(pose, rendered)[0], r.render(pose, skipped)[0])
    r.skip(None)  # no noise, nothing drawn


@pytest.mark.parametrize("dist_m", [1.0, 2.0, 3.0])
def test_rendered_tag_has_exactly_the_projected_ink(dist_m: float) -> None:
    """Detector-free check of the drawing: the ink in the image is the projected ink area."""
    from tagloc_cli.tags.families import official_tag_image

    cam = CameraConfig(mount_yaw_deg=0.0, mount_pitch_deg=0.0, mount_y_m=0.0, noise_std=0.0)
    m, tm = room()
    r = CameraRenderer(cam, GridRaycaster(m), tm, wall_height_m=2.5)
    img, drawn = r.render(np.array([7.6 - dist_m - 0.15, 2.8, 0.0]), None)
    d = next(x for x in drawn if x.tag_id == 0)
    K = intrinsics(cam)
    h = 0.1
    obj = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]])
    pc = obj @ d.T_cam_tag[:3, :3].T + d.T_cam_tag[:3, 3]
    uv = pc[:, :2] / pc[:, 2:3] * [K[0, 0], K[1, 1]] + K[:2, 2]
    a, b = uv[2] - uv[0], uv[3] - uv[1]
    area = 0.5 * abs(a[0] * b[1] - a[1] * b[0])
    ink_share = 1.0 - official_tag_image("tag36h11", 0, 800).mean() / 255.0
    x0, y0 = np.floor(uv.min(axis=0)).astype(int) - 1
    x1, y1 = np.ceil(uv.max(axis=0)).astype(int) + 2
    patch = img[y0:y1, x0:x1].astype(np.float64)
    paper = np.median(np.concatenate([patch[0], patch[-1]]))
    ink = patch.min()
    dark = np.clip((paper - patch) / (paper - ink), 0.0, None).sum()
    assert dark / (ink_share * area) == pytest.approx(1.0, abs=0.01)


def test_distorted_camera_still_gives_the_true_pose() -> None:
    cam = CameraConfig(width=1280, height=960, hfov_deg=60.0,
                       distortion=(-0.28, 0.09, 0.001, -0.0005, 0.0))
    m, tm = room()
    r = CameraRenderer(cam, GridRaycaster(m), tm, wall_height_m=2.5)
    # Tag 0 off-centre (camera yawed 30 deg away from it), where distortion bends it most.
    pose = view_from(np.deg2rad(35.0), 3.0, cam)
    pose[2] += np.deg2rad(12.0)
    img, drawn = r.render(pose, np.random.default_rng(2))
    truth = {d.tag_id: d for d in drawn}
    found = detect(img)
    assert 0 in found
    K = intrinsics(cam)
    T = pnp(found[0], 0.2, K, np.array(cam.distortion))
    dt, ang = true_pose_error(T, truth[0].T_cam_tag)
    assert dt < 0.02 and ang < 1.0, (dt, ang)
    # Ignoring the distortion must be clearly worse (the images really are distorted).
    T_bad = pnp(found[0], 0.2, K, np.zeros(5))
    assert true_pose_error(T_bad, truth[0].T_cam_tag)[0] > 2 * dt


def test_tags_behind_walls_or_behind_the_camera_are_not_drawn() -> None:
    m, tm = room()
    cam = CameraConfig(mount_yaw_deg=0.0, mount_pitch_deg=0.0, mount_y_m=0.0, noise_std=0.0)
    r = CameraRenderer(cam, GridRaycaster(m), tm, wall_height_m=2.5)
    # The pillar (x 4.3..4.5, y 2.3..2.8) stands between the camera and tag 0.
    img, drawn = r.render(np.array([2.0, 2.6, 0.0]), None)
    hidden = {d.tag_id: d.visible_fraction for d in drawn}
    assert hidden.get(0, 0.0) < 0.5
    assert 0 not in detect(img)
    # Looking away from all tags: nothing drawn.
    img, drawn = r.render(np.array([4.0, 2.8, np.pi]), None)
    assert drawn == [] and detect(img) == {}
    # Without rng, no noise: the same pose renders the same image.
    again, _ = r.render(np.array([4.0, 2.8, np.pi]), None)
    assert np.array_equal(img, again)


def test_tags_are_drawn_in_the_official_orientation() -> None:
    # Official corner p0 is the tag's bottom-left: for an upright tag facing the camera it must
    # be the lower-left detected corner in the image.
    m, tm = room()
    cam = CameraConfig(mount_yaw_deg=0.0, mount_pitch_deg=0.0, mount_y_m=0.0, noise_std=0.0)
    r = CameraRenderer(cam, GridRaycaster(m), tm, wall_height_m=2.5)
    img, _ = r.render(np.array([5.5, 2.8, 0.0]), None)
    c = detect(img)[0]
    assert c[0, 0] < c[1, 0] and c[0, 1] > c[3, 1]  # p0 left of p1, below p3
    assert c[2, 0] > c[3, 0] and c[2, 1] < c[1, 1]  # p2 top-right


def test_corridor_tags_are_detected_every_few_seconds_before_the_turn_only() -> None:
    world = get_world("corridor")
    cam = CameraConfig(jpeg_quality=60)
    r = CameraRenderer(cam, GridRaycaster(world.occupancy_map()), world.tag_map(),
                       world.wall_height_m)
    traj = Trajectory(world.path, 0.5)
    rng = np.random.default_rng(0)
    hits_stage1 = []
    stage2_detections = 0
    # 2 Hz over a 24 s stretch of stage 1 and 8 s of stage 2.
    for t_s in list(np.arange(10.0, 34.0, 0.5)) + list(np.arange(73.0, 81.0, 0.5)):
        t_ns = int(t_s * 1e9)
        s = float(traj.arc_length(t_ns)[0])
        img, _ = r.render(traj.truth(t_ns)[0], rng)
        _ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 60])
        found = detect(cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE))
        stage = world.stage_at(s)
        if stage == "stage1_tags":
            hits_stage1.append((t_s, bool(found)))
        elif stage == "stage2_no_tags":
            stage2_detections += bool(found)
    times = [t for t, hit in hits_stage1 if hit]
    assert len(times) >= 0.4 * len(hits_stage1)
    assert np.diff([10.0, *times, 34.0]).max() <= 4.0  # a detection at least every 4 s
    assert stage2_detections == 0
