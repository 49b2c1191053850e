from __future__ import annotations

import base64
import csv
import json
import re

import numpy as np
import pytest

from tagloc_cli import geometry
from tagloc_cli.errors import EvaluationError, OutputError, TaglocError
from tagloc_cli.evaluation.api import evaluate_runs
from tagloc_cli.evaluation.ground_truth import parse_ground_truth
from tagloc_cli.evaluation.report import write_report
from test_evaluation_support import (
    BASE_NS,
    make_ground_truth,
    make_map,
    make_run,
    make_tags,
    truth_poses,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture
def two_runs(tmp_path):
    gt = make_ground_truth(tmp_path / "gt.tum")
    m, t = make_map(tmp_path), make_tags(tmp_path)
    a = make_run(tmp_path / "amcl_low", mode="amcl", laser_range_m=5.0, offset_m=0.3,
                 map_path=m, tags_path=t, seed=1)
    b = make_run(tmp_path / "fused_high", mode="fused", laser_range_m=20.0, offset_m=0.05,
                 map_path=m, tags_path=t, seed=2)
    return tmp_path, gt, [a, b]


def test_two_runs_full_report(two_runs):
    root, gt, runs = two_runs
    res = evaluate_runs(runs, ground_truth=gt)
    rows = res.comparison()
    assert [r["technique"] for r in rows] == ["AMCL", "Proposed (paper)"]
    assert [r["laser_range"] for r in rows] == ["Low (5 m)", "High (20 m)"]
    # The run with the larger offset has the larger error (offset 0.3 vs 0.05 m in y).
    assert rows[0]["position_mean_m"] > 0.25 > 0.1 > rows[1]["position_mean_m"]
    out = write_report(res, root / "report")
    names = sorted(p.name for p in out.iterdir())
    for expected in ("metrics.json", "errors.csv", "report.md", "report.html",
                     "errors_amcl_low.png", "trajectory_amcl_low.png", "histogram_amcl_low.png",
                     "errors_fused_high.png", "trajectory_fused_high.png",
                     "histogram_fused_high.png"):
        assert expected in names
    for png in out.glob("*.png"):
        assert png.read_bytes()[:8] == PNG_MAGIC
    # Nothing left beside the report (the temporary folder was renamed).
    assert not [p for p in root.iterdir() if p.name.startswith(".report")]

    doc = json.loads((out / "metrics.json").read_text())
    assert len(doc["runs"]) == 2 and len(doc["comparison"]) == 2
    r0 = doc["runs"][0]
    assert r0["metrics"]["position_m"]["mean"] == pytest.approx(rows[0]["position_mean_m"])
    assert r0["association"]["n_matched"] == 201
    assert set(r0["metrics"]["segments"]) == {"tags", "no_tags"}
    assert doc["settings"]["align"] == "none"

    with (out / "errors.csv").open() as f:
        table = list(csv.DictReader(f))
    assert len(table) == 402
    assert {r["run"] for r in table} == {"amcl_low", "fused_high"}
    amcl = np.array([float(r["position_error_m"]) for r in table if r["run"] == "amcl_low"])
    assert amcl.mean() == pytest.approx(rows[0]["position_mean_m"], abs=1e-8)
    assert table[0]["time_s"] == "0.000000000" and table[0]["segment"] == "tags"

    md = (out / "report.md").read_text()
    assert "| AMCL | Low (5 m) |" in md and "| Proposed (paper) | High (20 m) |" in md
    assert "![errors_amcl_low.png](errors_amcl_low.png)" in md

    html = (out / "report.html").read_text()
    imgs = re.findall(r"src='data:image/png;base64,([A-Za-z0-9+/=]+)'", html)
    assert len(imgs) == 6
    assert all(base64.b64decode(i)[:8] == PNG_MAGIC for i in imgs)
    # Self-contained: every src is an embedded image, nothing is linked.
    assert html.count("src=") == 6 and "href=" not in html


def test_technique_follows_the_recorded_update(tmp_path):
    # A fused run is labelled by the update its run.json records; one that records none is not
    # taken for the paper's method.
    gt = make_ground_truth(tmp_path / "gt.tum")
    updates = ("hybrid", "weight", "resample", None)
    runs = [make_run(tmp_path / str(u), mode="fused", tag_update=u) for u in updates]
    runs.append(make_run(tmp_path / "laser", mode="amcl"))
    labels = [r.technique for r in evaluate_runs(runs, ground_truth=gt).runs]
    assert labels == ["Fused (hybrid)", "Fused (weight)", "Proposed (paper)", "Fused", "AMCL"]


def test_segments_and_convergence_follow_the_data(tmp_path):
    gt = make_ground_truth(tmp_path / "gt.tum")
    run = make_run(tmp_path / "r", offset_m=0.0, noise_m=0.0, with_tum=False)  # edits the CSV
    # Make the estimate lost (2 m off) for the first 3 s, then exact.
    csv_path = run / "trajectory.csv"
    lines = csv_path.read_text().splitlines()
    out = [lines[0]]
    for line in lines[1:]:
        f = line.split(",")
        if int(f[0]) < BASE_NS + 3_000_000_000:
            f[2] = str(float(f[2]) + 2.0)
        out.append(",".join(f))
    csv_path.write_text("\n".join(out) + "\n")
    res = evaluate_runs([run], ground_truth=gt, converge_hold_s=2.0)
    m = res.runs[0].metrics
    assert m.converge_time_s == pytest.approx(3.0)
    assert m.lost_fraction == pytest.approx(3.0 / 20.0)
    assert m.segments["tags"].lost_fraction == pytest.approx(0.3)
    assert m.segments["no_tags"].lost_fraction == pytest.approx(0.0)
    assert m.segments["no_tags"].position_m.max < 0.05


def test_alignment_modes_through_evaluate_runs(tmp_path):
    gt = make_ground_truth(tmp_path / "gt.tum")
    run = make_run(tmp_path / "r", offset_m=0.0, noise_m=0.0, yaw_noise_rad=0.0, with_tum=False)
    # A rigidly moved estimate: only the aligned modes see it as exact.
    csv_path = run / "trajectory.csv"
    t = np.array([1.0, -2.0, 0.4])
    lines = csv_path.read_text().splitlines()
    out = [lines[0]]
    for line in lines[1:]:
        f = line.split(",")
        p = geometry.se2_compose(t, [float(f[1]), float(f[2]), float(f[3])])
        f[1:4] = [repr(float(v)) for v in p]
        out.append(",".join(f))
    csv_path.write_text("\n".join(out) + "\n")
    none = evaluate_runs([run], ground_truth=gt).runs[0].metrics
    assert none.position_m.min > 0.5
    for mode in ("origin", "se2"):
        res = evaluate_runs([run], ground_truth=gt, align=mode).runs[0]
        assert res.metrics.position_m.max < 1e-9, mode
        assert res.metrics.yaw_rad.max < 1e-9, mode
        np.testing.assert_allclose(geometry.se2_compose(res.evaluation.transform, t), 0,
                                   atol=1e-9)


def test_report_dir_refused_then_forced(two_runs):
    root, gt, runs = two_runs
    res = evaluate_runs(runs[:1], ground_truth=gt)
    write_report(res, root / "report")  # an earlier report, with a file of its reader's
    (root / "report" / "old.txt").write_text("old")
    with pytest.raises(OutputError, match="exists; pass --force"):
        write_report(res, root / "report")
    assert (root / "report" / "old.txt").exists()
    write_report(res, root / "report", force=True)
    assert not (root / "report" / "old.txt").exists()
    assert (root / "report" / "metrics.json").exists()


def test_force_never_replaces_a_folder_that_is_not_a_report(two_runs):
    # before: write_report(force=True) deleted any folder at the target (a user's project)
    root, gt, runs = two_runs
    res = evaluate_runs(runs[:1], ground_truth=gt)
    (root / "proj" / "src").mkdir(parents=True)
    (root / "proj" / "src" / "code.py").write_text("keep")
    with pytest.raises(OutputError, match=r"'src/code.py'.*choose another --out"):
        write_report(res, root / "proj", force=True)
    assert (root / "proj" / "src" / "code.py").read_text() == "keep"


def test_missing_map_is_a_warning_not_a_failure(tmp_path):
    gt = make_ground_truth(tmp_path / "gt.tum")
    run = make_run(tmp_path / "r", map_path=tmp_path / "nope.yaml")
    res = evaluate_runs([run], ground_truth=gt)
    assert any("nope.yaml" in w for w in res.warnings)
    write_report(res, tmp_path / "rep")
    assert (tmp_path / "rep" / "trajectory_r.png").exists()


def test_partial_overlap_counts_unmatched(tmp_path):
    gt = make_ground_truth(tmp_path / "gt.tum", duration_s=10.0)
    run = make_run(tmp_path / "r", duration_s=20.0)
    res = evaluate_runs([run], ground_truth=gt)
    a = res.runs[0].evaluation.association
    assert a.n_matched == 101 and a.n_after == 100
    assert any("100 of 201 estimates not matched" in w for w in res.warnings)


def test_tum_only_run_and_bad_settings(tmp_path):
    gt = make_ground_truth(tmp_path / "gt.tum")
    run = make_run(tmp_path / "r", with_csv=False)
    res = evaluate_runs([run], ground_truth=gt)
    assert res.runs[0].metrics.n_matched == 201
    assert res.runs[0].metrics.segments == {}
    with pytest.raises(EvaluationError, match="--align 'sim3'"):
        evaluate_runs([run], ground_truth=gt, align="sim3")
    with pytest.raises(EvaluationError, match="--max-gap -1"):
        evaluate_runs([run], ground_truth=gt, max_gap_s=-1.0)
    with pytest.raises(EvaluationError, match="--delta 0"):
        evaluate_runs([run], ground_truth=gt, delta_m=0.0)


def test_ground_truth_spec_parsing(tmp_path):
    (tmp_path / "gt.tum").write_text("1 0 0 0 0 0 0 1\n")
    (tmp_path / "log.bag").write_bytes(b"")
    assert parse_ground_truth(None).kind == "run_log"
    assert parse_ground_truth(tmp_path / "gt.tum").kind == "tum"
    s = parse_ground_truth(f"{tmp_path / 'log.bag'}:/gt/odom")
    assert (s.kind, s.path, s.topic) == ("log", str(tmp_path / "log.bag"), "/gt/odom")
    assert parse_ground_truth(tmp_path / "log.bag").topic is None
    with pytest.raises(EvaluationError, match="does not exist"):
        parse_ground_truth(tmp_path / "missing.tum")
    with pytest.raises(EvaluationError, match="ground-truth log"):
        parse_ground_truth(f"{tmp_path / 'missing.bag'}:/gt")


def _write_gt_bag(path, fmt, stamps_ns, poses):
    from tagloc_cli.logs import LogWriter, build

    with LogWriter(path, fmt) as w:
        s = w.store
        w.add_topic("/ground_truth", "nav_msgs/msg/Odometry")
        for t, p in zip(stamps_ns.tolist(), poses, strict=True):
            w.write("/ground_truth", t, build.odometry(s, t, "map", "base_link",
                                                       (p[0], p[1], p[2])))


@pytest.mark.parametrize("fmt", ["ros1", "ros2-mcap"])
def test_ground_truth_from_the_runs_log(tmp_path, fmt):
    k = np.arange(0, 1001)
    stamps = BASE_NS + k * 20_000_000
    bag = tmp_path / ("gt.bag" if fmt == "ros1" else "gt_mcap")
    _write_gt_bag(bag, fmt, stamps, truth_poses(k / 50.0))
    run = make_run(tmp_path / "r", log=str(bag))
    tum = make_ground_truth(tmp_path / "gt.tum")
    by_log = evaluate_runs([run]).runs[0]  # default: the log named in run.json
    by_tum = evaluate_runs([run], ground_truth=tum).runs[0]
    by_topic = evaluate_runs([run], ground_truth=f"{bag}:/ground_truth").runs[0]
    assert by_log.metrics.n_matched == by_tum.metrics.n_matched == 201
    for other in (by_tum, by_topic):
        np.testing.assert_allclose(by_log.evaluation.position_error_m,
                                   other.evaluation.position_error_m, atol=1e-8)
        np.testing.assert_allclose(by_log.evaluation.yaw_error_rad,
                                   other.evaluation.yaw_error_rad, atol=1e-8)
    assert by_log.ground_truth.endswith(":/ground_truth")
    with pytest.raises(TaglocError, match="/nope") as e:
        evaluate_runs([run], ground_truth=f"{bag}:/nope")
    assert "\n" not in str(e.value)
