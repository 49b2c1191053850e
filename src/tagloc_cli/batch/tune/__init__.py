"""``run_tune``: search AMCL and tag-fusion parameters with Optuna's TPE sampler.

A trial is one parameter assignment drawn from the search space, applied over one parameter set
of the manifest (the base: nav2's defaults when the set has no overrides) and run on every
tuning log x seed as ordinary batch cases, on the same engines (local pool or Ray). The trial's
value is the mean over those cases of the objective:

- ``mean``: the case's mean position error (m);
- ``rmse``: the case's position RMSE (m);
- ``weighted``: mean position error + ``yaw_weight`` x mean yaw error (m + W * rad).

A trial with a failed case (or parameters the filter refuses, such as ``min_particles`` above a
sampled ``max_particles``) is told to Optuna as failed and recorded with its error.

Why plain Optuna and not Ray Tune: Ray Tune's unit is a trial running in an actor; here the unit
is a case (a trial is several cases), and the batch engine already gives cases fault tolerance,
timeouts and Ray placement. Ray Tune would add a large dependency (``ray[tune]``: pandas,
pyarrow, ...) for a scheduler this search does not need. The sampler runs in the driver, cases
on the engine.

Determinism: trials are asked in rounds of ``parallel_trials`` and told in trial order once the
round has finished, so the same seed and the same ``parallel_trials`` give the same trials on any
engine and any number of workers (the default ``parallel_trials`` depends on the worker count:
``ceil(workers / cases per trial)``).

The search space (YAML) maps parameter names (nav2 AMCL names, tagloc ``tag_*`` names) to
``{low, high}`` (with ``log: true``, ``int: true``, ``step: S``) or ``{choices: [...]}``.
"""

from __future__ import annotations

import dataclasses
import difflib
import fnmatch
import math
import time
import typing
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from tagloc_cli import __version__
from tagloc_cli.batch.cases import CaseSpec, DigestCache, make_case, run_case
from tagloc_cli.batch.engines import Engine, EngineSpec, Outcome, Task
from tagloc_cli.batch.manifest import LogEntry, Manifest, ParamSet, resolve_params
from tagloc_cli.errors import BatchError, ParamError, TaglocError
from tagloc_cli.io_utils import atomic_path

OBJECTIVES = ("mean", "rmse", "weighted")
SPACE_KEYS = ("low", "high", "log", "int", "step", "choices")


# --------------------------------------------------------------------------- search space


@dataclass(frozen=True)
class Dimension:
    name: str
    kind: str  # "float" | "int" | "categorical"
    low: float | None = None
    high: float | None = None
    log: bool = False
    step: float | None = None
    choices: tuple[Any, ...] = ()

    def distribution(self) -> Any:
        import optuna

        if self.kind == "categorical":
            return optuna.distributions.CategoricalDistribution(list(self.choices))
        assert self.low is not None and self.high is not None
        if self.kind == "int":
            step = int(self.step) if self.step is not None else 1
            return optuna.distributions.IntDistribution(int(self.low), int(self.high), log=self.log,
                                                        step=step)
        return optuna.distributions.FloatDistribution(float(self.low), float(self.high),
                                                      log=self.log, step=self.step)

    def describe(self) -> str:
        if self.kind == "categorical":
            return f"{self.name} in {list(self.choices)}"
        scale = ", log" if self.log else ""
        return f"{self.name} in [{self.low:g}, {self.high:g}] ({self.kind}{scale})"


def _param_types() -> dict[str, str]:
    """name -> "float" | "int" | "bool" | "str" | "other" for every filter and fusion parameter."""
    from tagloc_cli.fusion import FusionParams
    from tagloc_cli.mcl import AmclParams

    out: dict[str, str] = {}
    for cls in (AmclParams, FusionParams):
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            tp = hints.get(f.name)
            names = {float: "float", int: "int", bool: "bool", str: "str"}
            out[f.name] = names.get(tp, "other") if isinstance(tp, type) else "other"
    return out


