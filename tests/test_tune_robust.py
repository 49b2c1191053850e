"""``tagloc tune`` results that hold on unseen logs: seeds per trial and a robust aggregate,
pruning, held-out manifests, leave-one-log-out, references, honest matching, progress lines."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from tagloc_cli.batch import EngineSpec, load_manifest
from tagloc_cli.batch.tune.generalize import (
    cross_validate,
    load_reference_errors,
    select,
    worst_ratio,
)
from tagloc_cli.batch.tune.objective import Evaluation, Scoring, log_aggregate
from tagloc_cli.batch.tune.results import TrialRecord
from tagloc_cli.batch.tune.search import run_tune, tune_seeds
from tagloc_cli.batch.tune.space import load_space, space_warnings
from tagloc_cli.cli.app import app
from tagloc_cli.errors import BatchError
from test_batch_support import scripted_case, write_map, write_script

pytest.importorskip("optuna")


def _manifest(tmp_path: Path, logs: dict[str, dict[str, Any]], name: str = "m.yaml",
              seeds: str | None = None, extra: dict[str, str] | None = None) -> Path:
    maps = write_map(tmp_path)
    text = "logs:\n"
    for i, (n, script) in enumerate(logs.items()):
        write_script(tmp_path / f"{n}.bag", offset=0.01 * i, **script)
        text += f"  - log: {n}.bag\n    map: {maps.name}\n"
        for k, v in (extra or {}).items():
            if k.startswith(f"{n}."):
                text += f"    {k.split('.', 1)[1]}: {v}\n"
    text += "params:\n  nav2: {mode: amcl}\n" + (f"seeds: {seeds}\n" if seeds else "")
    m = tmp_path / name
    m.write_text(text)
    return m


def _space(tmp_path: Path, text: str = "alpha1: {low: 0.0, high: 1.0}\n") -> list[Any]:
    p = tmp_path / "space.yaml"
    p.write_text(text)
    return load_space(p)


def _ev(per_log: dict[str, float]) -> Evaluation:
    v = sum(per_log.values()) / len(per_log)
    return Evaluation(v, 1, 0, v, v, 0.0, 0.0, per_log=per_log)


def test_a_log_aggregate_penalises_divergence_and_the_median_forgives_a_minority() -> None:
    mean = Scoring(aggregate="mean", diverged_m=1.0)
    assert log_aggregate([0.1, 0.2, 0.3], mean) == pytest.approx(0.2)
    # a 12 m run costs 2 x diverged_m, not 12 m: (0.1 + 0.1 + 2.0) / 3
    assert log_aggregate([0.1, 0.1, 12.0], mean) == pytest.approx(2.2 / 3)
    assert log_aggregate([0.1, 0.1, 12.0], Scoring(aggregate="mean", diverged_m=None)) == pytest.approx(12.2 / 3)
    assert log_aggregate([0.1, 0.3, 12.0], Scoring(aggregate="median")) == pytest.approx(0.3)
    # one divergence in three seeds loses to a worse but steady set under the mean
    assert log_aggregate([0.05, 0.05, 3.0], mean) > log_aggregate([0.3, 0.3, 0.3], mean)
    for bad, match in ((Scoring(aggregate="mode"), "--aggregate 'mode'"),
                       (Scoring(diverged_m=-1.0), "--diverged-m -1.0")):
        with pytest.raises(BatchError, match=match):
            bad.check()


def test_each_trial_runs_every_seed_and_trials_csv_has_them(tmp_path: Path) -> None:
    man = load_manifest(_manifest(tmp_path, {"a": {}, "b": {}}))  # no seeds: in the manifest
    assert tune_seeds(man, None) == [0, 1, 2] and tune_seeds(man, 2) == [0, 1]
    with pytest.raises(BatchError, match="--seeds 0: expected an integer >= 1"):
        run_tune(man, _space(tmp_path), tmp_path / "x", seeds=0, case_fn=scripted_case)
    out = tmp_path / "t"
    res = run_tune(man, _space(tmp_path), out, trials=4, engine=EngineSpec(jobs=2), seed=1,
                   prune=False, case_fn=scripted_case)
    assert res.seeds == [0, 1, 2] and res.baseline.n_cases == 6
    # pos = 0.1 + (alpha1 - 0.3)^2 + 0.001 seed + 0.01 log index: per log the mean of its seeds
    assert res.baseline.per_log["a"] == pytest.approx(0.1 + 0.01 + 0.001)
    assert res.baseline.per_log["b"] == pytest.approx(0.1 + 0.01 + 0.001 + 0.01)
    with open(out / "trials.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    a1 = float(rows[2]["alpha1"])
    for lab, off in (("a", 0.0), ("b", 0.01)):
        for s in range(3):
            assert float(rows[2][f"{lab}@s{s}"]) == pytest.approx(0.1 + (a1 - 0.3) ** 2 + 0.001 * s + off)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scoring"] == {"objective": "mean", "yaw_weight": 1.0, "aggregate": "mean",
                                  "diverged_m": 1.0, "diverged_cost_m": 2.0}
    assert summary["seeds"] == [0, 1, 2] and summary["trials_per_min"] > 0


def test_a_trial_diverging_on_its_first_log_runs_no_other(tmp_path: Path) -> None:
    calls = tmp_path / "calls.txt"
    man = load_manifest(_manifest(tmp_path, {"a": {"diverge_above": 0.6, "diverge_seeds": [1],
                                                   "calls": str(calls)},
                                             "b": {"calls": str(calls)}}, seeds="[0, 1, 2]"))
    res = run_tune(man, _space(tmp_path), tmp_path / "t", trials=10, engine=EngineSpec(jobs=2),
                   seed=0, parallel_trials=2, case_fn=scripted_case)
    ran = calls.read_text().split()
    diverging = [t for t in res.trials if t.params["alpha1"] > 0.6]
    assert diverging  # the sampler drew some
    for t in diverging:
        assert t.state == "pruned" and t.pruned_after == "a" and t.prune_reason == "diverged"
        assert t.evaluation.n_diverged == 1 and t.evaluation.n_cases == 3
        assert not [c for c in ran if c.startswith(f"trial{t.number:04d}/b")]
    assert res.best.params["alpha1"] <= 0.6 and res.best.state == "complete"
    # objective.png: a log axis, the pruned trials drawn where they stopped
    import matplotlib.pyplot as plt

    from tagloc_cli.batch.tune.outputs import objective_figure

    fig = objective_figure(res)
    ax = fig.axes[0]
    assert ax.get_yscale() == "log"
    by_label = {ln.get_label(): ln for ln in ax.get_lines()}
    assert sorted(by_label["pruned (value so far)"].get_xdata()) == [t.number for t in diverging]
    plt.close(fig)
    # without pruning the diverging trials complete, each paying 2 m for its lost seed
    res2 = run_tune(man, _space(tmp_path), tmp_path / "t2", trials=10, engine=EngineSpec(jobs=2),
                    seed=0, parallel_trials=2, prune=False, case_fn=scripted_case)
    for t in res2.trials:
        if t.params["alpha1"] > 0.6:
            a = t.evaluation.per_log["a"]
            expect = (0.1 + (t.params["alpha1"] - 0.3) ** 2 + 2.0 + 0.1 + (t.params["alpha1"] - 0.3) ** 2
                      + 0.002) / 3
            assert t.state == "complete" and a == pytest.approx(expect)


def test_selection_by_cross_validation_prefers_the_trial_good_on_every_log() -> None:
    base = _ev({"a": 1.0, "b": 1.0, "c": 1.0})
    spiky = TrialRecord(0, "complete", {}, _ev({"a": 0.3, "b": 0.3, "c": 1.2}))  # mean 0.6
    steady = TrialRecord(1, "complete", {}, _ev({"a": 0.7, "b": 0.7, "c": 0.7}))  # mean 0.7
    pruned = TrialRecord(2, "pruned", {}, _ev({"a": 0.1}))
    recs = [spiky, steady, pruned]
    assert worst_ratio(spiky.evaluation, base, ["a", "b", "c"]) == pytest.approx(1.2)
    assert select(recs, base, ["a", "b", "c"], by_cv=False) is spiky
    assert select(recs, base, ["a", "b", "c"], by_cv=True) is steady
    cv = cross_validate(recs, base, ["a", "b", "c"])
    assert cv is not None
    # leaving c out, spiky looks best on a and b (0.3) and scores 1.2 on c; the other folds see
    # c and pick steady (0.7 on the left-out log)
    assert [f["trial"] for f in cv["folds"]] == [1, 1, 0]
    assert cv["value"] == pytest.approx((0.7 + 0.7 + 1.2) / 3)
    assert cross_validate(recs, base, ["a"]) is None


def test_a_holdout_manifest_is_replayed_and_may_not_share_a_log(tmp_path: Path) -> None:
    tune_dir, held_dir = tmp_path / "tune", tmp_path / "held"
    tune_dir.mkdir()
    held_dir.mkdir()
    man = load_manifest(_manifest(tune_dir, {"a": {}, "b": {}}, seeds="[0]"))
    held = load_manifest(_manifest(held_dir, {"h": {}}, seeds="[0]"))
    out = tmp_path / "t"
    res = run_tune(man, _space(tmp_path), out, trials=6, engine=EngineSpec(jobs=2), seed=2, cv=True,
                   holdout_manifest=held, case_fn=scripted_case)
    assert res.holdout_logs == ["h"] and res.tuning_logs == ["a", "b"]
    assert res.holdout_best is not None and res.holdout_baseline is not None
    assert res.holdout_best.per_log["h"] == pytest.approx(0.1 + (res.best.params["alpha1"] - 0.3) ** 2)
    assert res.selected_by == "cv" and res.cv is not None and len(res.cv["folds"]) == 2
    summary = json.loads((out / "summary.json").read_text())
    rows = {r["row"]: r for r in summary["table"]}
    assert rows["defaults"]["held_out"] == pytest.approx(0.1 + 0.01)
    assert rows[f"best (trial {res.best.number})"]["cv"] == pytest.approx(res.cv["value"])
    shared = _manifest(held_dir, {"h": {}}, name="shared.yaml")
    shared.write_text(shared.read_text().replace("  - log: h.bag", f"  - log: {tune_dir / 'b.bag'}\n"
                                                 "    map: room.yaml\n  - log: h.bag"))
    with pytest.raises(BatchError, match=r"log '.*b\.bag' is also in the tuning manifest .* \(as 'b'\)"):
        run_tune(man, _space(tmp_path), tmp_path / "x", holdout_manifest=load_manifest(shared),
                 case_fn=scripted_case)


def test_reference_errors_from_a_csv_or_the_manifest(tmp_path: Path) -> None:
    m = _manifest(tmp_path, {"a": {}, "b": {}}, seeds="[0]",
                  extra={"a.reference_error_m": "0.2", "b.reference_error_m": "0.4"})
    man = load_manifest(m)
    res = run_tune(man, _space(tmp_path), tmp_path / "t", trials=3, engine=EngineSpec(jobs=2),
                   case_fn=scripted_case)
    assert res.reference == {"a": 0.2, "b": 0.4}
    summary = json.loads((tmp_path / "t" / "summary.json").read_text())
    ref_row = next(r for r in summary["table"] if r["row"] == "reference")
    assert ref_row["training"] == pytest.approx(0.3)
    per = {r["log"]: r for r in summary["per_log"]}
    assert per["a"]["best_vs_reference"] == pytest.approx(per["a"]["best"] / 0.2)
    # a CSV's value wins over the manifest's; a log in neither is refused, named
    res = run_tune(man, _space(tmp_path), tmp_path / "t2", trials=1, engine=EngineSpec(jobs=2),
                   reference={"a": 0.25}, case_fn=scripted_case)
    assert res.reference == {"a": 0.25, "b": 0.4}
    csv_path = tmp_path / "ref.csv"
    csv_path.write_text("log,error_m\na,0.25\n")
    assert load_reference_errors(csv_path) == {"a": 0.25}
    bare = load_manifest(_manifest(tmp_path, {"a": {}, "b": {}}, name="bare.yaml", seeds="[0]"))
    with pytest.raises(BatchError, match="--reference-errors: no reference error for log 'b'"):
        run_tune(bare, _space(tmp_path), tmp_path / "x", reference=load_reference_errors(csv_path),
                 case_fn=scripted_case)
    csv_path.write_text("log,err\na,0.25\n")
    with pytest.raises(BatchError, match="expected a CSV with the columns log, error_m"):
        load_reference_errors(csv_path)
    csv_path.write_text("log,error_m\na,fast\n")
    with pytest.raises(BatchError, match="line 2: error_m 'fast'"):
        load_reference_errors(csv_path)
    m.write_text(m.read_text().replace("    reference_error_m: 0.4\n", ""))
    with pytest.raises(BatchError, match="manifest reference_error_m: no reference error for log 'b'"):
        run_tune(load_manifest(m), _space(tmp_path), tmp_path / "x", case_fn=scripted_case)


def test_a_space_that_excludes_the_defaults_is_flagged(tmp_path: Path) -> None:
    man = load_manifest(_manifest(tmp_path, {"a": {}}))
    base = man.sets["nav2"]
    dims = _space(tmp_path, "alpha1: {low: 0.3, high: 1.0}\nmax_beams: {low: 30, high: 120, step: 20}\n"
                  "z_hit: {low: 0.1, high: 0.9}\nlaser_model_type: {choices: [beam, likelihood_field]}\n")
    w = space_warnings(dims, base.filter_params, base.fusion_params)
    # alpha1 0.2 below 0.3; [30, 120] is 4.5 steps of 20; max_beams 60 off the 30 + 20 i grid;
    # beam_tempered not a choice
    assert len(w) == 4
    assert "alpha1 is 0.2 in the base set, the space has [0.3, 1] (float)" in w[0]
    assert w[1] == "max_beams: [30, 120] is not a whole number of steps of 20; the search's highest value is 110"
    assert "max_beams is 60" in w[2] and "step 20" in w[2]
    assert "laser_model_type is 'beam_tempered'" in w[3]
    whole = _space(tmp_path, "max_beams: {low: 30, high: 110, step: 20}\n"
                   "sigma_hit: {low: 0.1, high: 0.3, step: 0.05}\n")
    assert space_warnings(whole, {}, {}) == []


def test_cli_lines_per_trial_low_match_warning_and_the_exact_space(tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    import tagloc_cli.batch.tune.search as search

    # the CLI's worker is the real replay; the scripted one keeps this test fast
    monkeypatch.setattr(search.run_tune, "__kwdefaults__",
                        {**search.run_tune.__kwdefaults__, "case_fn": scripted_case})
    m = _manifest(tmp_path, {"a": {"matched": 0.4}, "b": {}}, seeds="[0]")
    sp = tmp_path / "space.yaml"
    sp.write_text("alpha1: {low: 0.25, high: 1.0}\nmax_beams: {low: 30, high: 120, step: 30}\n"
                  "sigma_hit: {low: 0.05, high: 0.4, log: true}\n")
    out = tmp_path / "o"
    r = CliRunner().invoke(app, ["tune", str(m), "--space", str(sp), "--trials", "3", "--out", str(out),
                                 "--jobs", "2"])
    assert r.exit_code == 0, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("tune: trial")]
    # D18: the number trials.csv and the table give each trial (0: the defaults), and the count
    assert [" ".join(ln.split()[2:6]) for ln in lines] == ["0 (1 of 3)", "1 (2 of 3)", "2 (3 of 3)"]
    assert "(the defaults" in lines[0]
    with (out / "trials.csv").open() as f:
        numbers = [row["number"] for row in csv.DictReader(f)]
    assert numbers == ["0", "1", "2"]
    assert all("best" in ln and "defaults" in ln for ln in lines)
    assert "the baseline is outside the search space: alpha1 is 0.2" in r.stderr
    assert ("defaults: 1 case(s) matched fewer than 90 % of their estimates to the ground truth, so their "
            "figures describe only those: a seed 0 (40 % matched)") in r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["space"] == [
        {"name": "alpha1", "kind": "float", "low": 0.25, "high": 1.0, "log": False, "step": None},
        {"name": "max_beams", "kind": "int", "low": 30, "high": 120, "log": False, "step": 30},
        {"name": "sigma_hit", "kind": "float", "low": 0.05, "high": 0.4, "log": True, "step": None}]
    assert any("40 % matched" in w for w in summary["warnings"])
    assert "training" in r.stdout and "held out" in r.stdout
    ref = tmp_path / "ref.csv"
    ref.write_text("log,error_m\na,0.2\n")
    shared = tmp_path / "held.yaml"
    shared.write_text("logs:\n  - log: b.bag\n    map: room.yaml\nparams:\n  x: {mode: amcl}\n")
    for extra, msg in ((["--seeds", "0"], "--seeds 0: expected an integer >= 1"),
                       (["--reference-errors", str(ref)], "--reference-errors: no reference error for log 'b'"),
                       (["--holdout-manifest", str(shared)], "is also in the tuning manifest")):
        r = CliRunner().invoke(app, ["tune", str(m), "--space", str(sp), "--out", str(tmp_path / "z"),
                                     *extra])
        assert r.exit_code == 2 and msg in r.stderr, r.stderr
        assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) <= 2  # + a space warning
