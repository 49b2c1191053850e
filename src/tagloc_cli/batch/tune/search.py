"""The search itself: :func:`run_tune` asks Optuna's TPE sampler for trials in rounds, runs each
trial's cases (and the baseline's, and the held-out logs') on the batch engine, tells the sampler
their values and writes the folder; :func:`match_holdout` picks the held-out logs.

A round runs log by log (every trial's seeds of the first tuning log, then of the second, ...):
after each log a trial reports its value so far to Optuna, and unless it is the last log, a
trial that diverged there (a seed above ``diverged_m``) or that Optuna's MedianPruner finds
worse than the median of the finished trials at that log is pruned: it runs no further logs.
Deciding in trial order once the log's cases have all finished keeps the search deterministic
on any engine and any number of workers.

Trial 0 is the defaults (the base set's values, enqueued with Optuna's ``enqueue_trial``), so
the sampler learns from a known-good point from the start instead of only from its random
start-up trials. When every base value lies in the space, trial 0 *is* the baseline: it is
never pruned, and its cases are the "defaults" figures (nothing runs twice). When a base value
lies outside, trial 0 is the defaults moved onto the space (:func:`~tagloc_cli.batch.tune.space.
baseline_point`: clipped, snapped to the step grid, or the first choice) and runs as an ordinary
trial, while the true defaults run on their own as the baseline.
"""

from __future__ import annotations

import fnmatch
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tagloc_cli import __version__
from tagloc_cli.batch.cases import CaseSpec, DigestCache, low_match_warning, make_case, run_case
from tagloc_cli.batch.engines.base import Engine, Outcome, Task
from tagloc_cli.batch.engines.spec import EngineSpec
from tagloc_cli.batch.manifest import LogEntry, Manifest, ParamSet, resolve_params
from tagloc_cli.batch.tune.generalize import cross_validate, holdout_entries, reference_errors, select
from tagloc_cli.batch.tune.journal import (
    JOURNAL_VERSION,
    Journal,
    journal_path,
    journaled_elapsed_s,
    read_journal,
    replay_round,
)
from tagloc_cli.batch.tune.objective import Evaluation, Scoring, aggregate_cases
from tagloc_cli.batch.tune.outputs import write_tune
from tagloc_cli.batch.tune.results import TrialRecord, TuneProgress, TuneResult
from tagloc_cli.batch.tune.space import Dimension, baseline_point
from tagloc_cli.errors import BatchError, TaglocError
from tagloc_cli.io_utils import check_writable, make_parents

#: MedianPruner: no pruning by the median before this many trials have completed
PRUNE_STARTUP_TRIALS = 5
DEFAULT_SEEDS = 3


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


def tune_seeds(manifest: Manifest, seeds: int | None) -> list[int]:
    """``--seeds N``: seeds 0..N-1; unset: the manifest's ``seeds:``, else 0..2."""
    if seeds is None:
        return list(manifest.seeds) if manifest.seeds_given else list(range(DEFAULT_SEEDS))
    if isinstance(seeds, bool) or seeds < 1:
        raise BatchError(f"--seeds {seeds}: expected an integer >= 1 (runs per log in each trial)")
    return list(range(seeds))


@dataclass
class _Asked:
    trial: Any
    cases: dict[str, list[CaseSpec]] = field(default_factory=dict)  # log label -> its seeds
    error: str = ""
    state: str = "complete"
    intermediate: list[float] = field(default_factory=list)
    pruned_after: str = ""
    reason: str = ""
    evaluation: Evaluation | None = None


