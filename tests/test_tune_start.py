"""``tagloc tune`` starts from the defaults: trial 0 is the base set (the baseline itself when it
lies in the space, else moved onto it); and the one low-match rule batch and tune share."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from tagloc_cli.batch import EngineSpec, load_manifest
from tagloc_cli.batch.tune.search import run_tune
from tagloc_cli.batch.tune.space import baseline_point
from test_batch_support import scripted_case
from test_tune_robust import _manifest, _space

pytest.importorskip("optuna")


def test_trial_0_is_the_baseline_run_once_and_never_pruned(tmp_path: Path) -> None:
    calls = tmp_path / "calls.txt"
    # the defaults (alpha1 0.2) diverge on log a's seed 1: pruning would stop any other trial there
    man = load_manifest(_manifest(tmp_path, {"a": {"calls": str(calls), "diverge_above": 0.1,
                                                   "diverge_seeds": [1]},
                                             "b": {"calls": str(calls)}}, seeds="[0, 1]"))
    dims = _space(tmp_path, "alpha1: {low: 0.0, high: 1.0}\nmax_beams: {low: 30, high: 120, step: 10}\n")
    out = tmp_path / "t"
    res = run_tune(man, dims, out, trials=4, engine=EngineSpec(jobs=2), seed=0, parallel_trials=2,
                   case_fn=scripted_case)
    t0 = res.trials[0]
    assert t0.params == {"alpha1": 0.2, "max_beams": 60} and t0.role == "defaults"
    assert res.baseline_trial == 0 and res.trial0_moved == []
    # diverged on a, yet it ran b too: the defaults' figures need every log
    assert t0.state == "complete" and t0.evaluation.n_diverged == 1 and t0.evaluation.n_cases == 4
    assert res.baseline.to_dict() == t0.evaluation.to_dict()
    ran = calls.read_text().split()
    assert not [c for c in ran if c.startswith("baseline")]  # nothing ran twice
    assert len(ran) == sum(t.evaluation.n_cases for t in res.trials)
    assert all(t.role == "" for t in res.trials[1:])
    with open(out / "trials.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert rows[0]["role"] == "defaults" and rows[1]["role"] == ""
    summary = json.loads((out / "summary.json").read_text())
    assert summary["baseline_trial"] == 0 and summary["trial0"] == {"alpha1": 0.2, "max_beams": 60}
    # the same seed: the same trials, trial 0 first; also when cut after the first round and resumed
    again = run_tune(man, dims, tmp_path / "again", trials=4, engine=EngineSpec(jobs=1), seed=0,
                     parallel_trials=2, case_fn=scripted_case)
    assert [t.params for t in again.trials] == [t.params for t in res.trials]
    assert [t.evaluation.value for t in again.trials] == [t.evaluation.value for t in res.trials]

    class StopError(Exception):
        pass

    def stop(p: object) -> None:
        if getattr(p, "trials_done", 0) >= 2:
            raise StopError

    cut = tmp_path / "cut"
    with pytest.raises(StopError):
        run_tune(man, dims, cut, trials=4, engine=EngineSpec(jobs=2), seed=0, parallel_trials=2,
                 case_fn=scripted_case, progress=stop)
    calls.write_text("")
    resumed = run_tune(man, dims, cut, trials=4, engine=EngineSpec(jobs=2), seed=0, parallel_trials=2,
                       case_fn=scripted_case, resume=True)
    assert [t.params for t in resumed.trials] == [t.params for t in res.trials]
    assert [t.state for t in resumed.trials] == [t.state for t in res.trials]
    assert resumed.trials[0].role == "defaults" and resumed.baseline_trial == 0
    assert resumed.baseline.per_case == res.baseline.per_case  # (its wall time is the first run's)
    assert not [c for c in calls.read_text().split() if c.startswith(("trial0000", "trial0001", "baseline"))]


def test_defaults_outside_the_space_are_moved_onto_it_and_run_on_their_own(tmp_path: Path) -> None:
    calls = tmp_path / "calls.txt"
    man = load_manifest(_manifest(tmp_path, {"a": {"calls": str(calls)}}, seeds="[0]"))
    text = ("alpha1: {low: 0.3, high: 1.0}\nmax_beams: {low: 30, high: 110, step: 20}\n"
            "laser_model_type: {choices: [beam, likelihood_field]}\nz_hit: {low: 0.1, high: 0.9}\n")
    dims = _space(tmp_path, text)
    base = man.sets["nav2"]
    point, moved = baseline_point(dims, base.filter_params, base.fusion_params)
    # clipped to the bound; 60 is a tie between 50 and 70 on the 30 + 20 i grid (round half to
    # even: i = 2); not a choice: the first choice; z_hit 0.5 is inside and stays
    assert point == {"alpha1": 0.3, "max_beams": 70, "laser_model_type": "beam", "z_hit": 0.5}
    assert moved == ["alpha1 0.2 -> 0.3", "max_beams 60 -> 70", "laser_model_type 'beam_tempered' -> 'beam'"]
    res = run_tune(man, dims, tmp_path / "t", trials=3, engine=EngineSpec(jobs=2), seed=0,
                   case_fn=scripted_case)
    assert res.trials[0].params == point and res.trials[0].role == "defaults, moved onto the space"
    assert res.baseline_trial is None
    assert any(w.startswith("trial 0 is the defaults moved onto the search space (alpha1 0.2 -> 0.3")
               for w in res.warnings)
    ran = calls.read_text().split()
    assert ran.count("baseline/a__s0") == 1 and len(ran) == 1 + sum(t.evaluation.n_cases for t in res.trials)
    # the baseline is the defaults themselves: alpha1 0.2, not trial 0's 0.3
    assert res.baseline.value == pytest.approx(0.1 + 0.01)
    assert res.trials[0].evaluation.value == pytest.approx(0.1)


def test_a_projection_stays_inside_a_stepped_range_and_skips_unset_values() -> None:
    from tagloc_cli.batch.tune.space import Dimension

    dims = [Dimension("max_beams", "int", 30, 95, step=20),  # grid 30, 50, 70, 90
            Dimension("sigma_hit", "float", 0.05, 0.1, log=True),
            Dimension("tag_only", "float", 0.0, 1.0)]
    point, moved = baseline_point(dims, {"max_beams": 200, "sigma_hit": 0.2}, {})
    assert point == {"max_beams": 90, "sigma_hit": 0.1}
    assert moved[-1] == "tag_only has no value in the base set (trial 0 samples it)"


def test_one_low_match_rule_for_batch_and_tune(monkeypatch: pytest.MonkeyPatch) -> None:
    import tagloc_cli.batch.cases as cases
    from tagloc_cli.batch.run import low_match_cases
    from tagloc_cli.batch.tune.objective import Evaluation

    assert cases.low_match(0.89) and not cases.low_match(0.9)
    assert not cases.low_match(None) and not cases.low_match("")
    rows = [{"case": "x", "status": "ok", "matched_fraction": "0.5"},
            {"case": "y", "status": "ok", "matched_fraction": "0.95"},
            {"case": "z", "status": "failed", "matched_fraction": "0.1"}]
    ev = Evaluation(0.1, 2, 0, 0.1, 0.1, 0.0, 0.0,
                    per_case=[{"log": "a", "seed": 0, "matched_fraction": 0.5},
                              {"log": "a", "seed": 1, "matched_fraction": 0.95}])
    assert low_match_cases(rows) == ["x (50 % matched)"] and ev.low_match_cases() == ["a seed 0 (50 % matched)"]
    # one constant drives both and the warning's text
    monkeypatch.setattr(cases, "MIN_MATCHED_FRACTION", 0.97)
    assert low_match_cases(rows) == ["x (50 % matched)", "y (95 % matched)"]
    assert len(ev.low_match_cases()) == 2
    assert "fewer than 97 % of their estimates" in cases.low_match_warning(["y (95 % matched)"])
