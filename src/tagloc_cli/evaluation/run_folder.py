"""A run folder as ``tagloc replay --out`` wrote it (or a bare TUM estimate): :func:`load_run` reads
the estimate, run.json and odometry.tum into a :class:`RunData`; :func:`resolve_near` finds the
files run.json names.

The estimate's poses come from trajectory.tum when the folder has it: 9 decimals, the very numbers
evo reads from it, where trajectory.csv rounds them to 6 (a 1e-6 difference from evo's APE). The
CSV still gives the per-update columns (segment, tags, covariance, ...), row by row: both files
have one row per filter update with the same stamps. When they disagree (a file edited by hand),
the CSV is used alone, with a warning."""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from tagloc_cli.errors import EvaluationError
from tagloc_cli.trajectory.run_csv import read_run_csv
from tagloc_cli.trajectory.tum import read_tum
from tagloc_cli.trajectory.types import RunTable, Trajectory


@dataclass
class RunData:
    path: Path
    name: str
    estimate: Trajectory
    table: RunTable | None
    run_json: dict[str, Any] | None
    odometry: Trajectory | None
    warnings: list[str] = field(default_factory=list)


def load_run(path: str | Path) -> RunData:
    """Read a run folder (or a bare TUM estimate file)."""
    p = Path(path)
    if not p.exists():
        raise EvaluationError(f"run folder {str(path)!r} does not exist")
    if p.is_file():
        return RunData(p, p.stem, read_tum(p), None, None, None)
    csv_path = p / "trajectory.csv"
    tum_path = p / "trajectory.tum"
    table: RunTable | None = None
    warnings: list[str] = []
    if csv_path.is_file():
        table = read_run_csv(csv_path)
        estimate = table.trajectory
        if tum_path.is_file():
            tum = read_tum(tum_path)
            if np.array_equal(tum.stamps_ns, table.stamps_ns):
                table = replace(table, trajectory=tum)
                estimate = tum
            else:
                warnings.append(
                    f"{str(tum_path)!r} and {str(csv_path)!r} have different stamps "
                    f"({len(tum)} and {len(table.trajectory)} rows); poses read from the CSV "
                    "(6 decimals)"
                )
    elif tum_path.is_file():
        estimate = read_tum(tum_path)
    else:
        raise EvaluationError(
            f"run folder {str(path)!r} has no trajectory.csv or trajectory.tum; "
            "expected a folder written by 'tagloc replay --out'"
        )
    run_json: dict[str, Any] | None = None
    rj = p / "run.json"
    if rj.is_file():
        try:
            loaded = json.loads(rj.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise EvaluationError(f"{str(rj)!r} is not valid JSON: {exc}") from None
        if not isinstance(loaded, dict):
            raise EvaluationError(f"{str(rj)!r}: expected a JSON object")
        run_json = loaded
    odometry: Trajectory | None = None
    odo = p / "odometry.tum"
    if odo.is_file():
        try:
            odometry = read_tum(odo)
        except EvaluationError as exc:
            warnings.append(f"odometry not drawn: {exc}")
    return RunData(p, p.name or str(p), estimate, table, run_json, odometry, warnings)


def resolve_near(run_dir: Path, value: Any, *candidates: Any) -> Path | None:
    """An existing path: absolute / relative to the working folder / relative to the run folder."""
    for v in (*candidates, value):
        if not v:
            continue
        q = Path(str(v))
        if q.exists():
            return q
        if not q.is_absolute() and (run_dir / q).exists():
            return run_dir / q
    return None
