from __future__ import annotations

import json
import re

import numpy as np
import pytest
from typer.testing import CliRunner

from tagloc_cli.cli.app import app
from test_evaluation_support import BASE_NS, make_ground_truth, make_run, tum_line


def run_cli(*args):
    return CliRunner().invoke(app, ["evaluate", *map(str, args)])


def assert_user_error(res, *fragments):
    assert res.exit_code == 2, (res.exit_code, res.stdout, res.stderr)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("tagloc: error: ")
    assert "Traceback" not in res.stderr and "Traceback" not in res.stdout
    for f in fragments:
        assert f in lines[0], (f, lines[0])


@pytest.fixture
def setup(tmp_path):
    gt = make_ground_truth(tmp_path / "gt.tum")
    a = make_run(tmp_path / "amcl", mode="amcl", laser_range_m=5.0, seed=1)
    b = make_run(tmp_path / "fused", mode="fused", laser_range_m=20.0, offset_m=0.05, seed=2)
    return tmp_path, gt, a, b


def test_two_runs_table_and_report(setup):
    root, gt, a, b = setup
    res = run_cli(a, b, "--ground-truth", gt, "--out", root / "rep", "--align", "none")
    assert res.exit_code == 0, res.stderr
    assert "AMCL" in res.stdout and "Proposed (paper)" in res.stdout
    assert "Low 5 m" in res.stdout and "High 20 m" in res.stdout
    assert "report written to" in res.stderr
    doc = json.loads((root / "rep" / "metrics.json").read_text())
    assert [r["technique"] for r in doc["comparison"]] == ["AMCL", "Proposed (paper)"]
    # The default matching gap comes from the ground truth's rate; each run records the value used.
    assert doc["settings"]["max_gap_s"] == "auto"
    gaps = [r["association"]["max_gap_s"] for r in doc["runs"]]
    assert all(g >= 0.1 for g in gaps) and len(set(gaps)) == 1


def test_options_reach_the_library(setup):
    root, gt, a, _ = setup
    res = run_cli(a, "-g", gt, "-o", root / "rep", "--align", "se2", "--max-gap", "0.5",
                  "--delta", "2", "--converge-threshold", "0.5", "--converge-hold", "1",
                  "--lost-threshold", "0.2")
    assert res.exit_code == 0, res.stderr
    doc = json.loads((root / "rep" / "metrics.json").read_text())
    s = doc["settings"]
    assert (s["align"], s["max_gap_s"], s["delta_m"]) == ("se2", 0.5, 2.0)
    m = doc["runs"][0]["metrics"]
    assert (m["converge_threshold_m"], m["converge_hold_s"], m["lost_threshold_m"]) == (0.5, 1.0,
                                                                                        0.2)
    assert m["rpe"]["delta_m"] == 2.0


def test_run_folder_without_trajectory(setup):
    root, gt, _, _ = setup
    (root / "empty").mkdir()
    assert_user_error(run_cli(root / "empty", "-g", gt, "-o", root / "rep"),
                      "empty", "no trajectory.csv or trajectory.tum")
    assert not (root / "rep").exists()


def test_tum_file_with_bad_row(setup):
    root, _, a, _ = setup
    bad = root / "bad_gt.tum"
    bad.write_text("# ground truth\n" + tum_line(BASE_NS, 0, 0, 0) + "\n"
                   + "1700000000.1 1.0 2.0 0 0 0\n")
    assert_user_error(run_cli(a, "-g", bad, "-o", root / "rep"),
                      "bad_gt.tum", "line 3", "8 numbers")


def test_no_overlap_in_time(setup):
    root, _, a, _ = setup
    late = root / "late.tum"
    late.write_text(tum_line(BASE_NS + 100 * 10**9, 0, 0, 0) + "\n"
                    + tum_line(BASE_NS + 101 * 10**9, 1, 0, 0) + "\n")
    res = run_cli(a, "-g", late, "-o", root / "rep")
    assert_user_error(res, "1700000000.000..1700000020.000 s",
                      "1700000100.000..1700000101.000 s", "do not overlap at all",
                      "starts 80.000 s after the estimate ends", "--time-offset")
    assert "--max-gap" not in res.stderr


