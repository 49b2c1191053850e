"""The journal of a running search: every finished round of trials (and the baseline) appended as
JSON lines beside the output folder, so that ``--resume`` continues an interrupted search
(:func:`read_journal`, then :func:`replay_round` tells a fresh sampler the journaled results)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from tagloc_cli.batch.tune.objective import Evaluation
from tagloc_cli.batch.tune.results import TrialRecord
from tagloc_cli.errors import BatchError

JOURNAL_VERSION = 3  # 2: trials' intermediate values and pruning; 3: trial 0 is the defaults

def journal_path(out_dir: Path | str) -> Path:
    """Where a search keeps its finished rounds while it runs: beside the output folder (which
    is written only at the end); removed once the folder is written."""
    out = Path(out_dir).resolve()  # "." or "runs/" have no usable name of their own
    return out.with_name(out.name + ".journal.jsonl")


def read_journal(path: Path, header: dict[str, Any]) -> tuple[Evaluation | None, list[list[dict[str, Any]]], int]:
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


class Journal:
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

    def add_round(self, n_round: int, records: list[TrialRecord], elapsed_s: float) -> None:
        """``elapsed_s``: the search's working time so far (a resumed search goes on from it)."""
        with self.path.open("a", encoding="utf-8") as fh:
            for r in records:
                fh.write(self._json.dumps({"kind": "trial", "round": n_round, "number": r.number,
                                           "elapsed_s": round(elapsed_s, 3),
                                           "state": r.state, "params": r.params,
                                           "intermediate": r.intermediate,
                                           "pruned_after": r.pruned_after, "reason": r.prune_reason,
                                           "role": r.role,
                                           "evaluation": r.evaluation.to_dict()}, default=str) + "\n")


def journaled_elapsed_s(rounds: list[list[dict[str, Any]]]) -> float:
    """The working time an interrupted search had spent by its last journaled round."""
    return max((float(e.get("elapsed_s", 0.0)) for r in rounds for e in r), default=0.0)


def replay_round(study: Any, dims: dict[str, Any], entries: list[dict[str, Any]],
                 records: list[TrialRecord], jpath: Path, trial0_role: str = "defaults") -> None:
    """Ask a journaled round again and tell it the journaled results (no cases run): the same
    intermediate reports, so the pruner sees what it saw the first time."""
    import optuna

    asked = [study.ask(fixed_distributions=dims) for _ in entries]
    for trial, e in zip(asked, entries, strict=True):
        if trial.number != int(e["number"]) or dict(trial.params) != e["params"]:
            raise BatchError(f"{str(jpath)!r}: trial {e['number']} was {e['params']}, the sampler now proposes "
                             f"{dict(trial.params)}; the journal belongs to another search (--force starts over)")
    for trial, e in zip(asked, entries, strict=True):
        ev = Evaluation.from_dict(e["evaluation"])
        inter = [float(v) for v in e.get("intermediate", [])]
        for step, v in enumerate(inter):
            trial.report(v, step)
        rec = TrialRecord(trial.number, str(e["state"]), dict(trial.params), ev, inter,
                          str(e.get("pruned_after", "")), str(e.get("reason", "")),
                          trial0_role if trial.number == 0 else "")
        if e["state"] == "complete" and ev.value is not None:
            study.tell(trial, ev.value)
        elif e["state"] == "pruned":
            study.tell(trial, state=optuna.trial.TrialState.PRUNED)
        else:
            study.tell(trial, state=optuna.trial.TrialState.FAIL)
            rec.state = "failed"
        records.append(rec)
