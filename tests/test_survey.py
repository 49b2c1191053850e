"""tag-survey on tiny rendered logs: accuracy with ground truth and run poses, bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner, Result

from tagloc_cli import geometry as geo
from tagloc_cli.cli.app import app
from tagloc_cli.errors import EvaluationError, LogError
from tagloc_cli.logs import LogWriter, build
from tagloc_cli.maps import FREE, OCCUPIED, UNKNOWN, OccupancyMap, save_map
from tagloc_cli.tagmap import TagMap, TagPose, load_tagmap, wall_tag_orientation
from tagloc_cli.tags.survey.api import survey_tags
from tagloc_cli.tags.survey.poses import GROUND_TRUTH
from tagloc_cli.tags.survey.result import SurveyResult, pose_errors
from tagloc_cli.trajectory import format_tum
from tagrender import TagSpec, project_official, render

T0 = 1_700_000_000_000_000_000
W, H, F = 480, 360, 380.0
K = np.array([[F, 0.0, (W - 1) / 2.0], [0.0, F, (H - 1) / 2.0], [0.0, 0.0, 1.0]])
OPTICAL_Q = (-0.5, 0.5, -0.5, 0.5)
CAM_LINK = (0.1, 0.05, 0.45)  # base_link -> camera_link translation
CAM_YAW = np.radians(70.0)  # the camera looks left-forward at the left wall
WALL_Y = 1.4
N_FRAMES = 14
FRAME_DT = 200_000_000
TAG_SIZE = 0.2

# Tags on the left wall (y = WALL_Y, facing -y), the robot drives along x at y = 0.
TRUE_TAGS = {
    3: (0.9, 0.55),
    7: (2.0, 0.40),
}


def true_tagmap() -> TagMap:
    tags = {tid: TagPose(tid, TAG_SIZE, np.array([x, WALL_Y, z]),
                         wall_tag_orientation(-np.pi / 2)) for tid, (x, z) in TRUE_TAGS.items()}
    return TagMap(default_size_m=TAG_SIZE, tags=tags)


def robot_pose(t_s: float) -> tuple[float, float, float]:
    return (0.25 * t_s * 5.0 - 0.3, 0.05 * np.sin(t_s), 0.05 * np.sin(2.0 * t_s))


def T_base_cam() -> np.ndarray:
    link = geo.se3_from_tq(np.array(CAM_LINK), geo.quat_from_yaw(CAM_YAW))
    return link @ geo.se3_from_tq(np.zeros(3), np.array(OPTICAL_Q))


def write_survey_log(path: Path, *, blank: bool = False, with_odom: bool = True,
                     with_gt: bool = True,
                     odom_offset: tuple[float, float, float] = (0.5, -0.2, 0.1)) -> Path:
    """Images of the wall tags with ground truth, camera TF, CameraInfo and odometry.

    Odometry is the ground truth seen from an odom frame placed at ``odom_offset`` in the map
    (so map -> odom is that constant correction)."""
    truth = true_tagmap()
    Tbc = T_base_cam()
    C = np.array(odom_offset)
    with LogWriter(path, "mcap") as w:
        s = w.store
        w.add_topic("/tf_static", "tf2_msgs/msg/TFMessage", latching=True)
        w.add_topic("/camera/image_raw", "sensor_msgs/msg/Image")
        w.add_topic("/camera/camera_info", "sensor_msgs/msg/CameraInfo")
        if with_gt:
            w.add_topic("/ground_truth", "nav_msgs/msg/Odometry")
        if with_odom:
            w.add_topic("/odom", "nav_msgs/msg/Odometry")
        w.write("/tf_static", T0, build.tf_message(s, [
            (T0, "base_link", "camera_link", CAM_LINK, tuple(geo.quat_from_yaw(CAM_YAW))),
            (T0, "camera_link", "camera_optical_frame", (0, 0, 0), OPTICAL_Q),
        ]))
        n_gt = N_FRAMES * 4 + 8
        for i in range(n_gt):
            t = T0 + i * FRAME_DT // 4
            pose = robot_pose((t - T0) / 1e9)
            if with_gt:
                w.write("/ground_truth", t, build.odometry(s, t, "map", "base_link", pose))
            if with_odom:
                odom = geo.se2_compose(geo.se2_inverse(C), np.array(pose))
                w.write("/odom", t, build.odometry(s, t, "odom", "base_link", tuple(odom)))
        for k in range(N_FRAMES):
            t = T0 + FRAME_DT + k * FRAME_DT
            T_map_cam = geo.se3_from_se2(np.array(robot_pose((t - T0) / 1e9))) @ Tbc
            specs = []
            for tid, tp in truth.tags.items():
                T_cam_tag = geo.se3_inverse(T_map_cam) @ tp.T_map_tag
                if T_cam_tag[2, 3] < 0.3:
                    continue
                specs.append(TagSpec(tid, tp.size_m, T_cam_tag))
            img, corners = render(W, H, K, [] if blank else specs, background=150)
            if not blank:
                # only tags fully inside the image count; re-render without the others
                inside = [sp for sp in specs if np.all((corners[sp.tag_id] > 4)
                                                       & (corners[sp.tag_id] < [W - 4, H - 4]))]
                img, _ = render(W, H, K, inside, background=150)
            w.write("/camera/image_raw", t, build.image(s, t, "camera_optical_frame", img,
                                                        "mono8"))
            w.write("/camera/camera_info", t, build.camera_info(
                s, t, "camera_optical_frame", W, H, K, np.zeros(5)))
    return path


def visible_counts() -> dict[int, int]:
    """How many frames show each tag fully (what the survey should find)."""
    Tbc = T_base_cam()
    counts: dict[int, int] = {}
    for k in range(N_FRAMES):
        t = T0 + FRAME_DT + k * FRAME_DT
        T_map_cam = geo.se3_from_se2(np.array(robot_pose((t - T0) / 1e9))) @ Tbc
        for tid, tp in true_tagmap().tags.items():
            T_cam_tag = geo.se3_inverse(T_map_cam) @ tp.T_map_tag
            if T_cam_tag[2, 3] < 0.3:
                continue
            c = project_official(K, T_cam_tag, tp.size_m)
            if np.all((c > 4) & (c < [W - 4, H - 4])):
                counts[tid] = counts.get(tid, 0) + 1
    return counts


def write_run(run: Path, stamps_ns: np.ndarray, shift: tuple[float, float, float] | None,
              *, odometry: bool, odom_offset: tuple[float, float, float] = (0.5, -0.2, 0.1)
              ) -> Path:
    """A replay-like run folder: trajectory.tum = ground truth moved by ``shift`` (map frame)
    at ``stamps_ns``; optionally odometry.tum (the log's odometry at the same stamps)."""
    run.mkdir()
    gt = np.array([robot_pose((t - T0) / 1e9) for t in stamps_ns])
    est = gt if shift is None else geo.se2_compose(np.array(shift), gt)
    (run / "trajectory.tum").write_text(format_tum(stamps_ns, est))
    if odometry:
        odom = geo.se2_compose(geo.se2_inverse(np.array(odom_offset)), gt)
        (run / "odometry.tum").write_text(format_tum(stamps_ns, odom))
    return run


@pytest.fixture(scope="module")
def survey_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_survey_log(tmp_path_factory.mktemp("survey") / "log.mcap")


@pytest.fixture(scope="module")
def gt_result(survey_log: Path) -> SurveyResult:
    return survey_tags(survey_log, GROUND_TRUTH, min_sightings=3)


# --------------------------------------------------------------------------- library


def test_ground_truth_survey_recovers_tags(gt_result: SurveyResult) -> None:
    res = gt_result
    assert res.poses_kind == GROUND_TRUTH
    assert res.image_topic == "/camera/image_raw"
    assert res.n_frames == N_FRAMES
    assert sorted(res.tags) == sorted(TRUE_TAGS)
    counts = visible_counts()
    errs = pose_errors(res.tagmap, true_tagmap())
    for tid, (dp, dr) in errs.items():
        assert dp < 0.01, (tid, dp)
        assert np.degrees(dr) < 1.0, (tid, np.degrees(dr))
        est = res.tags[tid]
        assert est.n_sightings == counts[tid]
        assert est.n_used >= counts[tid] - 1
        assert est.refined
        assert est.std_position_m < 0.03
        assert abs(np.degrees(est.yaw_rad) + 90.0) < 1.0
        assert 1.0 < est.mean_distance_m < 2.5
        extra = res.tagmap.tags[tid].extra
        assert extra["sightings"] == counts[tid]
        for key in ("std_position_m", "std_yaw_rad", "mean_distance_m", "sightings_used"):
            assert key in extra


def test_run_poses_are_used(survey_log: Path, tmp_path: Path) -> None:
    # A run whose poses are the truth moved by 0.3 m in x: every tag moves by 0.3 m too.
    stamps = T0 + np.arange(0, N_FRAMES * 4 + 8) * FRAME_DT // 4
    run = write_run(tmp_path / "run", stamps, (0.3, 0.0, 0.0), odometry=False)
    res = survey_tags(survey_log, run, min_sightings=3)
    assert res.poses_kind == "run"
    moved = true_tagmap()
    for tp in moved.tags.values():
        tp.position_m = tp.position_m + np.array([0.3, 0.0, 0.0])
    for tid, (dp, dr) in pose_errors(res.tagmap, moved).items():
        assert dp < 0.01, (tid, dp)
        assert np.degrees(dr) < 1.0


def test_run_with_odometry_composes_correction(survey_log: Path, tmp_path: Path) -> None:
    # Sparse filter updates (every 0.6 s) while the robot weaves: the map->odom correction is
    # interpolated and composed with the log's odometry at each image stamp.
    stamps = T0 + np.arange(0, N_FRAMES + 2, 3) * FRAME_DT
    run = write_run(tmp_path / "run", stamps, None, odometry=True)
    res = survey_tags(survey_log, run, min_sightings=3)
    assert res.poses_kind == "run+odometry"
    for tid, (dp, dr) in pose_errors(res.tagmap, true_tagmap()).items():
        assert dp < 0.01, (tid, dp)
        assert np.degrees(dr) < 1.0


def test_inconsistent_run_poses_keep_the_robust_mean(survey_log: Path, tmp_path: Path) -> None:
    # Robot poses off by up to 6 cm, differently in each image: no tag pose fits all corners, so
    # the refinement is not used (the robust mean is) and the survey says so.
    stamps = T0 + FRAME_DT + np.arange(N_FRAMES) * FRAME_DT
    run = tmp_path / "run"
    run.mkdir()
    gt = np.array([robot_pose((t - T0) / 1e9) for t in stamps])
    gt[:, 0] += 0.06 * np.sin(1.7 * np.arange(N_FRAMES))
    (run / "trajectory.tum").write_text(format_tum(stamps, gt))
    res = survey_tags(survey_log, run, min_sightings=3)
    assert all(not t.refined and t.refine_rms_px > 1.5 for t in res.tags.values())
    assert any("joint refinement not used for 2 of 2 tags" in w for w in res.warnings)
    for tid, (dp, _dr) in pose_errors(res.tagmap, true_tagmap()).items():
        assert dp < 0.05, tid


def test_partial_pose_coverage_skips_and_counts(survey_log: Path, tmp_path: Path) -> None:
    stamps = T0 + np.arange(0, 28) * FRAME_DT // 4  # up to 5.4 frames' worth: frames 0..4
    run = write_run(tmp_path / "run", stamps, None, odometry=False)
    res = survey_tags(survey_log, run, min_sightings=1)
    covered = sum(1 for k in range(N_FRAMES) if FRAME_DT + k * FRAME_DT <= 27 * FRAME_DT // 4)
    assert res.n_frames_no_pose == res.n_frames_with_detections - covered
    assert res.n_frames_no_pose > 0
    assert any("skipped" in w and str(res.n_frames_no_pose) in w for w in res.warnings)


def test_no_pose_coverage_is_an_error(survey_log: Path, tmp_path: Path) -> None:
    stamps = T0 + 100 * FRAME_DT + np.arange(10) * FRAME_DT
    run = write_run(tmp_path / "run", stamps, None, odometry=False)
    with pytest.raises(EvaluationError, match="none of the"):
        survey_tags(survey_log, run)


def test_blank_log_has_no_detections(tmp_path: Path) -> None:
    log = write_survey_log(tmp_path / "blank.mcap", blank=True, with_odom=False)
    with pytest.raises(LogError, match=rf"in {N_FRAMES} frames of image topic '/camera/image_raw'"):
        survey_tags(log, GROUND_TRUTH)


def test_log_without_ground_truth_points_to_run_poses(tmp_path: Path) -> None:
    log = write_survey_log(tmp_path / "nogt.mcap", blank=True, with_gt=False)
    with pytest.raises(LogError, match=r"ground_truth.*--poses RUN_DIR"):
        survey_tags(log, GROUND_TRUTH)


def test_snap_to_map_moves_tags_onto_the_wall(survey_log: Path, tmp_path: Path) -> None:
    # The map's wall surface is 4 cm behind the true tags: snapping moves them there.
    res_m = 0.02
    grid = np.full((160, 200), UNKNOWN, dtype=np.int8)
    origin = np.array([-1.0, -1.0, 0.0])
    wall_y = WALL_Y + 0.04
    rows = np.arange(160)
    y_centres = origin[1] + (rows + 0.5) * res_m
    grid[y_centres < wall_y, :] = FREE
    grid[(y_centres > wall_y) & (y_centres < wall_y + 0.2), :] = OCCUPIED
    map_yaml = tmp_path / "map.yaml"
    save_map(OccupancyMap(grid, res_m, origin), map_yaml)
    res = survey_tags(survey_log, GROUND_TRUTH, map_path=map_yaml, snap_to_map=True,
                      min_sightings=3)
    for tid, est in res.tags.items():
        assert est.snap_correction_m is not None
        assert abs(est.position_m[1] - wall_y) < 1e-6, (tid, est.position_m)
        assert 0.02 < est.snap_correction_m < 0.06
        # normal exactly perpendicular to the wall (facing -y), x and z unchanged
        np.testing.assert_allclose(-est.T_map_tag[:3, 2], [0.0, -1.0, 0.0], atol=1e-9)
        assert abs(est.position_m[0] - TRUE_TAGS[tid][0]) < 0.01
        assert res.tagmap.tags[tid].extra["snap_correction_m"] == pytest.approx(
            est.snap_correction_m, abs=1e-6)


# --------------------------------------------------------------------------- CLI

runner = CliRunner()


def _cli(*args: str) -> Result:
    return runner.invoke(app, ["tag-survey", *args])


def test_cli_writes_tag_map_and_table(survey_log: Path, tmp_path: Path) -> None:
    out = tmp_path / "tags.yaml"
    r = _cli(str(survey_log), "--out", str(out), "--min-sightings", "3")
    assert r.exit_code == 0, r.output
    tm = load_tagmap(out)
    assert tm.ids() == sorted(TRUE_TAGS)
    for tid, (dp, _dr) in pose_errors(tm, true_tagmap()).items():
        assert dp < 0.01, tid
    assert "seen" in r.stdout and "dist m" in r.stdout and "-90." in r.stdout
    assert tm.tags[3].extra["refined"] is True
    # refused without --force, replaced with it
    r2 = _cli(str(survey_log), "--out", str(out))
    assert r2.exit_code == 2
    assert "exists" in r2.stderr and "--force" in r2.stderr
    assert len(r2.stderr.strip().splitlines()) == 1
    r3 = _cli(str(survey_log), "--out", str(out), "--no-refine", "--force",
              "--min-sightings", "50")
    assert r3.exit_code == 0, r3.output
    tm3 = load_tagmap(out)
    assert tm3.tags[3].extra["refined"] is False
    assert "min-sightings 50" in r3.stderr


@pytest.mark.parametrize(("args", "backend", "options"), [
    ((), "apriltag", {}),
    (("--tag-detector", "opencv"), "opencv", {}),
    (("--detector", "apriltag", "--quad-decimate", "1.5", "--nthreads", "2",
      "--min-decision-margin", "5"), "apriltag",
     {"quad_decimate": 1.5, "nthreads": 2, "min_decision_margin": 5.0}),
])
def test_cli_detector_options(survey_log: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                              args: tuple[str, ...], backend: str, options: dict) -> None:
    from tagloc_cli.tags import detect

    made: list[tuple[str, dict]] = []
    real = detect.make_detector

    def spy(family: str, backend: str, **opts: object) -> detect.TagDetector:
        made.append((backend, opts))
        return real(family, backend, **opts)

    monkeypatch.setattr(detect, "make_detector", spy)
    out = tmp_path / "tags.yaml"
    r = _cli(str(survey_log), "--out", str(out), "--min-sightings", "3", *args)
    assert r.exit_code == 0, r.output
    assert made == [(backend, options)]
    assert load_tagmap(out).ids() == sorted(TRUE_TAGS)
    r = _cli(str(survey_log), "--out", str(tmp_path / "t2.yaml"), "--detector", "opencv",
             "--refine-edges")
    assert r.exit_code == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "--refine-edges: options of --detector apriltag" in r.stderr


@pytest.mark.parametrize(
    ("what", "pattern"),
    [
        ("missing_log", "does not exist"),
        ("missing_run", "run folder .* does not exist"),
        ("run_without_tum", "has no trajectory.tum"),
        ("bad_sizes", "--tag-sizes item"),
        ("snap_without_map", "--snap-to-map needs"),
        ("out_parent_is_file", "cannot write .*: .* is a file, not a folder"),
        ("bad_family", "--family 'tag99' unknown"),
    ],
)
def test_cli_bad_input_one_line_exit_2(survey_log: Path, tmp_path: Path, what: str,
                                       pattern: str) -> None:
    out = tmp_path / "tags.yaml"
    log = str(survey_log)
    args = [log, "--out", str(out)]
    if what == "missing_log":
        args[0] = str(tmp_path / "nope.mcap")
    elif what == "missing_run":
        args += ["--poses", str(tmp_path / "no_run")]
    elif what == "run_without_tum":
        (tmp_path / "run").mkdir()
        args += ["--poses", str(tmp_path / "run")]
    elif what == "bad_sizes":
        args += ["--tag-sizes", "3:0.2"]
    elif what == "snap_without_map":
        args += ["--snap-to-map"]
    elif what == "out_parent_is_file":
        (tmp_path / "a_file").write_text("x")
        args[2] = str(tmp_path / "a_file" / "tags.yaml")
    elif what == "bad_family":
        args += ["--family", "tag99"]
    r = _cli(*args)
    assert r.exit_code == 2, r.output
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert __import__("re").search(pattern, lines[0]), lines[0]
    assert not out.exists()


def test_cli_no_detections_and_no_coverage(tmp_path: Path, survey_log: Path) -> None:
    blank = write_survey_log(tmp_path / "blank.mcap", blank=True, with_odom=False)
    r = _cli(str(blank), "--out", str(tmp_path / "a.yaml"))
    assert r.exit_code == 2
    line = r.stderr.strip()
    assert "/camera/image_raw" in line and f"{N_FRAMES} frames" in line and "--family" in line
    stamps = T0 + 100 * FRAME_DT + np.arange(10) * FRAME_DT
    run = write_run(tmp_path / "run", stamps, None, odometry=False)
    r = _cli(str(survey_log), "--out", str(tmp_path / "b.yaml"), "--poses", str(run))
    assert r.exit_code == 2
    assert "none of the" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "b.yaml").exists()


def test_a_log_without_camera_or_ground_truth_reports_the_camera_first(tmp_path: Path) -> None:
    # --poses RUN_DIR would not help: the missing camera is the blocker, said first
    log = tmp_path / "laser_only.mcap"
    with LogWriter(log, "mcap") as w:
        w.add_topic("/odom", "nav_msgs/msg/Odometry")
        for i in range(5):
            t = T0 + i * 100_000_000
            w.write("/odom", t, build.odometry(w.store, t, "odom", "base_link", (0.1 * i, 0.0, 0.0)))
    with pytest.raises(LogError, match="image") as info:
        survey_tags(log, GROUND_TRUTH)
    assert "--poses" not in str(info.value)