def test_nan_in_poses(setup):
    root, gt, a, b = setup
    csv_path = a / "trajectory.csv"
    lines = csv_path.read_text().splitlines()
    f = lines[5].split(",")
    f[1] = "nan"
    lines[5] = ",".join(f)
    csv_path.write_text("\n".join(lines) + "\n")
    assert_user_error(run_cli(a, "-g", gt, "-o", root / "rep"),
                      "trajectory.csv", "line 6", "x_m is nan")
    nan_tum = root / "nan.tum"
    nan_tum.write_text(tum_line(BASE_NS, 0, 0, 0) + "\n1700000000.5 0 nan 0 0 0 0 1\n")
    assert_user_error(run_cli(b, "-g", nan_tum, "-o", root / "rep"),
                      "nan.tum", "line 2", "y is nan")


def test_missing_run_folder(setup):
    root, gt, _, _ = setup
    assert_user_error(run_cli(root / "nope", "-g", gt, "-o", root / "rep"),
                      "run folder", "nope", "does not exist")


def test_report_dir_exists_without_force(setup):
    root, gt, a, _ = setup
    (root / "rep").mkdir()
    assert_user_error(run_cli(a, "-g", gt, "-o", root / "rep"), "rep", "--force")
    assert list((root / "rep").iterdir()) == []
    res = run_cli(a, "-g", gt, "-o", root / "rep", "--force")
    assert res.exit_code == 0, res.stderr
    assert (root / "rep" / "report.html").exists()


def test_bad_align_and_no_ground_truth_for_bare_tum(setup):
    root, gt, a, _ = setup
    assert_user_error(run_cli(a, "-g", gt, "-o", root / "rep", "--align", "sim3"),
                      "--align 'sim3'", "none")
    assert_user_error(run_cli(a / "trajectory.tum", "-o", root / "rep"),
                      "bare TUM file", "--ground-truth")
    # run.json names a log that is not there: say so, and how to give ground truth instead.
    assert_user_error(run_cli(a, "-o", root / "rep"), "run.bag", "does not exist",
                      "--ground-truth")


def test_map_agreement_of_a_run_without_its_log_asks_for_log_only(setup):
    # D25: -g was given; what map agreement lacks is the log its scans come from.
    from test_evaluation_support import make_map

    root, gt, a, _ = setup
    m = make_map(root)
    res = run_cli(a / "trajectory.tum", "--map", m, "-g", gt, "-o", root / "rep")
    assert_user_error(res, "trajectory.tum", "no run.json naming its log",
                      "map agreement (the run's scans) reads it: pass --log LOG")
    assert "--ground-truth" not in res.stderr
    # a run folder whose log has moved: --log says where it is now (-g would not help)
    res = run_cli(a, "--map", m, "-g", gt, "-o", root / "rep")
    assert_user_error(res, "run.bag", "does not exist", "pass --log to say where it is now")
    assert "--ground-truth" not in res.stderr


def test_time_offset_shifts_the_ground_truth(tmp_path):
    """A ground truth on a clock 0.5 s ahead: the moving robot's error is large until the offset
    is given back, then it is the run's own (offset 0.05 m in y, small noise)."""
    from tagloc_cli.trajectory.tum import read_tum, write_tum

    gt = make_ground_truth(tmp_path / "gt.tum")
    g = read_tum(gt)
    ahead = tmp_path / "gt_ahead.tum"
    write_tum(ahead, g.stamps_ns + 500_000_000, g.poses)
    run = make_run(tmp_path / "run", offset_m=0.05, noise_m=0.001, yaw_noise_rad=0.0005, t0_s=1.0,
                   duration_s=15.0)
    means = {}
    for name, args in (("plain", []), ("shifted", ["--time-offset", "-0.5"])):
        res = run_cli(run, "-g", ahead, "-o", tmp_path / name, *args)
        assert res.exit_code == 0, res.stderr
        doc = json.loads((tmp_path / name / "metrics.json").read_text())
        means[name] = doc["runs"][0]["metrics"]["position_m"]["mean"]
        assert doc["settings"]["time_offset_s"] == (-0.5 if args else 0.0)
    assert means["shifted"] == pytest.approx(0.05, abs=0.005)
    assert means["plain"] > 2 * means["shifted"]
    res = run_cli(run, "-g", ahead, "-o", tmp_path / "bad", "--time-offset", "nan")
    assert_user_error(res, "--time-offset")


