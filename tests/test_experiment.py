"""tagloc experiment on the shipped corridor logs (one seed): Table 1 shape and the fused gain."""

import json

from typer.testing import CliRunner

from tagloc_cli.cli.app import app
from tagloc_cli.experiment import run_experiment

runner = CliRunner()


def test_experiment_one_seed(tmp_path):
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    res = runner.invoke(app, ["experiment", "--seeds", "1", "--jobs", "2", "--out", str(tmp_path / "exp"),
                              "--sample-logs", str(root / "sample_logs"), "--maps", str(root / "maps"),
                              "--quiet"])
    assert res.exit_code == 0, res.output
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
