"""The search itself: :func:`run_tune` asks Optuna's TPE sampler for trials in rounds, runs each
trial's cases (and the baseline's, and the held-out logs') on the batch engine, tells the sampler
their values and writes the folder; :func:`match_holdout` picks the held-out logs."""

from __future__ import annotations

import fnmatch
import math
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tagloc_cli import __version__
from tagloc_cli.batch.cases import CaseSpec, DigestCache, make_case, run_case
from tagloc_cli.batch.engines.base import Engine, Outcome, Task
from tagloc_cli.batch.engines.spec import EngineSpec
from tagloc_cli.batch.manifest import LogEntry, Manifest, ParamSet, resolve_params
from tagloc_cli.batch.tune.journal import JOURNAL_VERSION, Journal, journal_path, read_journal, replay_round
from tagloc_cli.batch.tune.objective import OBJECTIVES, Evaluation, aggregate_cases
from tagloc_cli.batch.tune.outputs import write_tune
from tagloc_cli.batch.tune.results import TrialRecord, TuneProgress, TuneResult
from tagloc_cli.batch.tune.space import Dimension
from tagloc_cli.errors import BatchError, TaglocError
from tagloc_cli.io_utils import check_writable, make_parents


def match_holdout(entries: list[LogEntry], patterns: list[str], base: Path) -> list[LogEntry]:
    """The manifest logs named by ``--holdout`` (path, file name, label or glob)."""
    chosen: list[LogEntry] = []
    for pat in patterns:
        hits = []
        cand = {str(Path(pat).resolve()), str((base / pat).resolve())}
        for e in entries:
            names = (e.label, e.log.name, str(e.log), e.given)
            if str(e.log) in cand or pat in names or any(fnmatch.fnmatch(n, pat) for n in names):
                hits.append(e)
        if not hits:
            raise BatchError(f"--holdout {pat!r} matches no log of the manifest; logs: "
                             f"{[e.label for e in entries]}")
        chosen.extend(h for h in hits if h not in chosen)
    return chosen