def test_quiet_prints_only_the_report_folder(setup):
    root, gt, a, b = setup
    res = run_cli(a, b, "-g", gt, "-o", root / "rep", "-q")
    assert res.exit_code == 0, res.stderr
    assert res.stdout.strip() == str(root / "rep") and res.stderr == ""
    assert (root / "rep" / "metrics.json").is_file()


def test_table_to_a_pipe_is_never_cut(tmp_path):
    # Written to a file or pipe (as here), the table keeps every row whole on one line, however
    # long the run's name: no 80-column folding.
    gt = make_ground_truth(tmp_path / "gt.tum")
    name = "a_run_folder_with_a_rather_long_name_from_a_parameter_sweep_seed_0001"
    run = make_run(tmp_path / name, mode="fused", tag_update="hybrid", laser_range_m=20.0)
    res = run_cli(run, "-g", gt, "-o", tmp_path / "rep")
    assert res.exit_code == 0, res.stderr
    doc = json.loads((tmp_path / "rep" / "metrics.json").read_text())
    row = doc["comparison"][0]
    line = next(ln for ln in res.stdout.splitlines() if name in ln)
    assert "Fused (hybrid)" in line and f"{row['position_mean_m']:.3f}" in line
    assert f"{row['yaw_max_rad']:.3f}" in line


def test_table_shows_the_matched_count_when_ground_truth_covers_part_of_a_run(tmp_path):
    # D23: a sparse or short ground truth: the errors describe the matched estimates only.
    short = make_ground_truth(tmp_path / "short.tum", duration_s=10.0)
    full = make_ground_truth(tmp_path / "gt.tum")
    run = make_run(tmp_path / "amcl", mode="amcl")  # 201 estimates over 20 s
    res = run_cli(run, "-g", short, "-o", tmp_path / "rep")
    assert res.exit_code == 0, res.stderr
    assert "matched" in res.stdout
    line = next(ln for ln in res.stdout.splitlines() if ln.split()[:1] == ["amcl"])
    assert "101/201" in line.split()
    res = run_cli(run, "-g", full, "-o", tmp_path / "rep2")
    assert res.exit_code == 0 and "matched" not in res.stdout and "/201" not in res.stdout


def test_a_ground_truth_far_from_the_estimates_is_warned_of(tmp_path):
    """A ground truth in another frame (1000 m off): the errors are that offset, and one stderr
    line says the two do not overlap, naming both files; the metrics are the same as without it."""
    from tagloc_cli.trajectory.tum import read_tum, write_tum

    gt = make_ground_truth(tmp_path / "gt.tum")
    g = read_tum(gt)
    far = tmp_path / "gt_far.tum"
    write_tum(far, g.stamps_ns, g.poses + np.array([1000.0, 0.0, 0.0]))
    run = make_run(tmp_path / "run", offset_m=0.05, noise_m=0.001)
    docs, warned = {}, {}
    for name, truth, args in (("near", gt, []), ("far", far, []), ("far_se2", far, ["--align", "se2"])):
        res = run_cli(run, "-g", truth, "-o", tmp_path / name, "-q", *args)
        assert res.exit_code == 0, res.stderr
        assert res.stdout.strip() == str(tmp_path / name)  # data on stdout, unchanged
        docs[name] = json.loads((tmp_path / name / "metrics.json").read_text())["runs"][0]["metrics"]
        warned[name] = [ln for ln in res.stderr.splitlines() if "do not overlap" in ln]
    assert warned["near"] == [] and warned["far_se2"] == []  # aligned: the metrics overlap
    assert len(warned["far"]) == 1, warned
    line = warned["far"][0]
    assert line.startswith("tagloc: warning: ") and "gt_far.tum" in line and "trajectory.tum" in line
    gap_m = float(re.search(r"overlap: (\S+) m apart, more than either spans", line).group(1))
    assert 900.0 < gap_m < 1000.0  # 1000 m less the trajectory's own width
    assert docs["far"]["position_m"]["mean"] == pytest.approx(1000.0, abs=1.0)  # still measured
