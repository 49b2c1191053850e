"""The run folder's trajectory.csv (one row per filter update; columns in :data:`RUN_CSV_COLUMNS`): read."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from tagloc_cli import geometry
from tagloc_cli.errors import EvaluationError
from tagloc_cli.trajectory.reading import check_increasing, read_text
from tagloc_cli.trajectory.types import RunTable, Trajectory

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

#: Columns of the run folder's trajectory.csv, in order (see notes/RUNDIR.md).
RUN_CSV_COLUMNS: tuple[str, ...] = (
    "stamp_ns", "x_m", "y_m", "yaw_rad", "cov_xx", "cov_xy", "cov_yy", "cov_yawyaw",
    "n_particles", "n_eff", "reason", "n_tags", "tag_ids", "segment", "w_fast_w_slow",
)
_RUN_CSV_REQUIRED = ("stamp_ns", "x_m", "y_m", "yaw_rad")


def read_run_csv(path: Path | str) -> RunTable:
    """Read a run folder's trajectory.csv (header row, then one row per filter update)."""
    text = read_text(path)
    reader = csv.reader(io.StringIO(text))
    try:
        header = [h.strip() for h in next(reader)]
    except StopIteration:
        raise EvaluationError(
            f"{str(path)!r} is empty; expected a header row {','.join(RUN_CSV_COLUMNS)}"
        ) from None
    missing = [c for c in _RUN_CSV_REQUIRED if c not in header]
    if missing:
        raise EvaluationError(
            f"{str(path)!r} line 1: missing column(s) {missing}; found {header}; "
            f"expected at least {list(_RUN_CSV_REQUIRED)}"
        )
    col = {name: i for i, name in enumerate(header)}
    rows: list[list[str]] = []
    linenos: list[int] = []
    for row in reader:
        if not row or all(not c.strip() for c in row):
            continue
        lineno = reader.line_num
        if len(row) != len(header):
            raise EvaluationError(
                f"{str(path)!r} line {lineno}: {len(row)} fields; expected {len(header)} "
                f"({','.join(header)})"
            )
        rows.append(row)
        linenos.append(lineno)
    n = len(rows)
    if n == 0:
        raise EvaluationError(f"{str(path)!r} has a header but no data rows")

    columns = list(zip(*rows, strict=True))  # transposed once (C speed)

    def column(name: str) -> list[str] | None:
        i = col.get(name)
        return None if i is None else [v.strip() for v in columns[i]]

    def raw(name: str) -> NDArray[np.str_] | None:
        i = col.get(name)
        return None if i is None else np.strings.strip(np.array(columns[i], dtype=str))

    def as_int(name: str, default: int) -> I64:
        vals = raw(name)
        if vals is None:
            return np.full(n, default, dtype=np.int64)
        vals = np.where(vals == "", str(default), vals)
        try:
            return vals.astype(np.int64)
        except (ValueError, OverflowError):
            for k, v in enumerate(vals.tolist()):
                try:
                    int(v)
                except ValueError:
                    raise EvaluationError(
                        f"{str(path)!r} line {linenos[k]}: {name} {v!r} is not an integer"
                    ) from None
            raise

    def as_float(name: str, *, required: bool) -> F64:
        vals = raw(name)
        if vals is None:
            return np.full(n, np.nan)
        empty = vals == ""
        try:
            arr = np.where(empty, "nan", vals).astype(np.float64)
        except ValueError:
            for k, v in enumerate(vals.tolist()):
                try:
                    float(v or "nan")
                except ValueError:
                    raise EvaluationError(
                        f"{str(path)!r} line {linenos[k]}: {name} {v!r} is not a number"
                    ) from None
            raise
        if required and not np.all(np.isfinite(arr)):
            k = int(np.flatnonzero(~np.isfinite(arr))[0])
            raise EvaluationError(
                f"{str(path)!r} line {linenos[k]}: {name} is {str(vals[k]) or 'empty'}; "
                "expected a finite number"
            )
        return arr

    stamp_vals = raw("stamp_ns")
    assert stamp_vals is not None
    try:
        if not bool(np.all(np.strings.isdigit(np.strings.lstrip(stamp_vals, "-")))):
            raise ValueError("not an integer")
        stamps = stamp_vals.astype(np.int64)
    except (ValueError, OverflowError):
        for k, v in enumerate(stamp_vals.tolist()):
            try:
                ok = v.strip("-+").isdigit() and abs(int(v)) < 2**63
            except ValueError:
                ok = False
            if not ok:
                raise EvaluationError(
                    f"{str(path)!r} line {linenos[k]}: stamp_ns {v!r} is not an integer (ns)"
                ) from None
        raise
    check_increasing(path, stamps, linenos)
    poses = np.column_stack(
        [as_float("x_m", required=True), as_float("y_m", required=True),
         as_float("yaw_rad", required=True)]
    )
    # Only out-of-range yaws are wrapped: wrap_angle's mod would perturb the last bit of others.
    yaw = poses[:, 2]
    poses[:, 2] = np.where((yaw > -np.pi) & (yaw <= np.pi), yaw, geometry.wrap_angle(yaw))
    cov = np.column_stack(
        [as_float(c, required=False) for c in ("cov_xx", "cov_xy", "cov_yy", "cov_yawyaw")]
    )
    tag_col = column("tag_ids")
    tag_ids: list[tuple[int, ...]] = []
    if tag_col is None:
        tag_ids = [()] * n
    else:
        for k, v in enumerate(tag_col):
            if not v:
                tag_ids.append(())
                continue
            try:
                tag_ids.append(tuple(int(t) for t in v.split(";") if t.strip()))
            except ValueError:
                raise EvaluationError(
                    f"{str(path)!r} line {linenos[k]}: tag_ids {v!r}; expected ';'-joined ints"
                ) from None
    n_tags_col = column("n_tags")
    n_tags = (
        as_int("n_tags", 0) if n_tags_col is not None
        else np.array([len(t) for t in tag_ids], dtype=np.int64)
    )
    traj = Trajectory(stamps, poses, source=str(path))
    return RunTable(
        trajectory=traj,
        cov=cov,
        n_particles=as_int("n_particles", 0),
        n_eff=as_float("n_eff", required=False),
        reason=column("reason") or [""] * n,
        n_tags=n_tags,
        tag_ids=tag_ids,
        segment=column("segment") or [""] * n,
        columns=tuple(header),
        w_fast_w_slow=as_float("w_fast_w_slow", required=False) if "w_fast_w_slow" in col else None,
    )
