"""``tagloc tune``: the search space, the TPE search on the batch engines, its outputs."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from tagloc_cli.batch import EngineSpec, load_manifest
from tagloc_cli.batch.tune.objective import case_objective
from tagloc_cli.batch.tune.search import match_holdout, run_tune
from tagloc_cli.batch.tune.space import load_space
from tagloc_cli.cli.app import app
from tagloc_cli.errors import BatchError, OutputError
from test_batch_support import scripted_case, simulated_corridor, write_map, write_script

pytest.importorskip("optuna")


def _manifest(tmp_path: Path, logs: tuple[str, ...] = ("a", "b", "h")) -> Path:
    maps = write_map(tmp_path)
    for i, n in enumerate(logs):
        write_script(tmp_path / f"{n}.bag", offset=0.01 * i)
    m = tmp_path / "m.yaml"
    m.write_text("logs:\n" + "".join(f"  - log: {n}.bag\n    map: {maps.name}\n" for n in logs)
                 + "params:\n  nav2: {mode: amcl}\nseeds: [0, 1]\n")
    return m


def _space(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "space.yaml"
    p.write_text(text)
    return p


def test_space_is_checked_with_every_problem_listed(tmp_path: Path) -> None:
    dims = load_space(_space(tmp_path, "alpha1: {low: 0.01, high: 1.0, log: true}\n"
                             "laser_model_type: {choices: [likelihood_field, beam]}\n"
                             "max_particles: {low: 500, high: 5000, int: true}\n"
                             "max_beams: {low: 30, high: 120, step: 10}\n"
                             "tag_update: {choices: [resample, weight]}\n"))
    by = {d.name: d for d in dims}
    assert by["alpha1"].kind == "float" and by["alpha1"].log
    assert by["max_particles"].kind == "int" and by["max_beams"].kind == "int"  # int from the type
    assert by["laser_model_type"].choices == ("likelihood_field", "beam")
    with pytest.raises(BatchError) as info:
        load_space(_space(tmp_path, "alpah1: {low: 0.1, high: 0.5}\n"
                          "tag_updat: {choices: [weight]}\n"
                          "z_hit: {low: 0.9, high: 0.1}\n"
                          "sigma_hit: {low: 0, high: 1, log: true}\n"
                          "laser_model_type: {choices: [likelihood_field, laser]}\n"
                          "laser_model_typ: {low: 1, high: 2}\n"
                          "do_beamskip: {low: 0, high: 1}\n"
                          "alpha2: {lo: 0.1, high: 0.2}\n"
                          "max_particles: {low: 500.5, high: 900}\n"))
    msg = str(info.value)
    assert "\n" not in msg and "9 problems" in msg
    for part in ("unknown parameter 'alpah1'; did you mean 'alpha1'?",
                 "unknown parameter 'tag_updat'; did you mean 'tag_update'?",
                 "z_hit: low 0.9 must be below high 0.1",
                 "sigma_hit: log: true needs low > 0",
                 "laser_model_type", "'laser'",
                 "did you mean 'laser_model_type'",
                 "do_beamskip: a bool parameter takes {choices: [...]}",
                 "alpha2: unknown key 'lo'; did you mean 'low'?",
                 "max_particles: an integer range needs integer low and high"):
        assert part in msg, part


def test_objectives() -> None:
    m = {"pos_mean": 0.2, "pos_rmse": 0.3, "yaw_mean": 0.1}
    assert case_objective(m, "mean", 5.0) == 0.2
    assert case_objective(m, "rmse", 5.0) == 0.3
    assert case_objective(m, "weighted", 2.0) == pytest.approx(0.4)
    assert case_objective({"pos_mean": None}, "mean", 1.0) is None


def test_holdout_matching(tmp_path: Path) -> None:
    man = load_manifest(_manifest(tmp_path))
    base = man.path.parent
    assert [e.label for e in match_holdout(man.logs, ["h"], base)] == ["h"]
    assert [e.label for e in match_holdout(man.logs, ["h.bag", str(tmp_path / "a.bag")], base)] == ["h", "a"]
    assert [e.label for e in match_holdout(man.logs, ["[ab].bag"], base)] == ["a", "b"]
    with pytest.raises(BatchError, match="--holdout 'zz' matches no log of the manifest"):
        match_holdout(man.logs, ["zz"], base)


def test_tune_finds_the_minimum_and_writes_its_outputs(tmp_path: Path) -> None:
    man = load_manifest(_manifest(tmp_path))
    dims = load_space(_space(tmp_path, "alpha1: {low: 0.0, high: 1.0}\n"
                             "laser_model_type: {choices: [likelihood_field, beam]}\n"))
    out = tmp_path / "tune"
    res = run_tune(man, dims, out, trials=16, holdout=["h"], engine=EngineSpec(jobs=2), seed=3,
                   prune=False, case_fn=scripted_case)
    # scripted metrics: pos_mean = 0.1 + (alpha1 - 0.3)^2 + 0.001 seed + 0.01 * log index
    assert res.baseline.value == pytest.approx(0.1 + 0.01 + 0.0005 + 0.005)
    assert res.best.evaluation.value is not None and res.baseline.value is not None
    assert res.best.evaluation.value < res.baseline.value
    assert abs(res.best.params["alpha1"] - 0.3) < 0.1
    assert len(res.trials) == 16 and all(t.state == "complete" for t in res.trials)
    assert res.best.evaluation.n_cases == 4  # 2 tuning logs x 2 seeds
    assert res.holdout_best is not None and res.holdout_baseline is not None
    assert res.holdout_best.value is not None and res.holdout_baseline.value is not None
    assert res.holdout_best.value < res.holdout_baseline.value
    assert res.holdout_best.n_cases == 2
    # outputs
    assert sorted(p.name for p in out.iterdir()) == ["best_params.yaml", "importance.png",
                                                     "objective.png", "summary.json", "trials.csv"]
    for png in ("objective.png", "importance.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from tagloc_cli.batch.manifest import resolve_params
    from tagloc_cli.params import load_params_file

    doc = (out / "best_params.yaml").read_text()
    assert "amcl:\n  ros__parameters:\n" in doc
    loaded = load_params_file(out / "best_params.yaml")
    fp, _ = resolve_params(loaded, "amcl", "best")
    assert fp["alpha1"] == res.best.params["alpha1"]
    assert fp == res.best_filter_params
    with open(out / "trials.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["number"]) for r in rows] == list(range(16))
    assert {"alpha1", "laser_model_type", "value", "state"} <= set(rows[0])
    assert float(rows[res.best.number]["value"]) == res.best.evaluation.value
    summary = json.loads((out / "summary.json").read_text())
    assert summary["holdout_logs"] == ["h"] and summary["tuning_logs"] == ["a", "b"]
    assert set(summary["importance"]) == {"alpha1", "laser_model_type"}
    assert summary["importance"]["alpha1"] > summary["importance"]["laser_model_type"]

    # the same seed: the same trials, whatever the number of workers
    again = run_tune(man, dims, tmp_path / "again", trials=16, holdout=["h"],
                     engine=EngineSpec(jobs=1), seed=3, parallel_trials=res.parallel_trials,
                     prune=False, case_fn=scripted_case)
    assert [t.params for t in again.trials] == [t.params for t in res.trials]
    assert [t.evaluation.value for t in again.trials] == [t.evaluation.value for t in res.trials]


def test_invalid_trials_fail_and_the_search_goes_on(tmp_path: Path) -> None:
    man = load_manifest(_manifest(tmp_path, ("a",)))
    dims = load_space(_space(tmp_path, "min_particles: {low: 100, high: 3000}\n"
                             "alpha1: {low: 0.0, high: 1.0}\n"))
    res = run_tune(man, dims, tmp_path / "t", trials=8, engine=EngineSpec(jobs=2), seed=0,
                   parallel_trials=4, case_fn=scripted_case)
    failed = [t for t in res.trials if t.state == "failed"]
    ok = [t for t in res.trials if t.state == "complete"]
    assert failed and ok  # max_particles is 2000: min_particles above it is refused
    assert all(t.params["min_particles"] > 2000 for t in failed)
    assert all("min_particles" in t.evaluation.error for t in failed)
    assert res.best.params["min_particles"] <= 2000


def test_tune_refuses_bad_options(tmp_path: Path) -> None:
    man = load_manifest(_manifest(tmp_path))
    dims = load_space(_space(tmp_path, "alpha1: {low: 0.0, high: 1.0}\n"))
    with pytest.raises(BatchError, match="every log of the manifest is held out"):
        run_tune(man, dims, tmp_path / "x", holdout=["*.bag"], case_fn=scripted_case)
    with pytest.raises(BatchError, match="--objective 'median'"):
        run_tune(man, dims, tmp_path / "x", objective="median", case_fn=scripted_case)
    with pytest.raises(BatchError, match="--set 'nope'"):
        run_tune(man, dims, tmp_path / "x", set_name="nope", case_fn=scripted_case)


def test_tune_cli_on_a_real_replay(tmp_path: Path) -> None:
    simulated_corridor(tmp_path, duration_s=4.0)
    m = tmp_path / "m.yaml"
    m.write_text("logs:\n  - log: corridor.bag\n    map: maps/corridor.yaml\n"
                 "params:\n  nav2: {mode: amcl, min_particles: 100, max_particles: 300}\n"
                 "  other: {mode: amcl}\nseeds: [0]\n")
    space = _space(tmp_path, "alpha1: {low: 0.01, high: 1.0, log: true}\n"
                   "z_hit: {low: 0.3, high: 0.9}\n")
    out = tmp_path / "tuned"
    r = CliRunner().invoke(app, ["tune", str(m), "--space", str(space), "--trials", "3",
                                 "--out", str(out), "--jobs", "2", "--seed", "1"])
    assert r.exit_code == 0, r.stderr
    # two sets and no --set: which one is tuned is said (E11)
    assert ("tagloc: warning: tuning from parameter set 'nav2', the first of the manifest's "
            "['nav2', 'other']; choose another with --set") in r.stderr
    assert "defaults" in r.stdout and str(out / "best_params.yaml") in r.stdout.replace("\n", "")
    with open(out / "trials.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 3 and all(r["state"] == "complete" for r in rows)
    assert all(0.0 < float(r["value"]) < 1.0 for r in rows)
    # the best file replays like any parameters file
    r = CliRunner().invoke(app, ["batch", str(_best_manifest(tmp_path, out)), "--out",
                                 str(tmp_path / "check"), "-q"])
    assert r.exit_code == 0, r.stderr
    with open(tmp_path / "check" / "results.csv", newline="") as fh:
        check = list(csv.DictReader(fh))
    summary = json.loads((out / "summary.json").read_text())
    assert float(check[0]["pos_mean"]) == pytest.approx(summary["best"]["value"], rel=1e-12)
    # the output folder is not overwritten without --force
    r = CliRunner().invoke(app, ["tune", str(m), "--space", str(space), "--trials", "3",
                                 "--out", str(out)])
    assert r.exit_code == 2 and "exists; pass --force" in r.stderr


def _best_manifest(tmp_path: Path, out: Path) -> Path:
    m = tmp_path / "best.yaml"
    m.write_text("logs:\n  - log: corridor.bag\n    map: maps/corridor.yaml\n"
                 f"params:\n  best: {{mode: amcl, params: {out / 'best_params.yaml'}}}\nseeds: [0]\n")
    return m


def test_tune_cli_bad_space_exit_2(tmp_path: Path) -> None:
    m = _manifest(tmp_path)
    space = _space(tmp_path, "max_particle: {low: 100, high: 200}\n")
    r = CliRunner().invoke(app, ["tune", str(m), "--space", str(space), "--trials", "2",
                                 "--out", str(tmp_path / "o")])
    assert r.exit_code == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "unknown parameter 'max_particle'; did you mean 'max_particles'?" in lines[0]
    assert not (tmp_path / "o").exists()


class _StopError(Exception):
    """Stands for Ctrl-C in the driver."""


def test_an_interrupted_search_resumes_to_the_same_trials(tmp_path: Path) -> None:
    man = load_manifest(_manifest(tmp_path, ("a", "b")))
    dims = load_space(_space(tmp_path, "alpha1: {low: 0.0, high: 1.0}\n"
                             "laser_model_type: {choices: [likelihood_field, beam]}\n"))
    opts = dict(trials=9, engine=EngineSpec(jobs=2), seed=5, parallel_trials=2, case_fn=scripted_case)
    whole = run_tune(man, dims, tmp_path / "whole", **opts)
    assert not (tmp_path / "whole.journal.jsonl").exists()  # removed once the folder is written

    def stop_after_four(p) -> None:
        if p.trials_done >= 4:
            raise _StopError

    out = tmp_path / "cut"
    with pytest.raises(_StopError):
        run_tune(man, dims, out, progress=stop_after_four, **opts)
    journal = tmp_path / "cut.journal.jsonl"
    assert journal.is_file() and not out.exists()
    lines = [json.loads(x) for x in journal.read_text().splitlines()]
    assert [x["kind"] for x in lines] == ["header", "baseline"] + ["trial"] * 4
    spent = max(x["elapsed_s"] for x in lines if x["kind"] == "trial")
    # starting over by accident is refused; a different search cannot resume this journal
    with pytest.raises(OutputError, match="--resume"):
        run_tune(man, dims, out, **opts)
    with pytest.raises(BatchError, match="seed was 5, now 6"):
        run_tune(man, dims, out, resume=True, **{**opts, "seed": 6})
    calls = tmp_path / "calls.txt"
    for name in ("a", "b"):
        script = json.loads((tmp_path / f"{name}.bag").read_text())
        (tmp_path / f"{name}.bag").write_text(json.dumps({**script, "calls": str(calls)}))
    res = run_tune(man, dims, out, resume=True, **opts)
    # the same 9 trials as the uninterrupted search (pruned the same), and only the 5 missing ones
    # were run
    assert [t.params for t in res.trials] == [t.params for t in whole.trials]
    assert [t.state for t in res.trials] == [t.state for t in whole.trials]
    assert any(t.state == "pruned" for t in whole.trials[4:])  # the pruner's state was restored
    assert [t.evaluation.value for t in res.trials] == [t.evaluation.value for t in whole.trials]
    assert res.baseline.value == whole.baseline.value
    # trial 0 is the defaults moved onto the space (beam_tempered is not a choice), journaled too
    assert res.trials[0].role == whole.trials[0].role == "defaults, moved onto the space"
    assert res.trials[0].params == {"alpha1": 0.2, "laser_model_type": "likelihood_field"}
    assert res.wall_s >= spent > 0  # the interrupted run's working time counts in the wall time
    ran = calls.read_text().split()
    assert len(ran) == sum(t.evaluation.n_cases for t in whole.trials[4:])
    assert not any(r.startswith("baseline") for r in ran)
    assert not journal.exists() and (out / "best_params.yaml").is_file()
    with pytest.raises(BatchError, match="nothing to resume"):
        run_tune(man, dims, tmp_path / "never", resume=True, **opts)


def test_tune_cli_resume_without_a_journal_is_exit_2(tmp_path: Path) -> None:
    m = _manifest(tmp_path, ("a",))
    space = _space(tmp_path, "alpha1: {low: 0.0, high: 1.0}\n")
    r = CliRunner().invoke(app, ["tune", str(m), "--space", str(space), "--trials", "2", "--resume",
                                 "--out", str(tmp_path / "o")])
    assert r.exit_code == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "nothing to resume" in lines[0] and "o.journal.jsonl" in lines[0]
