"""``tagloc batch`` end to end with the real replay and evaluation on a tiny simulated log."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
from typer.testing import CliRunner

from tagloc_cli.cli.app import app
from test_batch_support import simulated_corridor


@pytest.fixture(scope="module")
def corridor(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("corridor")
    simulated_corridor(folder, duration_s=5.0)
    (folder / "broken.bag").write_bytes(b"#ROSBAG V2.0\n" + b"\0" * 64)
    return folder


def _manifest(folder: Path, logs: list[str], name: str = "m.yaml") -> Path:
    entries = "".join(f"  - log: {log}\n    map: maps/corridor.yaml\n    tags: maps/corridor_tags.yaml\n"
                      for log in logs)
    m = folder / name
    m.write_text(f"logs:\n{entries}"
                 "defaults: {min_particles: 100, max_particles: 300}\n"
                 "params:\n  amcl: {mode: amcl}\n  noisy: {mode: amcl, alpha1: 0.8, alpha3: 0.8}\n"
                 "seeds: [0, 1]\n")
    return m


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_batch_replays_evaluates_and_resumes(corridor: Path, tmp_path: Path) -> None:
    m = _manifest(corridor, ["corridor.bag"])
    out = tmp_path / "res"
    r = CliRunner().invoke(app, ["batch", str(m), "--out", str(out), "--jobs", "2"])
    assert r.exit_code == 0, r.stderr
    assert "rank" in r.stdout and "noisy" in r.stdout
    # stderr is not a terminal here: one progress line per finished case, no live bar
    assert [ln.split(" cases")[0] for ln in r.stderr.splitlines() if ln.startswith("batch: ")] == [
        f"batch: {k}/4" for k in range(1, 5)]
    # the summary table in one unit (radians, as results.csv), each row whole on one line
    assert "yaw mean (rad)" in r.stdout and "(deg)" not in r.stdout
    for s in _rows(out / "summary.csv"):
        line = next(ln for ln in r.stdout.splitlines() if f" {s['params']} " in ln)
        yaw = f"{float(s['yaw_mean_mean']):.3f} ± {float(s['yaw_mean_std']):.3f}"
        pos = f"{float(s['pos_mean_mean']):.3f} ± {float(s['pos_mean_std']):.3f}"
        assert yaw in line and pos in line, (yaw, line)
    rows = _rows(out / "results.csv")
    assert [row["case"] for row in rows] == ["corridor__amcl__s0", "corridor__amcl__s1",
                                              "corridor__noisy__s0", "corridor__noisy__s1"]
    assert all(row["status"] == "ok" for row in rows)
    for row in rows:
        assert 0.0 < float(row["pos_mean"]) < 0.5
        assert float(row["pos_mean"]) <= float(row["pos_rmse"]) <= float(row["pos_max"])
        assert int(row["n_updates"]) > 3 and float(row["wall_s"]) > 0
    # two seeds give two different runs
    assert rows[0]["pos_mean"] != rows[1]["pos_mean"]
    # the case folder is a run folder that `tagloc evaluate` reads, with the same numbers
    from tagloc_cli.evaluation import evaluate_runs

    ev = evaluate_runs([out / "corridor__amcl__s1" / "run"])
    assert ev.runs[0].metrics.position_m.mean == pytest.approx(float(rows[1]["pos_mean"]), rel=1e-12)
    import json

    run = json.loads((out / "corridor__amcl__s1" / "run" / "run.json").read_text())
    assert run["seed"] == 1 and run["params"]["max_particles"] == 300
    assert run["initial_pose"]["source"] == "manifest initial_pose"
    assert run["initial_pose"]["kind"] == "gt" and run["initial_pose"]["pose"] != [0.0, 0.0, 0.0]

    # the same batch with one worker gives the same trajectories, bit for bit
    out1 = tmp_path / "res1"
    r = CliRunner().invoke(app, ["batch", str(m), "--out", str(out1), "--jobs", "1", "-q"])
    assert r.exit_code == 0, r.stderr
    for row in rows:
        a = (out / row["case"] / "run" / "trajectory.csv").read_bytes()
        b = (out1 / row["case"] / "run" / "trajectory.csv").read_bytes()
        assert a == b
    assert [x["pos_mean"] for x in _rows(out1 / "results.csv")] == [x["pos_mean"] for x in rows]

    # again: nothing to run
    r = CliRunner().invoke(app, ["batch", str(m), "--out", str(out), "--jobs", "2"])
    assert r.exit_code == 0 and "0 run, 4 already done" in r.stdout


def test_failed_cases_exit_1_and_are_listed(corridor: Path, tmp_path: Path) -> None:
    m = _manifest(corridor, ["corridor.bag", "broken.bag"], "m2.yaml")
    out = tmp_path / "res"
    r = CliRunner().invoke(app, ["batch", str(m), "--out", str(out), "--jobs", "2", "-q"])
    assert r.exit_code == 1
    rows = {row["case"]: row for row in _rows(out / "results.csv")}
    assert len(rows) == 8
    assert all(rows[f"corridor__{s}__s{k}"]["status"] == "ok" for s in ("amcl", "noisy") for k in (0, 1))
    broken = [row for c, row in rows.items() if c.startswith("broken")]
    assert all(row["status"] == "failed" and "broken.bag" in row["error"] for row in broken)
    err_lines = r.stderr.strip().splitlines()
    for c in ("broken__amcl__s0", "broken__noisy__s1"):
        assert any(line.startswith(f"tagloc: error: case {c} failed: ") for line in err_lines)
    assert "4 of 8 cases failed" in err_lines[-1]
