"""Cases (log x parameter set x seed): their keys, the worker function, their result rows.

A case's key is the SHA-256 of a canonical JSON of everything its result depends on: the bytes
of the log (every file of a rosbag2 folder), of the map (YAML and image), of the tag map and of
a TUM ground truth; the resolved parameters (every filter parameter, every fusion parameter in
mode fused); the seed; the start; the topics; the evaluation settings; and the tagloc version.
Paths do not enter the key, so moving the logs does not invalidate finished cases. File digests
are cached by (absolute path, size, mtime) in the results folder, so a log is hashed once.

:func:`run_case` is what a worker runs: replay, write the run folder in a private temporary
folder, evaluate it, and return the metrics with the run folder's files as bytes. The driver
writes them under ``RESULTS_DIR/<case>/`` (see :func:`write_case`), so workers on other machines
need no shared output folder.
"""

from __future__ import annotations

import hashlib
import json
import math
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tagloc_cli import __version__
from tagloc_cli.batch.manifest import InitialSpec, LogEntry, Manifest, ParamSet
from tagloc_cli.io_utils import atomic_path, write_text_atomic

METRICS_FILE = "metrics.json"
#: below this fraction of a case's estimates matched to the ground truth, batch and tune warn
#: (evaluate's figures then describe a few poses, not the run)
MIN_MATCHED_FRACTION = 0.9
RUN_SUBDIR = "run"
#: results.csv columns, in order
ROW_FIELDS = ("case", "log", "params", "mode", "seed", "status", "pos_mean", "pos_rmse",
              "pos_max", "yaw_mean", "yaw_rmse", "converge_time_s", "lost_fraction",
              "n_updates", "matched_fraction", "wall_s", "key", "error")
METRIC_FIELDS = ("pos_mean", "pos_rmse", "pos_max", "yaw_mean", "yaw_rmse", "converge_time_s",
                 "lost_fraction", "n_updates", "matched_fraction")


# --------------------------------------------------------------------------- digests


def low_match(matched_fraction: Any) -> bool:
    """Whether a case's figures come from fewer than MIN_MATCHED_FRACTION of its estimates
    (False when the fraction is unknown: a failed case, or one from before the column)."""
    try:
        mf = float(matched_fraction)
    except (TypeError, ValueError):
        return False
    return mf < MIN_MATCHED_FRACTION


def low_match_warning(cases: list[str], what: str = "") -> str:
    """The one warning batch and tune give for the :func:`low_match` cases (``cases``: 'name
    (F % matched)'); ``what`` prefixes it (tune: which figures)."""
    shown = ", ".join(cases[:5]) + (" ..." if len(cases) > 5 else "")
    return (f"{what}{len(cases)} case(s) matched fewer than {100 * MIN_MATCHED_FRACTION:.0f} % of their "
            f"estimates to the ground truth, so their figures describe only those: {shown} (a sparse "
            "ground truth: set evaluate: {max_gap_s: ...} in the manifest)")


def tag_map_warnings(logs: list[LogEntry], sets: list[ParamSet]) -> list[str]:
    """One line per distinct tag map of ``logs`` whose frame_id is not 'map'
    (tagmap.frame_id_warning, found by the manifest's check of the map: LogEntry.tags_note) when
    a set of ``sets`` is fused: each case's replay says it into the case's warnings; the batch's
    (and tune's) console says it once, before the cases run."""
    if not any(pset.mode == "fused" for pset in sets):
        return []
    notes = {entry.tags_path: entry.tags_note for entry in logs if entry.tags_note is not None}
    return list(notes.values())


