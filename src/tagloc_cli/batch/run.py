"""``run_batch``: expand a manifest into cases, run the unfinished ones, write the results.

``RESULTS_DIR`` holds one folder per case (``run/`` + ``metrics.json``), ``results.csv`` (one row
per case, manifest order), ``summary.csv`` (per parameter set, ranked) and ``batch.json``. A case
already finished under the same key is skipped (resume); failed cases are run again.
"""

from __future__ import annotations

import csv
import io
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tagloc_cli import __version__
from tagloc_cli.batch.cases import (
    ROW_FIELDS,
    CaseSpec,
    DigestCache,
    expand_cases,
    finished_row,
    low_match,
    result_row,
    run_case,
    write_case,
)
from tagloc_cli.batch.engines.base import EngineEvent, Outcome, Task
from tagloc_cli.batch.engines.spec import EngineSpec
from tagloc_cli.batch.manifest import Manifest
from tagloc_cli.errors import BatchError
from tagloc_cli.io_utils import check_writable, write_text_atomic

RESULTS_CSV = "results.csv"
SUMMARY_CSV = "summary.csv"
BATCH_JSON = "batch.json"
DIGESTS_JSON = ".digests.json"
SUMMARY_METRICS = ("pos_mean", "pos_rmse", "yaw_mean")


@dataclass
class BatchProgress:
    total: int  # cases to run this time (skipped ones excluded)
    skipped: int
    done: int  # finished this time, ok or failed
    failed: int
    running: int
    elapsed_s: float


class BatchInterrupted(KeyboardInterrupt):
    """Ctrl-C during a batch: the finished cases are written (the folder resumes); how many."""

    def __init__(self, done: int, total: int, out_dir: Path) -> None:
        super().__init__(f"interrupted: {done} of {total} cases done")
        self.done, self.total, self.out_dir = done, total, out_dir


@dataclass
class BatchResult:
    rows: list[dict[str, Any]]  # one per case, manifest order
    summary: list[dict[str, Any]]  # one per parameter set, manifest order (with its rank)
    skipped: int
    ran: int
    wall_s: float
    engine: str
    startup_s: float
    out_dir: Path
    failed: list[dict[str, Any]] = field(default_factory=list)
    low_match: list[str] = field(default_factory=list)  # cases scored on too few of their estimates

    @property
    def ok(self) -> bool:
        return not self.failed


def _stats(values: list[float]) -> tuple[float | None, float | None]:
    if not values:
        return None, None
    n = len(values)
    mean = math.fsum(values) / n
    # sample standard deviation over logs and seeds (0 for a single case)
    std = math.sqrt(math.fsum((v - mean) ** 2 for v in values) / (n - 1)) if n > 1 else 0.0
    return mean, std


def summarize(rows: list[dict[str, Any]], set_names: list[str]) -> list[dict[str, Any]]:
    """Per parameter set: counts, mean and std of the metrics over its ok cases, and a rank."""
    out = []
    for name in set_names:
        mine = [r for r in rows if r["params"] == name]
        ok = [r for r in mine if r["status"] == "ok"]
        s: dict[str, Any] = {"params": name, "mode": mine[0]["mode"] if mine else None,
                             "n_cases": len(mine), "n_ok": len(ok), "n_failed": len(mine) - len(ok)}
        for k in SUMMARY_METRICS:
            vals = [float(r[k]) for r in ok if r.get(k) is not None]
            s[f"{k}_mean"], s[f"{k}_std"] = _stats(vals)
        s["wall_s_mean"], _ = _stats([float(r["wall_s"]) for r in ok])
        out.append(s)
    ranked = sorted((s for s in out if s["pos_mean_mean"] is not None),
                    key=lambda s: (s["pos_mean_mean"], s["params"]))
    for i, s in enumerate(ranked, start=1):
        s["rank"] = i
    for s in out:
        s.setdefault("rank", None)
    return out


def _csv_text(rows: list[dict[str, Any]], fields: tuple[str, ...] | list[str]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(fields), lineterminator="\n", extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in fields})
    return buf.getvalue()


def read_results_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def low_match_cases(rows: list[dict[str, Any]]) -> list[str]:
    """'case (F % matched)' for each ok case whose figures come from fewer than
    MIN_MATCHED_FRACTION of its estimates (a ground truth too sparse for the matching gap)."""
    return [f"{r['case']} ({100 * float(r['matched_fraction']):.0f} % matched)" for r in rows
            if r.get("status") == "ok" and low_match(r.get("matched_fraction"))]


def check_out_dir(out_dir: Path) -> None:
    """The results folder: a folder (or nothing yet) that can be written, checked before any work."""
    if out_dir.exists() and not out_dir.is_dir():
        raise BatchError(f"--out {str(out_dir)!r} exists and is not a folder")
    check_writable(out_dir)
    if out_dir.is_dir():
        check_writable(out_dir / RESULTS_CSV)  # resuming: the folder itself must be writable


