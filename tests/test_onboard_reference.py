"""The robot's own localization as a reference: found in a log (logs.localizer, inspect), read
(TF map -> odom composed with odom -> base, or a pose topic) and compared with a run
(evaluation.onboard, evaluate --reference log)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from tagloc_cli import geometry
from tagloc_cli.cli.app import app
from tagloc_cli.errors import EvaluationError, LogError
from tagloc_cli.evaluation import onboard
from tagloc_cli.evaluation.api import evaluate_runs
from tagloc_cli.evaluation.run_folder import RunData
from tagloc_cli.logs import LogWriter, build, open_log, typestore_for
from tagloc_cli.logs.inspect import inspect_log
from tagloc_cli.logs.localizer import choose_reference, find_localizers, read_reference
from tagloc_cli.trajectory.tum import write_tum
from tagloc_cli.trajectory.types import Trajectory

T0 = 1_700_000_000_000_000_000
DT = 100_000_000  # odometry, ground truth and the run at 10 Hz
N = 40
#: odom's origin in the map
M0 = np.array([2.0, 1.0, 0.3])
#: the onboard localizer's error, a map-frame offset growing with time: E(t) = (0.2 + 0.05 t, -0.1, 0.05)
E_YAW = 0.05

FORMATS = [("ros1", "log.bag"), ("ros2-mcap", "log")]


def truth(t_s: np.ndarray) -> np.ndarray:
    return np.column_stack([0.5 * t_s, 0.1 * t_s, 0.1 * t_s])


def belief(t_s: np.ndarray) -> np.ndarray:
    """What the onboard localizer believed: E(t) ∘ truth(t). Linear in t (so interpolation
    between its samples is exact)."""
    e = np.column_stack([0.2 + 0.05 * t_s, np.full_like(t_s, -0.1), np.full_like(t_s, E_YAW)])
    return geometry.se2_compose(e, truth(t_s))


def _q(yaw: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, float(np.sin(yaw / 2)), float(np.cos(yaw / 2)))


def onboard_log(path: Path, fmt: str, *, tf: str = "dynamic", amcl: bool = True,
                inverted: bool = False, odom_tf: bool = True, second_child: bool = False,
                frame: tuple[float, float, float] | None = None) -> Path:
    """Odometry (topic and TF odom -> base_link) and ground truth at 10 Hz, the localizer at 5 Hz
    on stamps 30 ms off the odometry's: TF map -> odom (``tf`` "dynamic", "identity", "static"
    or "none") and /amcl_pose; and an operator's /initialpose and /goal_pose (not localizers).
    ``frame``: the localizer's map frame is this far from the truth's (and E is zero)."""
    s = typestore_for(fmt)
    with LogWriter(path, fmt) as w:
        w.add_topic("/tf_static", "tf2_msgs/msg/TFMessage", latching=True)
        w.add_topic("/tf", "tf2_msgs/msg/TFMessage")
        w.add_topic("/odom", "nav_msgs/msg/Odometry")
        w.add_topic("/ground_truth", "geometry_msgs/msg/PoseStamped")
        w.add_topic("/initialpose", "geometry_msgs/msg/PoseWithCovarianceStamped")
        w.add_topic("/goal_pose", "geometry_msgs/msg/PoseStamped")
        if amcl:
            w.add_topic("/amcl_pose", "geometry_msgs/msg/PoseWithCovarianceStamped")
        static = [(T0, "base_link", "laser", (0.2, 0.0, 0.3), (0, 0, 0, 1))]
        if tf == "static":
            static.append((T0, "map", "odom", (0.0, 0.0, 0.0), (0, 0, 0, 1)))
        w.write("/tf_static", T0, build.tf_message(s, static))
        events = sorted([(T0 + i * DT, "odo") for i in range(N)]
                        + [(T0 + 30_000_000 + i * 2 * DT, "loc") for i in range(N // 2)])
        for k, (t, kind) in enumerate(events):
            ts = np.array([(t - T0) / 1e9])
            if kind == "odo":
                g = truth(ts)[0]
                o = geometry.se2_compose(geometry.se2_inverse(M0), g)
                w.write("/odom", t, build.odometry(s, t, "odom", "base_link", tuple(o)))
                w.write("/ground_truth", t, build.pose_stamped(s, t, "map", tuple(g)))
                tfs = [(t, "odom", "base_link", (o[0], o[1], 0.0), _q(o[2]))] if odom_tf else []
                if second_child:
                    tfs.append((t, "odom", "other", (0.0, 0.0, 0.0), (0, 0, 0, 1)))
                if tfs:
                    w.write("/tf", t, build.tf_message(s, tfs))
                continue
            b = belief(ts)[0] if frame is None else geometry.se2_compose(frame, truth(ts)[0])
            o = geometry.se2_compose(geometry.se2_inverse(M0), truth(ts)[0])
            lo = geometry.se2_compose(b, geometry.se2_inverse(o))  # map -> odom
            if tf in ("dynamic", "identity"):
                if tf == "identity":
                    lo = np.zeros(3)
                if inverted:
                    lo = geometry.se2_inverse(lo)
                parent, child = ("odom", "map") if inverted else ("map", "odom")
                w.write("/tf", t, build.tf_message(s, [(t, parent, child, (lo[0], lo[1], 0.0), _q(lo[2]))]))
            if amcl:
                w.write("/amcl_pose", t, build.pose_with_covariance_stamped(s, t, "map", tuple(b)))
            if k < 4:
                w.write("/initialpose", t, build.pose_with_covariance_stamped(s, t, "map", (0, 0, 0)))
                w.write("/goal_pose", t, build.pose_stamped(s, t, "map", (5, 5, 0)))
    return path


def run_folder(path: Path, log: Path, poses: np.ndarray | None = None) -> Path:
    """A run folder whose estimate is the truth (or ``poses``) at the odometry's stamps."""
    path.mkdir()
    st = T0 + DT * np.arange(N, dtype=np.int64)
    est = truth((st - T0) / 1e9) if poses is None else poses
    write_tum(path / "trajectory.tum", st, est)
    (path / "run.json").write_text(json.dumps({"mode": "amcl", "log": {"path": str(log)}}))
    return path