class DigestCache:
    """SHA-256 of files and folders, remembered by (absolute path, size, mtime_ns)."""

    def __init__(self, path: Path | None = None) -> None:
        self.path = path
        self._files: dict[str, list[Any]] = {}
        self._dirty = False
        if path is not None and path.is_file():
            try:
                data = json.loads(path.read_text(encoding="utf-8"))
                files = data.get("files", {}) if isinstance(data, dict) else {}
                if isinstance(files, dict):
                    self._files = {str(k): v for k, v in files.items()
                                   if isinstance(v, list) and len(v) == 3}
            except (OSError, ValueError):
                self._files = {}  # a damaged cache only costs a rehash

    def file(self, p: Path) -> str:
        ap = str(Path(p).resolve())
        st = Path(ap).stat()
        hit = self._files.get(ap)
        if hit is not None and hit[0] == st.st_size and hit[1] == st.st_mtime_ns:
            return str(hit[2])
        h = hashlib.sha256()
        with open(ap, "rb") as fh:
            while chunk := fh.read(1 << 20):
                h.update(chunk)
        digest = h.hexdigest()
        self._files[ap] = [st.st_size, st.st_mtime_ns, digest]
        self._dirty = True
        return digest

    def tree(self, p: Path) -> str:
        """A file's digest, or a folder's: every file under it with its relative path."""
        p = Path(p)
        if not p.is_dir():
            return self.file(p)
        h = hashlib.sha256(b"dir\n")
        for f in sorted(q for q in p.rglob("*") if q.is_file()):
            h.update(f"{f.relative_to(p).as_posix()}\0{self.file(f)}\n".encode())
        return h.hexdigest()

    def map(self, yaml_path: Path) -> str:
        """The map YAML and the image it names."""
        import yaml

        h = hashlib.sha256(self.file(yaml_path).encode())
        try:
            doc = yaml.safe_load(Path(yaml_path).read_text(encoding="utf-8"))
            image = doc.get("image") if isinstance(doc, dict) else None
        except (OSError, ValueError, yaml.YAMLError):
            image = None
        if isinstance(image, str):
            img = Path(image) if Path(image).is_absolute() else Path(yaml_path).parent / image
            if img.is_file():
                h.update(self.file(img).encode())
        return h.hexdigest()

    def size(self, p: Path) -> int:
        p = Path(p)
        if p.is_dir():
            return sum(q.stat().st_size for q in p.rglob("*") if q.is_file())
        return p.stat().st_size if p.exists() else 0

    def save(self) -> None:
        if self.path is None or not self._dirty:
            return
        write_text_atomic(self.path, json.dumps({"version": 1, "files": self._files}) + "\n")
        self._dirty = False


def canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, default=str)


# --------------------------------------------------------------------------- cases


@dataclass(frozen=True)
class CaseSpec:
    """Everything a worker needs for one case (picklable, no open handles)."""

    name: str
    key: str
    log: str  # absolute path
    log_label: str
    params_name: str
    mode: str
    seed: int
    map_path: str
    tags_path: str | None
    filter_params: dict[str, Any]
    fusion_params: dict[str, Any]
    initial: InitialSpec
    topics: dict[str, str]
    ground_truth: str | None
    evaluate: dict[str, Any] = field(default_factory=dict)
    keep_run: bool = True  # return the run folder's files (batch) or only metrics (tune)
    log_size: int = 0
    base_frame: str | None = None  # the manifest's base_frame (replay --base-frame)


def _gt_key(entry: LogEntry, digests: DigestCache) -> Any:
    if entry.ground_truth is None:
        return "log-role"
    if entry.ground_truth_file is not None:
        return {"tum": digests.file(entry.ground_truth_file)}
    head, _, topic = entry.ground_truth.rpartition(":")
    if Path(head).resolve() == entry.log:
        return {"topic": topic}
    return {"log": digests.tree(Path(head)), "topic": topic}


# Fusion parameters that change only how fast a case runs, never its outputs: left out of the
# key, so that results computed before they existed (or with another value) stay valid.
_SPEED_ONLY = frozenset({"tag_detect_ahead"})


def case_key(entry: LogEntry, mode: str, filter_params: dict[str, Any],
             fusion_params: dict[str, Any], seed: int, initial: InitialSpec,
             evaluate: dict[str, Any], digests: DigestCache) -> str:
    parts = {
        "tagloc_version": __version__,
        "log": digests.tree(entry.log),
        "map": digests.map(entry.map_path),
        "tags": digests.file(entry.tags_path) if entry.tags_path and mode == "fused" else None,
        "ground_truth": _gt_key(entry, digests),
        "mode": mode,
        "params": filter_params,
        "fusion": {k: v for k, v in fusion_params.items() if k not in _SPEED_ONLY}
        if mode == "fused" else {},
        "seed": seed,
        "initial": initial.to_dict(),
        "topics": dict(sorted(entry.topics.items())),
        "evaluate": dict(sorted(evaluate.items())),
    }
    if entry.base_frame is not None:  # only when given: the keys of earlier results stay valid
        parts["base_frame"] = entry.base_frame
    return hashlib.sha256(canonical_json(parts).encode()).hexdigest()