def run_batch(
    manifest: Manifest,
    out_dir: Path,
    engine: EngineSpec | None = None,
    *,
    force: bool = False,
    progress: Callable[[BatchProgress], None] | None = None,
    case_fn: Callable[[CaseSpec], dict[str, Any]] = run_case,
) -> BatchResult:
    """Run every case of ``manifest`` not yet finished in ``out_dir``; see the module docstring.

    ``case_fn`` is the worker function (module-level, picklable); the default replays and
    evaluates. ``force`` runs finished cases again.
    """
    engine = engine or EngineSpec()
    engine.check()
    out_dir = Path(out_dir)
    check_out_dir(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    digests = DigestCache(out_dir / DIGESTS_JSON)
    cases = expand_cases(manifest, digests)
    digests.save()
    names = [c.name for c in cases]
    if len(set(names)) != len(names):  # pragma: no cover - labels are made unique
        raise BatchError("two cases share a name; give the logs distinct 'name:' labels")
    rows: dict[str, dict[str, Any]] = {}
    todo: list[CaseSpec] = []
    for c in cases:
        prev = None if force else finished_row(out_dir, c)
        if prev is not None:
            rows[c.name] = prev
        else:
            todo.append(c)
    skipped = len(cases) - len(todo)
    by_name = {c.name: c for c in todo}
    # Longest first (log size as the proxy): the last cases to start are the short ones, so the
    # workers finish together.
    order = sorted(todo, key=lambda c: -c.log_size)
    state = {"done": 0, "failed": 0, "running": 0}

    def report() -> None:
        if progress is not None:
            progress(BatchProgress(len(todo), skipped, state["done"], state["failed"],
                                   state["running"], time.perf_counter() - t0))

    def on_event(ev: EngineEvent) -> None:
        state["running"] += 1 if ev.what == "start" else -1
        if ev.what == "start":
            report()

    def finish(o: Outcome) -> None:
        spec = by_name[o.key]
        state["done"] += 1
        if o.ok:
            value = o.value if isinstance(o.value, dict) else {}
            metrics = value.get("metrics") if isinstance(value.get("metrics"), dict) else {}
            row = result_row(spec, "ok", metrics, float(value.get("wall_s", o.wall_s)))
            write_case(out_dir, spec, row, value)
        else:
            state["failed"] += 1
            row = result_row(spec, "failed", None, o.wall_s, o.error)
            write_case(out_dir, spec, row, None, o.detail)
        rows[spec.name] = row
        report()

    engine_name, startup_s = engine.engine, 0.0
    interrupted = False
    report()
    try:
        if order:
            with engine.build() as eng:
                startup_s = eng.startup_s
                eng.on_event = on_event
                for c in order:
                    eng.submit(Task(c.name, case_fn, c))
                while eng.busy:
                    for o in eng.poll(timeout_s=0.5):
                        finish(o)
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        ordered = [rows[n] for n in names if n in rows]
        summary = summarize(ordered, list(manifest.sets))
        write_text_atomic(out_dir / RESULTS_CSV, _csv_text(ordered, ROW_FIELDS))
        fields = ["rank", "params", "mode", "n_cases", "n_ok", "n_failed"]
        for k in SUMMARY_METRICS:
            fields += [f"{k}_mean", f"{k}_std"]
        fields.append("wall_s_mean")
        write_text_atomic(out_dir / SUMMARY_CSV, _csv_text(summary, fields))
        wall = time.perf_counter() - t0
        low = low_match_cases(ordered)
        write_text_atomic(out_dir / BATCH_JSON, json.dumps({
            "tagloc_version": __version__, "manifest": str(manifest.path.resolve()),
            "engine": engine_name, "jobs": engine.jobs, "address": engine.address,
            "case_timeout_s": engine.timeout_s, "cases": len(cases), "skipped": skipped,
            "ran": state["done"], "failed": [r["case"] for r in ordered if r["status"] != "ok"],
            "low_match_cases": low, "interrupted": interrupted, "done": sum(r["status"] == "ok" for r in ordered),
            "wall_s": round(wall, 3), "engine_startup_s": round(startup_s, 3),
            "seeds": manifest.seeds, "params": list(manifest.sets),
            "logs": [str(e.log) for e in manifest.logs],
        }, indent=2) + "\n")
        if interrupted:
            raise BatchInterrupted(sum(r["status"] == "ok" for r in ordered), len(cases), out_dir)
    return BatchResult(
        rows=ordered, summary=summary, skipped=skipped, ran=state["done"], wall_s=wall,
        engine=engine_name, startup_s=startup_s, out_dir=out_dir,
        failed=[r for r in ordered if r["status"] != "ok"], low_match=low)


__all__ = ["BatchInterrupted", "BatchProgress", "BatchResult", "check_out_dir", "read_results_csv",
           "run_batch", "summarize"]