def load_space(path: Path | str, base: dict[str, Any] | None = None, mode: str = "amcl") -> list[Dimension]:
    """Read and check a search space; every problem is listed in one :class:`BatchError`."""
    path = Path(path)
    if not path.is_file():
        raise BatchError(f"search space {str(path)!r} does not exist")
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (yaml.YAMLError, UnicodeDecodeError):
        raise BatchError(f"search space {str(path)!r} is not valid YAML") from None
    if not isinstance(doc, dict) or not doc:
        raise BatchError(f"search space {str(path)!r}: expected a mapping of parameter names to "
                         "{low, high} or {choices}")
    types = _param_types()
    problems: list[str] = []
    dims: list[Dimension] = []
    for name, spec in doc.items():
        name = str(name)
        if name not in types:
            close = difflib.get_close_matches(name, sorted(types), n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            problems.append(f"unknown parameter {name!r}{hint}")
            continue
        try:
            dims.append(_dimension(name, spec, types[name]))
        except BatchError as exc:
            problems.append(str(exc))
            continue
        # Every choice and both bounds must be values the filter accepts. A refusal that names
        # another parameter (min_particles above max_particles) depends on the other values
        # drawn, so it only fails those trials.
        d = dims[-1]
        for v in (d.choices if d.kind == "categorical" else (d.low, d.high)):
            try:
                resolve_params({**(base or {}), name: v}, mode, name)
            except ParamError as exc:
                if f"'{name}'" in str(exc).split(":", 1)[-1] or d.kind == "categorical":
                    problems.append(f"{exc}")
                    break
    if problems:
        n = len(problems)
        raise BatchError(f"search space {str(path)!r}: {n} problem{'s' if n > 1 else ''}: "
                         + "; ".join(problems))
    return dims


def _dimension(name: str, spec: Any, ptype: str) -> Dimension:
    if not isinstance(spec, dict):
        raise BatchError(f"{name}: expected {{low, high}} or {{choices: [...]}}, got {spec!r}")
    for k in spec:
        if k not in SPACE_KEYS:
            close = difflib.get_close_matches(str(k), SPACE_KEYS, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise BatchError(f"{name}: unknown key {k!r}{hint}")
    if "choices" in spec:
        if set(spec) - {"choices"}:
            raise BatchError(f"{name}: choices cannot be combined with {sorted(set(spec) - {'choices'})}")
        ch = spec["choices"]
        if not isinstance(ch, list) or not ch or not all(
                v is None or isinstance(v, str | int | float | bool) for v in ch):
            raise BatchError(f"{name}.choices: expected a non-empty list of values, got {ch!r}")
        return Dimension(name, "categorical", choices=tuple(ch))
    if ptype not in ("float", "int"):
        raise BatchError(f"{name}: a {ptype} parameter takes {{choices: [...]}}, not a range")
    low, high = spec.get("low"), spec.get("high")
    for k, v in (("low", low), ("high", high)):
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise BatchError(f"{name}.{k}: expected a number, got {v!r}")
    assert isinstance(low, int | float) and isinstance(high, int | float)
    if not low < high:
        raise BatchError(f"{name}: low {low!r} must be below high {high!r}")
    log = spec.get("log", False)
    if not isinstance(log, bool):
        raise BatchError(f"{name}.log: expected true or false, got {log!r}")
    if log and low <= 0:
        raise BatchError(f"{name}: log: true needs low > 0, got {low!r}")
    is_int = spec.get("int", ptype == "int")
    if not isinstance(is_int, bool):
        raise BatchError(f"{name}.int: expected true or false, got {is_int!r}")
    if ptype == "int" and not is_int:
        raise BatchError(f"{name} is an integer parameter; drop int: false")
    step = spec.get("step")
    if step is not None:
        if isinstance(step, bool) or not isinstance(step, int | float) or not step > 0:
            raise BatchError(f"{name}.step: expected a number > 0, got {step!r}")
        if log:
            raise BatchError(f"{name}: step and log: true cannot be combined")
    if is_int:
        if float(low) != int(low) or float(high) != int(high):
            raise BatchError(f"{name}: an integer range needs integer low and high, got "
                             f"{low!r}, {high!r}")
        return Dimension(name, "int", int(low), int(high), log, int(step) if step else None)
    return Dimension(name, "float", float(low), float(high), log,
                     float(step) if step is not None else None)


# --------------------------------------------------------------------------- objective


def case_objective(metrics: dict[str, Any], objective: str, yaw_weight: float) -> float | None:
    pm, pr, ym = metrics.get("pos_mean"), metrics.get("pos_rmse"), metrics.get("yaw_mean")
    if objective == "mean":
        return float(pm) if pm is not None else None
    if objective == "rmse":
        return float(pr) if pr is not None else None
    if pm is None or ym is None:
        return None
    return float(pm) + yaw_weight * float(ym)


def _mean(values: list[float]) -> float | None:
    return math.fsum(values) / len(values) if values else None


@dataclass
class Evaluation:
    """One parameter assignment over a set of cases."""

    value: float | None
    n_cases: int
    n_failed: int
    pos_mean: float | None
    pos_rmse: float | None
    yaw_mean: float | None
    wall_s: float
    error: str = ""
    per_case: list[dict[str, Any]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {"value": self.value, "n_cases": self.n_cases, "n_failed": self.n_failed,
                "pos_mean": self.pos_mean, "pos_rmse": self.pos_rmse, "yaw_mean": self.yaw_mean,
                "wall_s": round(self.wall_s, 3), "error": self.error, "cases": self.per_case}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Evaluation:
        """What :meth:`to_dict` wrote (the journal of an interrupted search)."""
        return cls(value=d["value"], n_cases=int(d["n_cases"]), n_failed=int(d["n_failed"]),
                   pos_mean=d["pos_mean"], pos_rmse=d["pos_rmse"], yaw_mean=d["yaw_mean"],
                   wall_s=float(d["wall_s"]), error=str(d.get("error", "")),
                   per_case=list(d.get("cases", [])))


def _evaluation(cases: list[CaseSpec], outcomes: dict[str, Outcome], objective: str,
                yaw_weight: float) -> Evaluation:
    vals: list[float] = []
    pm: list[float] = []
    pr: list[float] = []
    ym: list[float] = []
    errors: list[str] = []
    per_case = []
    wall = 0.0
    for c in cases:
        o = outcomes[c.name]
        wall += o.wall_s
        if not o.ok:
            errors.append(f"{c.log_label} seed {c.seed}: {o.error}")
            per_case.append({"log": c.log_label, "seed": c.seed, "status": "failed",
                             "error": o.error})
            continue
        m = o.value.get("metrics", {}) if isinstance(o.value, dict) else {}
        v = case_objective(m, objective, yaw_weight)
        if v is None or not math.isfinite(v):
            errors.append(f"{c.log_label} seed {c.seed}: no estimate matched the ground truth")
        else:
            vals.append(v)
        for lst, k in ((pm, "pos_mean"), (pr, "pos_rmse"), (ym, "yaw_mean")):
            if m.get(k) is not None:
                lst.append(float(m[k]))
        per_case.append({"log": c.log_label, "seed": c.seed, "status": "ok", "value": v,
                         **{k: m.get(k) for k in ("pos_mean", "pos_rmse", "yaw_mean")}})
    n_failed = len(cases) - len(vals)
    return Evaluation(value=_mean(vals) if not errors else None, n_cases=len(cases),
                      n_failed=n_failed, pos_mean=_mean(pm), pos_rmse=_mean(pr), yaw_mean=_mean(ym),
                      wall_s=wall, error="; ".join(errors), per_case=per_case)


# --------------------------------------------------------------------------- the search


@dataclass
class TuneProgress:
    stage: str  # "baseline+trials" | "trials" | "holdout"
    trials_total: int
    trials_done: int
    trials_failed: int
    best_value: float | None
    baseline_value: float | None
    cases_done: int
    cases_running: int
    elapsed_s: float


@dataclass
class TrialRecord:
    number: int
    state: str  # "complete" | "failed"
    params: dict[str, Any]
    evaluation: Evaluation


@dataclass
class TuneResult:
    objective: str
    base_set: str
    trials: list[TrialRecord]
    best: TrialRecord
    baseline: Evaluation
    best_filter_params: dict[str, Any]
    best_fusion_params: dict[str, Any]
    holdout_baseline: Evaluation | None
    holdout_best: Evaluation | None
    importance: dict[str, float]
    importance_note: str
    out_dir: Path
    wall_s: float
    engine: str
    startup_s: float
    parallel_trials: int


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


def _nav2_params(filter_params: dict[str, Any], fusion_params: dict[str, Any]) -> dict[str, Any]:
    amcl = dict(filter_params)
    ip = amcl.get("initial_pose")
    if isinstance(ip, list | tuple) and len(ip) == 3:  # nav2 spells the pose as a mapping
        amcl["initial_pose"] = {"x": float(ip[0]), "y": float(ip[1]), "z": 0.0, "yaw": float(ip[2])}
    doc: dict[str, Any] = {"amcl": {"ros__parameters": amcl}}
    if fusion_params:
        doc["tagloc"] = {"ros__parameters": dict(fusion_params)}
    return doc


# --------------------------------------------------------------------------- the journal

JOURNAL_VERSION = 1


def journal_path(out_dir: Path | str) -> Path:
    """Where a search keeps its finished rounds while it runs: beside the output folder (which
    is written only at the end); removed once the folder is written."""
    out = Path(out_dir).resolve()  # "." or "runs/" have no usable name of their own
    return out.with_name(out.name + ".journal.jsonl")


def _read_journal(path: Path, header: dict[str, Any]) -> tuple[Evaluation | None, list[list[dict[str, Any]]], int]:
    """(baseline, rounds of trial entries, parallel_trials) of an interrupted search; its header
    must match this search's (``parallel_trials`` aside: the journal's is used)."""
    import json

    if not path.is_file():
        raise BatchError(f"nothing to resume: {str(path)!r} does not exist (it is written while a search "
                         "runs and removed when it finishes)")
    lines = path.read_text(encoding="utf-8").splitlines()
    entries = []
    for i, line in enumerate(lines, start=1):
        try:
            entries.append(json.loads(line))
        except json.JSONDecodeError:
            if i == len(lines):  # the last line of an interrupted write: that round is redone
                break
            raise BatchError(f"{str(path)!r} line {i} is not JSON; the journal is damaged") from None
    if not entries or entries[0].get("kind") != "header" or entries[0].get("version") != JOURNAL_VERSION:
        raise BatchError(f"{str(path)!r} is not a tagloc tune journal (version {JOURNAL_VERSION})")
    old = entries[0]
    for key, value in header.items():
        if key != "parallel_trials" and old.get(key) != value:
            raise BatchError(f"{str(path)!r} is the journal of another search: {key} was {old.get(key)!r}, "
                             f"now {value!r}; use the same options, or --force to start over")
    baseline = None
    rounds: dict[int, list[dict[str, Any]]] = {}
    for e in entries[1:]:
        if e.get("kind") == "baseline":
            baseline = Evaluation.from_dict(e["evaluation"])
        elif e.get("kind") == "trial":
            rounds.setdefault(int(e["round"]), []).append(e)
    ordered = [rounds[r] for r in sorted(rounds)]
    if baseline is None and ordered:
        raise BatchError(f"{str(path)!r} has trials but no baseline; the journal is damaged")
    return baseline, ordered, int(old["parallel_trials"])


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
    if not Path(out_dir).parent.exists() and str(Path(out_dir).parent):
        raise OutputError(f"output folder {str(Path(out_dir).parent)!r} does not exist")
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
        journaled = _read_journal(jpath, header)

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
                    _replay_round(study, dims, entries, records, jpath)
                    n_round += 1
                done = [r.evaluation.value for r in records if r.evaluation.value is not None]
                best_value[0] = min(done) if done else None
                report()
            journal = _Journal(jpath, header={**header, "parallel_trials": k}, append=journaled is not None)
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
                    baseline = _evaluation(base_cases, outcomes, objective, yaw_weight)
                    baseline_value[0] = baseline.value
                    first = False
                    state["stage"] = "trials"
                    journal.add({"kind": "baseline", "evaluation": baseline.to_dict()})
                for trial, cs, err in asked:
                    if err:
                        ev = Evaluation(None, 0, 0, None, None, None, 0.0, error=err)
                    else:
                        ev = _evaluation(cs, outcomes, objective, yaw_weight)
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
                h_base = _evaluation(hb, outcomes, objective, yaw_weight)
                h_best = _evaluation(ht, outcomes, objective, yaw_weight)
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


class _Journal:
    """Append-only JSON lines, flushed per round (see :func:`journal_path`)."""

    def __init__(self, path: Path, header: dict[str, Any], append: bool) -> None:
        import json

        self._json = json
        self.path = path
        if not append:
            path.write_text(json.dumps(header) + "\n", encoding="utf-8")

    def add(self, entry: dict[str, Any]) -> None:
        with self.path.open("a", encoding="utf-8") as fh:
            fh.write(self._json.dumps(entry, default=str) + "\n")

    def add_round(self, n_round: int, records: list[TrialRecord]) -> None:
        with self.path.open("a", encoding="utf-8") as fh:
            for r in records:
                fh.write(self._json.dumps({"kind": "trial", "round": n_round, "number": r.number,
                                           "state": r.state, "params": r.params,
                                           "evaluation": r.evaluation.to_dict()}, default=str) + "\n")


def _replay_round(study: Any, dims: dict[str, Any], entries: list[dict[str, Any]],
                  records: list[TrialRecord], jpath: Path) -> None:
    """Ask a journaled round again and tell it the journaled results (no cases run)."""
    import optuna

    asked = [study.ask(fixed_distributions=dims) for _ in entries]
    for trial, e in zip(asked, entries, strict=True):
        if trial.number != int(e["number"]) or dict(trial.params) != e["params"]:
            raise BatchError(f"{str(jpath)!r}: trial {e['number']} was {e['params']}, the sampler now proposes "
                             f"{dict(trial.params)}; the journal belongs to another search (--force starts over)")
    for trial, e in zip(asked, entries, strict=True):
        ev = Evaluation.from_dict(e["evaluation"])
        if e["state"] == "complete" and ev.value is not None:
            study.tell(trial, ev.value)
            records.append(TrialRecord(trial.number, "complete", dict(trial.params), ev))
        else:
            study.tell(trial, state=optuna.trial.TrialState.FAIL)
            records.append(TrialRecord(trial.number, "failed", dict(trial.params), ev))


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


# --------------------------------------------------------------------------- outputs


def _trials_csv(result: TuneResult, space: list[Dimension]) -> str:
    import csv
    import io

    names = [d.name for d in space]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["number", "state", "value", "pos_mean", "pos_rmse", "yaw_mean", "n_cases",
                "n_failed", "wall_s", *names, "error"])

    def num(v: float | None) -> str:
        return "" if v is None else repr(float(v))

    for r in result.trials:
        e = r.evaluation
        w.writerow([r.number, r.state, num(e.value), num(e.pos_mean), num(e.pos_rmse),
                    num(e.yaw_mean), e.n_cases, e.n_failed, f"{e.wall_s:.3f}",
                    *[r.params.get(n, "") for n in names], e.error])
    return buf.getvalue()


def _plots(result: TuneResult, objective_png: Path, importance_png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    label = {"mean": "mean position error (m)", "rmse": "position RMSE (m)",
             "weighted": "pos mean + W * yaw mean"}[result.objective]
    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    done = [r for r in result.trials if r.state == "complete"]
    xs = [r.number for r in done]
    ys = [float(r.evaluation.value or 0.0) for r in done]
    ax.plot(xs, ys, "o", color="tab:blue", ms=4, label="trial")
    best_x, best_y, cur = [], [], math.inf
    for x, y in zip(xs, ys, strict=True):
        cur = min(cur, y)
        best_x.append(x)
        best_y.append(cur)
    ax.step(best_x, best_y, where="post", color="tab:red", label="best so far")
    failed = [r.number for r in result.trials if r.state != "complete"]
    if failed and ys:
        ax.plot(failed, [max(ys)] * len(failed), "x", color="gray",
                label="failed")
    if result.baseline.value is not None:
        ax.axhline(result.baseline.value, color="k", ls="--", lw=1, label="baseline")
    ax.set_xlabel("trial number")
    ax.set_ylabel(label)
    ax.set_title(f"tagloc tune: {len(result.trials)} trials, best {result.best.evaluation.value:.4g}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(objective_png)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, max(2.5, 0.4 * len(result.importance) + 1.5)), dpi=100)
    if result.importance:
        items = sorted(result.importance.items(), key=lambda kv: kv[1])
        ax.barh([k for k, _ in items], [v for _, v in items], color="tab:blue")
        ax.set_xlabel(f"importance ({result.importance_note.split(' (')[0]})")
    else:
        ax.text(0.5, 0.5, result.importance_note, ha="center", va="center", wrap=True)
        ax.set_axis_off()
    ax.set_title("parameter importance")
    fig.tight_layout()
    fig.savefig(importance_png)
    plt.close(fig)


def write_tune(result: TuneResult, space: list[Dimension], manifest: Manifest, seed: int,
               yaw_weight: float, tune_logs: list[str], held: list[str]) -> None:
    """DIR: best_params.yaml, trials.csv, objective.png, importance.png, summary.json."""
    import json

    best = result.best
    header = (f"# tagloc tune {__version__}: best of {len(result.trials)} trials (trial "
              f"{best.number}), objective {result.objective} = {best.evaluation.value!r}"
              f" (baseline {result.baseline.value!r}, set {result.base_set!r})\n")
    text = header + yaml.safe_dump(_nav2_params(result.best_filter_params,
                                                result.best_fusion_params), sort_keys=False)
    summary = {
        "tagloc_version": __version__, "manifest": str(manifest.path.resolve()),
        "objective": result.objective, "yaw_weight": yaw_weight, "seed": seed,
        "sampler": "optuna TPESampler", "base_set": result.base_set,
        "space": [d.describe() for d in space], "tuning_logs": tune_logs, "holdout_logs": held,
        "seeds": manifest.seeds, "trials": len(result.trials),
        "trials_failed": sum(r.state != "complete" for r in result.trials),
        "parallel_trials": result.parallel_trials,
        "baseline": result.baseline.to_dict(),
        "best": {"number": best.number, "params": best.params, **best.evaluation.to_dict()},
        "holdout": None if result.holdout_best is None or result.holdout_baseline is None else {
            "baseline": result.holdout_baseline.to_dict(), "best": result.holdout_best.to_dict()},
        "importance": result.importance, "importance_note": result.importance_note,
        "engine": result.engine, "engine_startup_s": round(result.startup_s, 3),
        "wall_s": round(result.wall_s, 3),
    }
    out = result.out_dir
    with atomic_path(out, directory=True) as tmp:
        tmp.mkdir()
        (tmp / "best_params.yaml").write_text(text, encoding="utf-8")
        (tmp / "trials.csv").write_text(_trials_csv(result, space), encoding="utf-8")
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2, default=str) + "\n",
                                          encoding="utf-8")
        _plots(result, tmp / "objective.png", tmp / "importance.png")


__all__ = ["OBJECTIVES", "Dimension", "TuneProgress", "TuneResult", "case_objective",
           "load_space", "match_holdout", "run_tune"]