def make_case(entry: LogEntry, pset: ParamSet, seed: int, evaluate: dict[str, Any],
              digests: DigestCache, *, filter_params: dict[str, Any] | None = None,
              fusion_params: dict[str, Any] | None = None, name: str | None = None,
              keep_run: bool = True) -> CaseSpec:
    fp = pset.filter_params if filter_params is None else filter_params
    tp = pset.fusion_params if fusion_params is None else fusion_params
    initial = pset.initial if pset.initial is not None else entry.initial
    key = case_key(entry, pset.mode, fp, tp, seed, initial, evaluate, digests)
    return CaseSpec(
        name=name or f"{entry.label}__{pset.name}__s{seed}", key=key, log=str(entry.log),
        log_label=entry.label, params_name=pset.name, mode=pset.mode, seed=seed,
        map_path=str(entry.map_path), tags_path=str(entry.tags_path) if entry.tags_path else None,
        filter_params=dict(fp), fusion_params=dict(tp), initial=initial,
        topics=dict(entry.topics), ground_truth=entry.ground_truth, evaluate=dict(evaluate),
        keep_run=keep_run, log_size=digests.size(entry.log), base_frame=entry.base_frame)


def expand_cases(manifest: Manifest, digests: DigestCache) -> list[CaseSpec]:
    """Every (log, parameter set, seed) of the manifest, in that nesting order."""
    out = []
    for entry in manifest.logs:
        for pset in manifest.sets.values():
            for seed in manifest.seeds:
                out.append(make_case(entry, pset, seed, manifest.evaluate, digests))
    return out


# --------------------------------------------------------------------------- the worker


def _num(v: Any) -> float | None:
    return float(v) if isinstance(v, int | float) and math.isfinite(v) else None


def run_case(spec: CaseSpec) -> dict[str, Any]:
    """Replay + evaluate one case (in a worker process); return metrics and the run's files."""
    import numpy as np

    from tagloc_cli.evaluation import evaluate_runs
    from tagloc_cli.replay import InitialPose, ReplayConfig, run_replay, write_run

    t0 = time.perf_counter()
    fp = spec.filter_params
    # No initial_cov in the manifest: the filter's initial_cov_* (the replay's own default).
    initial = InitialPose(spec.initial.kind, np.array(spec.initial.pose, dtype=np.float64),
                          spec.initial.cov_diag, source="manifest initial_pose",
                          cov_source="manifest initial_cov")
    config = ReplayConfig(
        log_path=Path(spec.log), map_path=Path(spec.map_path), mode=spec.mode,
        params=dict(fp), fusion=dict(spec.fusion_params),
        tags_path=Path(spec.tags_path) if spec.tags_path else None, seed=spec.seed,
        initial=initial, topics=dict(spec.topics), base_frame=spec.base_frame)
    result = run_replay(config)
    files: dict[str, bytes] = {}
    with tempfile.TemporaryDirectory(prefix="tagloc-case-") as tmp:
        run_dir = Path(tmp) / RUN_SUBDIR
        write_run(result, run_dir, dict(fp))
        ev = evaluate_runs([run_dir], ground_truth=spec.ground_truth, **spec.evaluate)
        if spec.keep_run:
            for f in sorted(run_dir.rglob("*")):
                if f.is_file():
                    files[f.relative_to(run_dir).as_posix()] = f.read_bytes()
    run = ev.runs[0]
    if run.evaluation is None:
        # evaluate judges a log without ground truth by the map alone; a case needs an error
        from tagloc_cli.errors import EvaluationError

        raise EvaluationError(f"log {spec.log!r} has no ground truth; a batch case needs one "
                              "(give the manifest entry ground_truth: a TUM file or LOG:/topic)")
    m = run.metrics
    # evaluate's own matching (the gap from the ground truth's rate unless the manifest sets
    # max_gap_s): the fraction of estimates it scored says whether the figure means anything
    a = run.evaluation.association
    matched = a.n_matched / a.n_estimates if a.n_estimates else None
    metrics = {
        "pos_mean": _num(m.position_m.mean), "pos_rmse": _num(m.position_m.rmse),
        "pos_max": _num(m.position_m.max), "yaw_mean": _num(m.yaw_rad.mean),
        "yaw_rmse": _num(m.yaw_rad.rmse), "converge_time_s": _num(m.converge_time_s),
        "lost_fraction": _num(m.lost_fraction), "n_updates": len(result.records),
        "matched_fraction": matched,
    }
    evaluation = run.to_dict()
    evaluation["path"] = RUN_SUBDIR
    return {
        "metrics": metrics, "evaluation": evaluation, "files": files,
        "warnings": list(result.counters.warnings) + list(ev.warnings),
        "replay_wall_s": result.wall_s, "wall_s": time.perf_counter() - t0,
    }