def run_tune(
    manifest: Manifest,
    space: list[Dimension],
    out_dir: Path,
    *,
    trials: int = 40,
    objective: str = "mean",
    yaw_weight: float = 1.0,
    aggregate: str = "mean",
    diverged_m: float | None = 1.0,
    seeds: int | None = None,
    prune: bool = True,
    cv: bool = False,
    holdout: list[str] | None = None,
    holdout_manifest: Manifest | None = None,
    reference: dict[str, float] | None = None,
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
    scoring = Scoring(objective, yaw_weight, aggregate, diverged_m)
    scoring.check()
    if trials < 1:
        raise BatchError(f"--trials {trials}: expected an integer >= 1")
    if parallel_trials is not None and parallel_trials < 1:
        raise BatchError(f"--parallel-trials {parallel_trials}: expected an integer >= 1")
    if not space:
        raise BatchError("the search space is empty")
    if set_name is None:
        set_name = next(iter(manifest.sets))
    if set_name not in manifest.sets:
        raise BatchError(f"--set {set_name!r} is not a parameter set of the manifest; sets: "
                         f"{list(manifest.sets)}")
    seed_list = tune_seeds(manifest, seeds)
    base: ParamSet = manifest.sets[set_name]
    held = match_holdout(manifest.logs, holdout or [], manifest.path.parent)
    tune_logs = [e for e in manifest.logs if e not in held]
    if not tune_logs:
        raise BatchError("every log of the manifest is held out; nothing is left to tune on")
    if holdout_manifest is not None:
        held = held + holdout_entries(manifest, holdout_manifest)
    labels = [e.label for e in tune_logs]
    if len(set(labels + [e.label for e in held])) < len(labels) + len(held):
        raise BatchError(f"two tuning or held-out logs share the label of another (tuning {labels}, held out "
                         f"{[e.label for e in held]}); give them distinct 'name:' labels")
    refs = reference_errors(tune_logs + held, reference,
                            "--reference-errors" if reference is not None else "manifest reference_error_m")
    if cv and len(tune_logs) < 2:
        raise BatchError(f"--cv leaves one tuning log out at a time: it needs at least 2, got {labels}")
    engine = engine or EngineSpec()
    engine.check()
    out_dir = Path(out_dir)
    digests = DigestCache(None)
    t0 = time.perf_counter()
    dims = {d.name: d.distribution() for d in space}
    start_point, moved = baseline_point(space, base.filter_params, base.fusion_params)
    trial0_is_baseline = not moved  # else trial 0 is the defaults moved onto the space
    trial0_role = "defaults" if trial0_is_baseline else "defaults, moved onto the space"

    def cases_for(prefix: str, entry: LogEntry, fp: dict[str, Any], tp: dict[str, Any]) -> list[CaseSpec]:
        return [make_case(entry, base, s, manifest.evaluate, digests, filter_params=fp,
                          fusion_params=tp, name=f"{prefix}/{entry.label}__s{s}", keep_run=False)
                for s in seed_list]

    def all_cases(prefix: str, entries: list[LogEntry], fp: dict[str, Any], tp: dict[str, Any]
                  ) -> list[CaseSpec]:
        return [c for e in entries for c in cases_for(prefix, e, fp, tp)]

    records: list[TrialRecord] = []
    state: dict[str, Any] = {"cases_done": 0, "running": 0, "stage": "baseline+trials"}
    best_value: list[float | None] = [None]
    baseline_value: list[float | None] = [None]

    def report(finished: list[TrialRecord] | None = None) -> None:
        if progress is not None:
            progress(TuneProgress(state["stage"], trials, len(records),
                                  sum(r.state == "failed" for r in records), best_value[0],
                                  baseline_value[0], state["cases_done"], state["running"],
                                  time.perf_counter() - t0, sum(r.state == "pruned" for r in records),
                                  list(finished or [])))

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
              "manifest": str(manifest.path.resolve()), "scoring": scoring.to_dict(), "prune": prune,
              "seed": seed, "set": set_name, "space": [d.describe() for d in space],
              "tuning_logs": labels, "holdout_logs": [e.label for e in held], "seeds": seed_list,
              "trial0": start_point}
    journaled: tuple[Evaluation | None, list[list[dict[str, Any]]], int] | None = None
    if resume:
        journaled = read_journal(jpath, header)

    prev_verbosity = optuna.logging.get_verbosity()
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            sampler = optuna.samplers.TPESampler(seed=seed)
            pruner = (optuna.pruners.MedianPruner(n_startup_trials=PRUNE_STARTUP_TRIALS) if prune
                      else optuna.pruners.NopPruner())
            study = optuna.create_study(direction="minimize", sampler=sampler, pruner=pruner)
            study.enqueue_trial(start_point)  # trial 0: the defaults (a resumed search asks it again)
        with engine.build() as eng:
            startup_s = eng.startup_s

            def on_event(ev: Any) -> None:
                state["running"] += 1 if ev.what == "start" else -1

            eng.on_event = on_event
            # a round's cases run log by log: fill the workers with one log's seeds of k trials
            k = parallel_trials or max(1, math.ceil(eng.slots / len(seed_list)))
            base_cases = all_cases("baseline", tune_logs, base.filter_params, base.fusion_params)
            baseline: Evaluation | None = None
            n_round = 0
            if journaled is not None:
                baseline_j, rounds_j, k = journaled
                if rounds_j and len(rounds_j[-1]) < k and sum(map(len, rounds_j)) < trials:
                    rounds_j = rounds_j[:-1]  # a round cut short while being written: run it again
                # wall time and trials per minute count the interrupted run's working time too
                t0 -= journaled_elapsed_s(rounds_j)
                if baseline_j is not None:
                    baseline = baseline_j
                    baseline_value[0] = baseline.value
                    state["stage"] = "trials"
                for entries in rounds_j:
                    if len(records) + len(entries) > trials:
                        raise BatchError(f"{str(jpath)!r} already holds {len(records) + len(entries)} trials; "
                                         f"--trials {trials} is fewer")
                    replay_round(study, dims, entries, records, jpath, trial0_role)
                    n_round += 1
                done = [r.evaluation.value for r in records
                        if r.state == "complete" and r.evaluation.value is not None]
                best_value[0] = min(done) if done else None
                report()
            make_parents(jpath)
            journal = Journal(jpath, header={**header, "parallel_trials": k}, append=journaled is not None)
            while len(records) < trials:
                n = min(k, trials - len(records))
                asked: list[_Asked] = []
                for _ in range(n):
                    trial = study.ask(fixed_distributions=dims)
                    try:
                        fp, tp = resolve_params({**base.mapping, **trial.params}, base.mode,
                                                f"trial {trial.number}")
                        asked.append(_Asked(trial, {e.label: cases_for(f"trial{trial.number:04d}", e, fp, tp)
                                                    for e in tune_logs}))
                    except TaglocError as exc:
                        asked.append(_Asked(trial, error=str(exc), state="failed"))
                outcomes: dict[str, Outcome] = {}
                alive = [a for a in asked if not a.error]
                for li, entry in enumerate(tune_logs):
                    batch = [c for a in alive for c in a.cases[entry.label]]
                    if baseline is None and li == 0 and not trial0_is_baseline:
                        batch = base_cases + batch  # the baseline fills the first round's workers
                    outcomes.update(run_round(eng, batch))
                    if baseline is None and not trial0_is_baseline:
                        baseline = aggregate_cases(base_cases, outcomes, scoring)
                        baseline_value[0] = baseline.value
                        state["stage"] = "trials"
                        journal.add({"kind": "baseline", "evaluation": baseline.to_dict()})
                    still = []
                    for a in alive:
                        ev = aggregate_cases([c for cs in a.cases.values() for c in cs], outcomes, scoring)
                        a.evaluation = ev
                        if ev.value is None:
                            a.state = "failed"
                            continue
                        a.intermediate.append(ev.value)
                        a.trial.report(ev.value, li)
                        is_base = trial0_is_baseline and a.trial.number == 0  # runs every log
                        if li < len(tune_logs) - 1 and prune and not is_base:
                            diverged = any(c.get("diverged") for c in ev.per_case if c["log"] == entry.label)
                            if diverged or a.trial.should_prune():
                                a.state, a.pruned_after = "pruned", entry.label
                                a.reason = "diverged" if diverged else "median"
                                continue
                        still.append(a)
                    alive = still
                finished = []
                for a in asked:
                    ev = a.evaluation or Evaluation(None, 0, 0, None, None, None, 0.0, error=a.error)
                    if a.state == "complete":
                        assert ev.value is not None
                        study.tell(a.trial, ev.value)
                        if best_value[0] is None or ev.value < best_value[0]:
                            best_value[0] = ev.value
                    else:
                        study.tell(a.trial, state=optuna.trial.TrialState.PRUNED if a.state == "pruned"
                                   else optuna.trial.TrialState.FAIL)
                    finished.append(TrialRecord(a.trial.number, a.state, dict(a.trial.params), ev,
                                                a.intermediate, a.pruned_after, a.reason,
                                                trial0_role if a.trial.number == 0 else ""))
                    if a.trial.number == 0 and trial0_is_baseline and baseline is None:
                        baseline = ev
                        baseline_value[0] = ev.value
                        state["stage"] = "trials"
                        journal.add({"kind": "baseline", "evaluation": ev.to_dict()})
                records.extend(finished)
                journal.add_round(n_round, finished, time.perf_counter() - t0)
                n_round += 1
                report(finished)
            assert baseline is not None
            best = select(records, baseline, labels, by_cv=cv)
            if best is None:
                bad = [r for r in records if r.state == "failed"]
                first_err = bad[0].evaluation.error if bad else "every trial was pruned"
                raise BatchError(f"no trial of {len(records)} completed; the first failure: {first_err}")
            best_fp, best_tp = resolve_params({**base.mapping, **best.params}, base.mode, "best")
            h_base = h_best = None
            if held:
                state["stage"] = "holdout"
                hb = all_cases("holdout-baseline", held, base.filter_params, base.fusion_params)
                ht = all_cases("holdout-best", held, best_fp, best_tp)
                outcomes = run_round(eng, hb + ht)
                h_base = aggregate_cases(hb, outcomes, scoring)
                h_best = aggregate_cases(ht, outcomes, scoring)
        importance, note = _importance(study, seed)
    finally:
        optuna.logging.set_verbosity(prev_verbosity)
    notes = []
    for label, e in (("defaults", baseline), ("best", best.evaluation), ("held out, defaults", h_base),
                     ("held out, best", h_best)):
        low = e.low_match_cases() if e is not None else []
        if low:
            notes.append(low_match_warning(low, f"{label}: "))
    if moved:
        notes.append(f"trial 0 is the defaults moved onto the search space ({'; '.join(moved)}); the "
                     "defaults themselves ran as the baseline")
    result = TuneResult(
        objective=objective, base_set=set_name, trials=records, best=best, baseline=baseline,
        best_filter_params=best_fp, best_fusion_params=best_tp, holdout_baseline=h_base,
        holdout_best=h_best, importance=importance, importance_note=note, out_dir=out_dir,
        wall_s=time.perf_counter() - t0, engine=engine.engine, startup_s=startup_s,
        parallel_trials=k, scoring=scoring, seeds=seed_list, tuning_logs=labels,
        holdout_logs=[e.label for e in held], selected_by="cv" if cv else "mean",
        cv=cross_validate(records, baseline, labels) if cv else None, reference=refs,
        warnings=notes, prune=prune, trial0=dict(start_point), trial0_moved=moved,
        baseline_trial=0 if trial0_is_baseline else None)
    write_tune(result, space, manifest, seed)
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