def _expected_difference() -> np.ndarray:
    t = np.arange(N) * DT / 1e9
    d = belief(t) - truth(t)
    return np.hypot(d[:, 0], d[:, 1])


@pytest.mark.parametrize(("fmt", "name"), FORMATS)
def test_candidates_tf_first_then_amcl_pose_operator_inputs_left_out(tmp_path: Path, fmt: str, name: str) -> None:
    log = onboard_log(tmp_path / name, fmt)
    with open_log(log) as r:
        cands = find_localizers(r)
    assert [(c.kind, c.topic) for c in cands] == [("tf", "/tf"), ("pose", "/amcl_pose")]
    tf, amcl = cands
    assert (tf.frame_id, tf.child_frame, tf.count, tf.inverted) == ("map", "odom", N // 2, False)
    assert tf.rate_hz == pytest.approx(5.0)
    assert amcl.msgtype == "geometry_msgs/msg/PoseWithCovarianceStamped" and amcl.frame_id == "map"
    assert amcl.duration_s == pytest.approx((N // 2 - 1) * 0.2)
    assert "/amcl_pose (PoseWithCovarianceStamped, frame 'map', 20 messages, 5 Hz" in amcl.describe()


@pytest.mark.parametrize("kind", ["identity", "static"])
def test_placeholder_map_to_odom_is_listed_not_a_candidate(tmp_path: Path, kind: str) -> None:
    log = onboard_log(tmp_path / "p.bag", "ros1", tf=kind, amcl=False)
    res = inspect_log(log)
    assert res.localizers == []
    (edge,) = res.localizer_tf
    assert "placeholder" in edge
    with open_log(log) as r, pytest.raises(LogError, match=r"no onboard localizer output.*looked for"):
        choose_reference(find_localizers(r), None, str(log))


@pytest.mark.parametrize("inverted", [False, True])
def test_tf_reference_composes_map_to_odom_with_odom_to_base(tmp_path: Path, inverted: bool) -> None:
    log = onboard_log(tmp_path / "l.bag", "ros1", inverted=inverted, amcl=False)
    st = T0 + DT * np.arange(N, dtype=np.int64)
    with open_log(log) as r:
        (cand,) = find_localizers(r)
        assert cand.inverted is inverted
        traj = read_reference(r, cand).at(st)
    # map -> odom is known from 30 ms (its first sample) to 3.83 s (its last): the run's stamps
    # between them, composed with the odometry, give back what the localizer believed.
    inside = (st >= T0 + 30_000_000) & (st <= T0 + 30_000_000 + (N - 2) * DT)
    assert np.array_equal(traj.stamps_ns, st[inside])
    want = belief((st[inside] - T0) / 1e9)
    np.testing.assert_allclose(traj.poses, want, atol=1e-9)


def test_tf_reference_needs_the_base_when_odom_has_two_moving_children(tmp_path: Path) -> None:
    log = onboard_log(tmp_path / "l.bag", "ros1", amcl=False, second_child=True)
    with open_log(log) as r:
        (cand,) = find_localizers(r)
        # the odometry topic is the fallback: it names base_link
        ref = read_reference(r, cand)
        assert "odometry topic /odom" in ref.source
        chosen = read_reference(r, cand, base_frame="base_link")
        assert "TF odom -> base_link" in chosen.source


def test_tf_reference_without_any_odometry_says_what_to_pass(tmp_path: Path) -> None:
    s = typestore_for("ros1")
    path = tmp_path / "bare.bag"
    with LogWriter(path, "ros1") as w:
        w.add_topic("/tf", "tf2_msgs/msg/TFMessage")
        for i in range(3):
            t = T0 + i * DT
            w.write("/tf", t, build.tf_message(s, [(t, "map", "odom", (0.1 * i, 0, 0), (0, 0, 0, 1)),
                                                   (t, "odom", "a", (0, 0, 0), (0, 0, 0, 1)),
                                                   (t, "odom", "b", (0, 0, 0), (0, 0, 0, 1))]))
    with open_log(path) as r:
        (cand,) = find_localizers(r)
        with pytest.raises(LogError, match=r"dynamic children of 'odom': \['a', 'b'\].*--base-frame"):
            read_reference(r, cand)


def test_reference_log_takes_the_base_the_runs_odometry_came_from(tmp_path: Path) -> None:
    # D6: a log without an odometry topic whose odom has two moving children (a real robot's
    # base_footprint and a docking frame): replay was told the base once, and run.json records it.
    s = typestore_for("ros1")
    log = tmp_path / "two.bag"
    st = T0 + DT * np.arange(N, dtype=np.int64)
    with LogWriter(log, "ros1") as w:
        w.add_topic("/tf", "tf2_msgs/msg/TFMessage")
        for i, t in enumerate(st.tolist()):
            w.write("/tf", t, build.tf_message(s, [(t, "map", "odom", (1.0, 0, 0), (0, 0, 0, 1)),
                                                   (t, "odom", "a", (0.1 * i, 0, 0), (0, 0, 0, 1)),
                                                   (t, "odom", "b", (0.0, 0.1 * i, 0), (0, 0, 0, 1))]))
    run = tmp_path / "run"
    run.mkdir()
    write_tum(run / "trajectory.tum", st, np.column_stack([1.0 + 0.0 * st, 0.1 * np.arange(N), 0.0 * st]))
    (run / "run.json").write_text(json.dumps({"mode": "amcl", "log": {"path": str(log)},
                                              "topics": {"odom": "/tf", "odom_from_tf": "TF odom -> b"}}))
    gt = tmp_path / "gt.tum"
    write_tum(gt, st, np.column_stack([1.0 + 0.0 * st, 0.1 * np.arange(N), 0.0 * st]))
    ob = evaluate_runs([run], ground_truth=gt, reference="log").runs[0].onboard
    assert "TF odom -> b" in ob.source
    assert ob.evaluation.metrics.position_m.max == pytest.approx(0.0, abs=1e-9)
    # --base-frame still wins over run.json's
    ob = evaluate_runs([run], ground_truth=gt, reference="log", base_frame="a").runs[0].onboard
    assert "TF odom -> a" in ob.source and ob.evaluation.metrics.position_m.max > 1.0
    # a base below the edge's child, as replay describes it
    rj = {"topics": {"odom_from_tf": "TF odom -> base_footprint (+ static base_footprint -> base_link)"}}
    one = RunData(run, "r", Trajectory(st[:1], np.zeros((1, 3))), None, rj, None)
    assert onboard.run_base_frame(one) == "base_link"


@pytest.mark.parametrize(("fmt", "name"), FORMATS)
def test_evaluate_reference_log_recovers_the_known_offset(tmp_path: Path, fmt: str, name: str) -> None:
    log = onboard_log(tmp_path / name, fmt)
    run = run_folder(tmp_path / "run", log)
    res = evaluate_runs([run], reference="log")
    r = res.runs[0]
    # accuracy: the run is the truth
    assert r.metrics.position_m.max == pytest.approx(0.0, abs=1e-8)
    ob = r.onboard
    assert ob.reference["kind"] == "tf" and "best of 2" in ob.chosen
    m = ob.evaluation.metrics
    want = _expected_difference()
    idx = ob.evaluation.association.est_index
    # the first run stamp is before the localizer's first sample, the last after its last
    assert m.n_matched == N - 2 and ob.evaluation.association.n_before == 1
    np.testing.assert_allclose(ob.evaluation.position_error_m, want[idx], atol=1e-8)
    assert m.yaw_rad.mean == pytest.approx(E_YAW, abs=1e-9)
    # the same figure from /amcl_pose, interpolated at the run's stamps
    by_topic = evaluate_runs([run], reference_topic="/amcl_pose").runs[0].onboard
    assert by_topic.reference["topic"] == "/amcl_pose" and by_topic.chosen == "--reference-topic /amcl_pose"
    np.testing.assert_allclose(by_topic.evaluation.position_error_m,
                               want[by_topic.evaluation.association.est_index], atol=1e-8)
    assert by_topic.evaluation.max_gap_s == pytest.approx(0.3)  # 1.5 x the reference's 0.2 s


def test_report_keeps_agreement_apart_from_accuracy(tmp_path: Path) -> None:
    log = onboard_log(tmp_path / "l.bag", "ros1")
    est = belief(np.arange(N) * DT / 1e9)  # the run agrees with the onboard localizer exactly
    run = run_folder(tmp_path / "run", log, est)
    # through the CLI: its table, then the report folder it wrote
    code, stdout, stderr = _cli("evaluate", run, "--reference", "log", "--out", tmp_path / "rep")
    assert code == 0, stderr
    assert "Agreement with the onboard localizer (not accuracy)" in stdout
    assert "run: onboard reference TF map -> odom on /tf" in stderr
    out = tmp_path / "rep"
    doc = json.loads((out / "metrics.json").read_text())
    r = doc["runs"][0]
    assert r["onboard_agreement"]["position_difference_m"]["max"] == pytest.approx(0.0, abs=1e-8)
    assert r["onboard_agreement"]["time_within_m"]["0.1"] == pytest.approx(1.0)
    assert "not accuracy" in r["onboard_agreement"]["meaning"]
    # accuracy is the truth's: the known offset
    assert r["metrics"]["position_m"]["mean"] == pytest.approx(float(_expected_difference().mean()), abs=1e-8)
    assert doc["settings"]["reference"] == "log"
    assert doc["files"]["onboard_agreement_csv"] == "onboard_agreement.csv"
    rows = (out / "onboard_agreement.csv").read_text().splitlines()
    assert rows[0] == "run,stamp_ns,time_s,position_difference_m,yaw_difference_rad" and len(rows) == 1 + N - 2
    md = (out / "report.md").read_text()
    assert "## Agreement with the onboard localizer (not accuracy)" in md
    assert "TF map -> odom on /tf" in md
    assert "Agreement with the onboard localizer" in (out / "report.html").read_text()
    assert "onboard_run.png" in doc["files"]["figures"]["run"] and (out / "onboard_run.png").stat().st_size
    # without --reference nothing of it (no section, no file)
    plain = evaluate_runs([run])
    assert "onboard_agreement" not in plain.to_dict()["runs"][0]
    assert onboard.report_markdown(plain.runs) == [] and onboard.write_files(plain.runs, tmp_path) == {}


def test_reference_align_fits_a_localizer_in_another_map_frame(tmp_path: Path) -> None:
    log = onboard_log(tmp_path / "l.bag", "ros1", frame=(14.5, -3.0, 0.03))
    run = run_folder(tmp_path / "run", log)
    raw = evaluate_runs([run], reference="log").runs[0]
    assert raw.onboard.evaluation.metrics.position_m.median > 10.0
    (hint,) = [w for w in raw.warnings if "onboard localizer" in w]
    assert "map frame is likely not the run's map's" in hint and "--reference-align se2" in hint
    fit = evaluate_runs([run], reference="log", reference_align="se2")
    ob = fit.runs[0].onboard
    assert fit.runs[0].evaluation.align == "none"  # the ground truth's alignment is its own
    assert ob.evaluation.metrics.position_m.max == pytest.approx(0.0, abs=1e-6)
    # the run moved into the localizer's frame: the frame offset itself
    np.testing.assert_allclose(ob.evaluation.transform, [14.5, -3.0, 0.03], atol=1e-6)
    assert fit.settings["reference_align"] == "se2" and not ob.warnings


def _cli(*args: object) -> tuple[int, str, str]:
    res = CliRunner().invoke(app, [str(a) for a in args])
    return res.exit_code, res.stdout, res.stderr


def _one_error_line(code: int, err: str) -> str:
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def test_cli_evaluate_reference_bad_input(tmp_path: Path) -> None:
    log = onboard_log(tmp_path / "l.bag", "ros1")
    run = run_folder(tmp_path / "run", log)
    line = _one_error_line(*_cli("evaluate", run, "--reference-topic", "/nope", "--out", tmp_path / "r2")[::2])
    assert "'/nope' is not in" in line and "['/tf', '/amcl_pose']" in line
    # in the log, but an operator's input
    line = _one_error_line(*_cli("evaluate", run, "--reference-topic", "/initialpose", "--out",
                                 tmp_path / "r5")[::2])
    assert "'/initialpose' (geometry_msgs/msg/PoseWithCovarianceStamped)" in line
    assert "is not a localizer output" in line and "['/tf', '/amcl_pose']" in line
    # D19: the ground truth is a pose topic in frame map, left out on purpose: say that
    line = _one_error_line(*_cli("evaluate", run, "--reference-topic", "/ground_truth", "--out",
                                 tmp_path / "r6")[::2])
    assert "'/ground_truth'" in line and "is the log's ground-truth topic" in line
    assert f"--ground-truth {log}:/ground_truth" in line and "['/tf', '/amcl_pose']" in line
    assert "not a localizer output" not in line
    line = _one_error_line(*_cli("evaluate", run, "--reference", "gps", "--out", tmp_path / "r3")[::2])
    assert "'gps'" in line and "['log']" in line
    bare = onboard_log(tmp_path / "bare.bag", "ros1", tf="none", amcl=False)
    run2 = run_folder(tmp_path / "run2", bare)
    line = _one_error_line(*_cli("evaluate", run2, "--reference", "log", "--out", tmp_path / "r4")[::2])
    assert "no onboard localizer output" in line and "looked for a dynamic TF map -> odom" in line


def test_bare_tum_estimate_has_no_log_to_take_a_reference_from(tmp_path: Path) -> None:
    log = onboard_log(tmp_path / "l.bag", "ros1")
    run = run_folder(tmp_path / "run", log)
    with pytest.raises(EvaluationError, match=r"bare TUM file.*--reference log"):
        evaluate_runs([run / "trajectory.tum"], ground_truth=f"{log}:/ground_truth", reference="log")


def test_cli_inspect_lists_the_onboard_localizer(tmp_path: Path) -> None:
    log = onboard_log(tmp_path / "l", "ros2-mcap")
    code, out, err = _cli("inspect", log)
    assert code == 0, err
    assert "onboard localizer output" in out and "/amcl_pose (PoseWithCovarianceStamped" in out
    assert "/initialpose" not in out.split("onboard localizer output")[1]
    code, out, err = _cli("inspect", log, "--json")
    assert code == 0, err
    locs = json.loads(out)["localizers"]
    assert [c["topic"] for c in locs] == ["/tf", "/amcl_pose"]
    assert locs[0]["rate_hz"] == pytest.approx(5.0) and locs[1]["frame_id"] == "map"


def test_an_unknown_reference_alignment_is_named_as_such(tmp_path: Path) -> None:
    log = onboard_log(tmp_path / "log.bag", "ros1")
    run = run_folder(tmp_path / "run", log)
    with pytest.raises(EvaluationError, match=r"--reference-align 'nope' unknown; expected one of"):
        evaluate_runs([run], ground_truth=f"{log}:/ground_truth", reference="log", reference_align="nope")