# --------------------------------------------------------------------------- results


def result_row(spec: CaseSpec, status: str, metrics: dict[str, Any] | None, wall_s: float,
               error: str = "") -> dict[str, Any]:
    row: dict[str, Any] = {
        "case": spec.name, "log": spec.log_label, "params": spec.params_name, "mode": spec.mode,
        "seed": spec.seed, "status": status, "wall_s": round(float(wall_s), 3), "key": spec.key,
        "error": error,
    }
    for k in METRIC_FIELDS:
        row[k] = (metrics or {}).get(k)
    return row


def case_record(spec: CaseSpec, row: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    return {
        "tagloc_version": __version__, "case": spec.name, "key": spec.key, "status": row["status"],
        "log": spec.log, "map": spec.map_path, "tags": spec.tags_path,
        "params_set": spec.params_name, "mode": spec.mode, "seed": spec.seed,
        "initial": spec.initial.to_dict(), "ground_truth": spec.ground_truth,
        "row": row, **extra,
    }


def write_case(results_dir: Path, spec: CaseSpec, row: dict[str, Any],
               value: dict[str, Any] | None, detail: str = "") -> Path:
    """``results_dir/<case>/`` with ``run/`` (when ok) and ``metrics.json``, atomically."""
    target = results_dir / spec.name
    with atomic_path(target, directory=True) as tmp:
        tmp.mkdir()
        extra: dict[str, Any] = {}
        if value is not None:
            for rel, data in value.get("files", {}).items():
                dest = tmp / RUN_SUBDIR / rel
                dest.parent.mkdir(parents=True, exist_ok=True)
                dest.write_bytes(data)
            extra = {"metrics": value.get("metrics"), "evaluation": value.get("evaluation"),
                     "warnings": value.get("warnings", [])}
        else:
            extra = {"error": row.get("error", ""), "detail": detail}
        (tmp / METRICS_FILE).write_text(
            json.dumps(case_record(spec, row, extra), indent=2, default=str) + "\n",
            encoding="utf-8")
    return target


def finished_row(results_dir: Path, spec: CaseSpec) -> dict[str, Any] | None:
    """The row of a case already finished (status ok) under the same key, else None."""
    p = results_dir / spec.name / METRICS_FILE
    if not p.is_file():
        return None
    try:
        rec = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(rec, dict) or rec.get("key") != spec.key or rec.get("status") != "ok":
        return None
    row = rec.get("row")
    if not isinstance(row, dict) or (spec.keep_run
                                     and not (results_dir / spec.name / RUN_SUBDIR).is_dir()):
        return None
    return {k: row.get(k) for k in ROW_FIELDS}


__all__ = [
    "METRICS_FILE", "MIN_MATCHED_FRACTION", "ROW_FIELDS", "CaseSpec", "DigestCache", "case_key", "expand_cases",
    "finished_row", "make_case", "result_row", "run_case", "write_case",
]
