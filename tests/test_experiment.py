"""tagloc experiment on the shipped corridor logs (one seed): Table 1 shape and the fused gain."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from tagloc_cli.cli.app import app
from tagloc_cli.experiment import MODES, Case, CaseResult, run_experiment
from tagloc_cli.experiment_report import seed_band

runner = CliRunner()


def test_experiment_one_seed(tmp_path):
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    res = runner.invoke(app, ["experiment", "--seeds", "1", "--jobs", "2", "--out", str(tmp_path / "exp"),
                              "--sample-logs", str(root / "sample_logs"), "--maps", str(root / "maps")])
    assert res.exit_code == 0, res.output
    # stderr is not a terminal here: one line per finished case, in finishing order
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("experiment: ")]
    assert [ln.split()[1] for ln in lines] == [f"{k}/6" for k in range(1, 7)]
    assert {ln.split()[2].rstrip(":") for ln in lines} == {f"{m}_{la}_s0" for m in MODES
                                                           for la in ("low", "high")}
    data = json.loads((tmp_path / "exp" / "experiment.json").read_text())
    rows = {(r["mode"], r["laser"]): r for r in data["table"]}
    assert set(rows) == {(m, la) for m in ("amcl", "fused", "hybrid") for la in ("low", "high")}
    for laser in ("low", "high"):
        # the tags must make the along-corridor error smaller than laser-only AMCL's
        for mode in ("fused", "hybrid"):
            assert rows[(mode, laser)]["pos_mean_m"] < 0.8 * rows[("amcl", laser)]["pos_mean_m"]
    assert (tmp_path / "exp" / "table1.md").read_text().count("|") > 20
    assert (tmp_path / "exp" / "report" / "report.html").is_file()
    assert len(list((tmp_path / "exp" / "runs").iterdir())) == 6
    assert "Table 1" in res.stdout
    # the table to a pipe is whole: each row on one line, to the paper's yaw column
    for r in data["table"]:
        line = next(ln for ln in res.stdout.splitlines()
                    if r["technique"] in ln and r["laser_range"] in ln)
        assert f"{r['pos_mean_m']:.3f} ± {r['pos_std_m']:.3f}" in line
        paper_yaw = "-" if r["mode"] == "hybrid" else f"{r['paper_yaw_rad']:.3f}"
        assert [c.strip() for c in line.split("│") if c.strip()][-1] == paper_yaw, line
    _check_report(tmp_path / "exp", data)
    # the same seeds give the same numbers whatever the number of jobs
    again = run_experiment(root / "sample_logs", root / "maps", tmp_path / "again", seeds=1, jobs=1)
    assert [c.pos_mean_m for c in again.cases] == [c["pos_mean_m"] for c in data["cases"]]


def test_experiment_bad_input(tmp_path):
    res = runner.invoke(app, ["experiment", "--sample-logs", str(tmp_path), "--out", str(tmp_path / "e")])
    assert res.exit_code == 2
    assert "corridor_low.bag" in res.stderr and "does not exist" in res.stderr
    assert not (tmp_path / "e").exists()
    res = runner.invoke(app, ["experiment", "--seeds", "0", "--out", str(tmp_path / "e")])
    assert res.exit_code == 2 and "--seeds" in res.stderr


def _check_report(exp, data):
    """The experiment's own report: Table 1 with every row, one figure per row over all seeds,
    every run folder named as it is after the rename (never the temporary folder)."""
    rep = exp / "report"
    md = (rep / "report.md").read_text()
    for r in data["table"]:
        assert (f"| {r['technique']} | {r['laser_range']} | {r['seeds']} | "
                f"{r['pos_mean_m']:.3f} ± {r['pos_std_m']:.3f} |") in md
        png = rep / f"errors_{r['mode']}_{r['laser']}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f"]({png.name})" in md
    html = (rep / "report.html").read_text()
    assert html.count("src='data:image/png;base64,") == 6
    seed0 = json.loads((rep / "seed0" / "metrics.json").read_text())
    assert sorted(r["path"] for r in seed0["runs"]) == sorted(str(p) for p in (exp / "runs").iterdir())
    for f in [rep / "report.md", rep / "report.html", *(rep / "seed0").glob("*.md"),
              rep / "seed0" / "metrics.json"]:
        assert ".tmp" not in f.read_text(), f
    for c in data["cases"]:
        assert f"| {c['case']} | {exp / 'runs' / c['case']} |" in md


def _case(seed, t, pos, yaw):
    t = np.asarray(t, dtype=float)
    return CaseResult(Case("amcl", "low", seed), 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, t,
                      np.asarray(pos, dtype=float), np.asarray(yaw, dtype=float))


def test_seed_band_over_a_common_grid():
    # Three seeds whose errors are straight lines; the grid is the time all three cover
    # (0.1 .. 0.3 s), and at 0.2 s the values are 1, 2 and 4 (by hand: the lines at 0.2 s).
    cases = [_case(0, [0.0, 0.4], [0.8, 1.2], [0, 0]),      # 1.0 at 0.2 s
             _case(1, [0.1, 0.3], [1.0, 3.0], [0, 0]),      # 2.0 at 0.2 s
             _case(2, [0.0, 0.3, 0.5], [4.0, 4.0, 0.0], [0, 0])]  # 4.0 at 0.2 s
    b = seed_band(cases, "position_error_m")
    assert b["time_s"] == pytest.approx([0.1, 0.2, 0.3])
    assert b["median"] == pytest.approx([1.0, 2.0, 3.0])  # of (0.9, 1, 4), (1, 2, 4), (1.1, 3, 4)
    assert b["min"] == pytest.approx([0.9, 1.0, 1.1]) and b["max"] == pytest.approx([4.0] * 3)
    assert (b["q25"][1], b["q75"][1]) == pytest.approx((1.5, 3.0))  # linear between ranks


def test_experiment_workers_start_after_the_caller_ran_opencvs_thread_pool() -> None:
    """The pool forks the caller: a worker set-up that touches OpenCV's thread pool (as
    cv2.setNumThreads does) hangs for good in a child forked after the caller used that pool.
    Run in a fresh process group with a timeout, so a hang fails here and leaves nothing behind."""
    import os
    import signal
    import subprocess
    import sys

    code = (
        "import numpy as np, cv2\n"
        "img = np.random.default_rng(0).random((2000, 2000)).astype(np.float32)\n"
        "cv2.GaussianBlur(img, (31, 31), 5)\n"  # OpenCV's thread pool runs in the caller
        "from tagloc_cli.experiment import worker_pool\n"
        "with worker_pool(2) as pool:\n"
        "    print(sum(pool.map(abs, [-1, -2, -3])))\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        raise AssertionError("experiment's workers hung at start-up") from None
    assert proc.returncode == 0, err
    assert out.strip() == "6"


def test_bad_parameter_values_fail_before_any_case_runs(tmp_path) -> None:
    """A --params value the replay would refuse (alpha1: nan, a negative tag gate) is refused by
    the up-front check, naming --params, not by the first case inside a worker."""
    from tagloc_cli.errors import ParamError
    from tagloc_cli.experiment import check_maps_and_params

    for name in ("corridor.yaml", "corridor_tags.yaml"):
        (tmp_path / name).write_text("placeholder\n")  # only their existence is checked here
    assert check_maps_and_params(tmp_path, {"alpha1": 0.1}) == {"alpha1": 0.1}
    with pytest.raises(ParamError, match=r"^--params: parameter 'alpha1' = nan; expected a finite"):
        check_maps_and_params(tmp_path, {"alpha1": float("nan")})
    with pytest.raises(ParamError, match=r"^--params: tag_gate_chi2: expected a positive number"):
        check_maps_and_params(tmp_path, {"tag_gate_chi2": -1.0})