def run_tune(
    manifest: Manifest,
    space: list[Dimension],
    out_dir: Path,
    *,
    trials: int = 40,
    objective: str = "mean",
    yaw_weight: float = 1.0,
    holdout: list[str] | None = None,
    engine: EngineSpec | None = None,
    seed: int = 0,
    set_name: str | None = None,
    parallel_trials: int | None = None,
    progress: Callable[[TuneProgress], None] | None = None,
    case_fn: Callable[[CaseSpec], dict[str, Any]] = run_case,
    force: bool = False,
    resume: bool = False,
) -> TuneResult:
    """Search ``space`` over the manifest's logs and seeds; write the results into ``out_dir``.

    ``out_dir`` is written at the end, all at once; it must not exist unless ``force``. While the
    search runs, every finished round of trials (and the baseline) is appended to
    :func:`journal_path`. ``resume`` continues an interrupted search from it: its trials are
    asked again from a fresh sampler with the same seed (which proposes the same parameters,
    checked) and told their journaled values instead of being run, so a resumed search ends
    with the same trials as an uninterrupted one.
    """
    from tagloc_cli.errors import OutputError

    if Path(out_dir).exists() and not force:
        raise OutputError(f"tune folder {str(out_dir)!r} exists; pass --force to overwrite it")
    jpath = journal_path(out_dir)
    if jpath.exists() and not resume and not force:
        raise OutputError(f"{str(jpath)!r} holds an interrupted search: pass --resume to continue it, or "
                          "--force to start over")
    check_writable(Path(out_dir))
    try:
        import optuna
    except ImportError:
        raise BatchError("tagloc tune needs Optuna: pip install 'tagloc[tune]'") from None
    if objective not in OBJECTIVES:
        raise BatchError(f"--objective {objective!r}: expected one of {list(OBJECTIVES)}")
    if trials < 1:
        raise BatchError(f"--trials {trials}: expected an integer >= 1")
    if not math.isfinite(yaw_weight) or yaw_weight < 0:
        raise BatchError(f"--yaw-weight {yaw_weight!r}: expected a number >= 0")
    if parallel_trials is not None and parallel_trials < 1:
        raise BatchError(f"--parallel-trials {parallel_trials}: expected an integer >= 1")
    if not space:
        raise BatchError("the search space is empty")
    if set_name is None:
        set_name = next(iter(manifest.sets))
    if set_name not in manifest.sets:
        raise BatchError(f"--set {set_name!r} is not a parameter set of the manifest; sets: "
                         f"{list(manifest.sets)}")
    base: ParamSet = manifest.sets[set_name]
    held = match_holdout(manifest.logs, holdout or [], manifest.path.parent)
    tune_logs = [e for e in manifest.logs if e not in held]
    if not tune_logs:
        raise BatchError("every log of the manifest is held out; nothing is left to tune on")
    engine = engine or EngineSpec()
    engine.check()
    out_dir = Path(out_dir)
    digests = DigestCache(None)
    t0 = time.perf_counter()
    dims = {d.name: d.distribution() for d in space}
    seeds = manifest.seeds

    def cases_for(prefix: str, entries: list[LogEntry], fp: dict[str, Any],
                  tp: dict[str, Any]) -> list[CaseSpec]:
        return [make_case(e, base, s, manifest.evaluate, digests, filter_params=fp,
                          fusion_params=tp, name=f"{prefix}/{e.label}__s{s}", keep_run=False)
                for e in entries for s in seeds]

    records: list[TrialRecord] = []
    state: dict[str, Any] = {"cases_done": 0, "running": 0, "stage": "baseline+trials"}
    best_value: list[float | None] = [None]
    baseline_value: list[float | None] = [None]

    def report() -> None:
        if progress is not None:
            progress(TuneProgress(state["stage"], trials, len(records),
                                  sum(r.state != "complete" for r in records), best_value[0],
                                  baseline_value[0], state["cases_done"], state["running"],
                                  time.perf_counter() - t0))

    def run_round(eng: Engine, cases: list[CaseSpec]) -> dict[str, Outcome]:
        out: dict[str, Outcome] = {}
        for c in cases:
            eng.submit(Task(c.name, case_fn, c))
        while eng.busy:
            for o in eng.poll(timeout_s=0.5):
                out[o.key] = o
                state["cases_done"] += 1
                report()
        return out

    header = {"kind": "header", "version": JOURNAL_VERSION, "tagloc_version": __version__,
              "manifest": str(manifest.path.resolve()), "objective": objective, "yaw_weight": yaw_weight,
              "seed": seed, "set": set_name, "space": [d.describe() for d in space],
              "tuning_logs": [e.label for e in tune_logs], "holdout_logs": [e.label for e in held],
              "seeds": list(seeds)}
    journaled: tuple[Evaluation | None, list[list[dict[str, Any]]], int] | None = None
    if resume:
        journaled = read_journal(jpath, header)

    prev_verbosity = optuna.logging.get_verbosity()
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            sampler = optuna.samplers.TPESampler(seed=seed)
            study = optuna.create_study(direction="minimize", sampler=sampler)
        with engine.build() as eng:
            startup_s = eng.startup_s

            def on_event(ev: Any) -> None:
                state["running"] += 1 if ev.what == "start" else -1

            eng.on_event = on_event
            per_trial = len(tune_logs) * len(seeds)
            k = parallel_trials or max(1, math.ceil(eng.slots / per_trial))
            base_cases = cases_for("baseline", tune_logs, base.filter_params, base.fusion_params)
            first = True
            n_round = 0
            if journaled is not None:
                baseline_j, rounds_j, k = journaled
                if rounds_j and len(rounds_j[-1]) < k and sum(map(len, rounds_j)) < trials:
                    rounds_j = rounds_j[:-1]  # a round cut short while being written: run it again
                if baseline_j is not None:
                    baseline = baseline_j
                    baseline_value[0] = baseline.value
                    first = False
                    state["stage"] = "trials"
                for entries in rounds_j:
                    if len(records) + len(entries) > trials:
                        raise BatchError(f"{str(jpath)!r} already holds {len(records) + len(entries)} trials; "
                                         f"--trials {trials} is fewer")
                    replay_round(study, dims, entries, records, jpath)
                    n_round += 1
                done = [r.evaluation.value for r in records if r.evaluation.value is not None]
                best_value[0] = min(done) if done else None
                report()
            make_parents(jpath)
            journal = Journal(jpath, header={**header, "parallel_trials": k}, append=journaled is not None)
            while len(records) < trials:
                n = min(k, trials - len(records))
                asked = []
                round_cases: list[CaseSpec] = list(base_cases) if first else []
                for _ in range(n):
                    trial = study.ask(fixed_distributions=dims)
                    mapping = {**base.mapping, **trial.params}
                    try:
                        fp, tp = resolve_params(mapping, base.mode, f"trial {trial.number}")
                        cs = cases_for(f"trial{trial.number:04d}", tune_logs, fp, tp)
                        asked.append((trial, cs, ""))
                        round_cases.extend(cs)
                    except TaglocError as exc:
                        asked.append((trial, [], str(exc)))
                outcomes = run_round(eng, round_cases)
                if first:
                    baseline = aggregate_cases(base_cases, outcomes, objective, yaw_weight)
                    baseline_value[0] = baseline.value
                    first = False
                    state["stage"] = "trials"
                    journal.add({"kind": "baseline", "evaluation": baseline.to_dict()})
                for trial, cs, err in asked:
                    if err:
                        ev = Evaluation(None, 0, 0, None, None, None, 0.0, error=err)
                    else:
                        ev = aggregate_cases(cs, outcomes, objective, yaw_weight)
                    if ev.value is None:
                        study.tell(trial, state=optuna.trial.TrialState.FAIL)
                        records.append(TrialRecord(trial.number, "failed", dict(trial.params), ev))
                    else:
                        study.tell(trial, ev.value)
                        records.append(TrialRecord(trial.number, "complete", dict(trial.params), ev))
                        if best_value[0] is None or ev.value < best_value[0]:
                            best_value[0] = ev.value
                journal.add_round(n_round, records[-len(asked):])
                n_round += 1
                report()
            complete = [r for r in records if r.state == "complete"]
            if not complete:
                first_err = records[0].evaluation.error if records else ""
                raise BatchError(f"all {len(records)} trials failed; the first: {first_err}")
            best = min(complete, key=lambda r: (r.evaluation.value, r.number))
            best_fp, best_tp = resolve_params({**base.mapping, **best.params}, base.mode, "best")
            h_base = h_best = None
            if held:
                state["stage"] = "holdout"
                hb = cases_for("holdout-baseline", held, base.filter_params, base.fusion_params)
                ht = cases_for("holdout-best", held, best_fp, best_tp)
                outcomes = run_round(eng, hb + ht)
                h_base = aggregate_cases(hb, outcomes, objective, yaw_weight)
                h_best = aggregate_cases(ht, outcomes, objective, yaw_weight)
        importance, note = _importance(study, seed)
    finally:
        optuna.logging.set_verbosity(prev_verbosity)
    result = TuneResult(
        objective=objective, base_set=set_name, trials=records, best=best, baseline=baseline,
        best_filter_params=best_fp, best_fusion_params=best_tp, holdout_baseline=h_base,
        holdout_best=h_best, importance=importance, importance_note=note, out_dir=out_dir,
        wall_s=time.perf_counter() - t0, engine=engine.engine, startup_s=startup_s,
        parallel_trials=k)
    write_tune(result, space, manifest, seed, yaw_weight, [e.label for e in tune_logs],
               [e.label for e in held])
    jpath.unlink(missing_ok=True)  # the folder now holds everything the journal did
    return result


def _importance(study: Any, seed: int) -> tuple[dict[str, float], str]:
    import optuna

    complete = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    if len(complete) < 2:
        return {}, "parameter importance needs at least 2 complete trials"
    # fANOVA (optuna's default) needs scikit-learn; PED-ANOVA is optuna's own, dependency-free.
    try:
        import sklearn  # noqa: F401

        evaluator: Any = optuna.importance.FanovaImportanceEvaluator(seed=seed)
        name = "fANOVA"
    except ImportError:
        evaluator = optuna.importance.PedAnovaImportanceEvaluator()
        name = "PED-ANOVA"
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            imp = optuna.importance.get_param_importances(study, evaluator=evaluator)
    except Exception as exc:  # optuna refuses degenerate studies (e.g. one distinct value)
        return {}, f"parameter importance unavailable: {exc}"
    return {str(k): float(v) for k, v in imp.items()}, f"{name} (optuna), normalised to sum 1"
