"""Trajectory files: TUM (read by evo and most SLAM tools) and the run folder's trajectory.csv.

TUM rows are ``t x y z qx qy qz qw`` separated by blanks (commas are accepted too), ``t`` in
seconds, ``#`` comment lines and blank lines anywhere. Stamps are parsed from the text into
integer nanoseconds exactly (no float round trip), so a stamp written as ``12.000000001`` stays
distinct from ``12.0``.

Stamp order: every reader here **rejects** a stamp that does not increase (equal or smaller than
the row before) with an :class:`~tagloc_cli.errors.EvaluationError` naming the file and both line
numbers. Sorting silently would hide a broken recorder or two files concatenated; interpolating
across duplicate stamps has no meaning. (Ground truth taken from a log is sorted and
de-duplicated by the evaluation code instead, since log messages may legitimately arrive out of
header-stamp order.)

A NaN or infinite pose value is an error naming the file and line. Quaternions are normalised on
reading; a zero quaternion is an error.
"""

from __future__ import annotations

import csv
import io
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from decimal import Decimal, InvalidOperation
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tagloc_cli import geometry
from tagloc_cli.errors import EvaluationError
from tagloc_cli.io_utils import atomic_path

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

NS_PER_S = 1_000_000_000

#: Columns of the run folder's trajectory.csv, in order (see notes/RUNDIR.md).
RUN_CSV_COLUMNS: tuple[str, ...] = (
    "stamp_ns", "x_m", "y_m", "yaw_rad", "cov_xx", "cov_xy", "cov_yy", "cov_yawyaw",
    "n_particles", "n_eff", "reason", "n_tags", "tag_ids", "segment",
)
_RUN_CSV_REQUIRED = ("stamp_ns", "x_m", "y_m", "yaw_rad")


@dataclass(frozen=True)
class Trajectory:
    """Timed poses. ``poses`` is planar ``(N, 3)`` [x_m, y_m, yaw_rad]; ``positions`` (N, 3)
    and ``quats`` (N, 4, xyzw) keep the full 3D pose when the source had one (TUM, log)."""

    stamps_ns: I64
    poses: F64
    positions: F64 | None = None
    quats: F64 | None = None
    source: str = ""

    def __post_init__(self) -> None:
        n = self.stamps_ns.shape[0]
        if self.poses.shape != (n, 3):
            raise ValueError(f"poses shape {self.poses.shape} does not match {n} stamps")

    def __len__(self) -> int:
        return int(self.stamps_ns.shape[0])

    @property
    def stamps_s(self) -> F64:
        return self.stamps_ns.astype(np.float64) / NS_PER_S

    def time_range_s(self) -> tuple[float, float]:
        if len(self) == 0:
            return (math.nan, math.nan)
        return (int(self.stamps_ns[0]) / NS_PER_S, int(self.stamps_ns[-1]) / NS_PER_S)

    def full_positions(self) -> F64:
        """3D positions; z = 0 when the source was planar."""
        if self.positions is not None:
            return self.positions
        return np.column_stack([self.poses[:, :2], np.zeros(len(self))])

    def full_quats(self) -> F64:
        """Orientations as quaternions (xyzw); yaw-only when the source was planar."""
        if self.quats is not None:
            return self.quats
        return geometry.quat_from_yaw(self.poses[:, 2])

    @staticmethod
    def from_arrays(
        stamps_ns: ArrayLike, poses: ArrayLike, *, source: str = "",
        positions: ArrayLike | None = None, quats: ArrayLike | None = None,
    ) -> Trajectory:
        return Trajectory(
            stamps_ns=np.asarray(stamps_ns, dtype=np.int64).reshape(-1),
            poses=np.asarray(poses, dtype=np.float64).reshape(-1, 3),
            positions=None if positions is None else np.asarray(positions, np.float64),
            quats=None if quats is None else np.asarray(quats, np.float64),
            source=source,
        )


@dataclass(frozen=True)
class RunTable:
    """The run folder's trajectory.csv. Columns missing from the file get neutral defaults
    (NaN for numbers, 0 for counts, empty strings)."""

    trajectory: Trajectory
    cov: F64  # (N, 4): cov_xx, cov_xy, cov_yy, cov_yawyaw
    n_particles: I64
    n_eff: F64
    reason: list[str]
    n_tags: I64
    tag_ids: list[tuple[int, ...]]
    segment: list[str]
    columns: tuple[str, ...] = field(default=())

    @property
    def stamps_ns(self) -> I64:
        return self.trajectory.stamps_ns

    @property
    def poses(self) -> F64:
        return self.trajectory.poses


# --------------------------------------------------------------------------- stamps


def parse_stamp_ns(text: str) -> int:
    """Seconds as written (``"1700000000.123456789"``, ``"12"``, ``"1.5e3"``) to integer ns,
    exactly; more than 9 decimals are rounded half to even. Raises ValueError."""
    s = text.strip()
    head, dot, frac = s.partition(".")
    if (
        frac.isdigit() or (dot and frac == "")
    ) and (head.isdigit() or (head[:1] in "+-" and head[1:].isdigit())):
        neg = head.startswith("-")
        whole = int(head.lstrip("+-") or "0")
        if len(frac) <= 9:
            ns = whole * NS_PER_S + int(frac.ljust(9, "0") or "0")
        else:
            ns = int((Decimal(s.lstrip("+-")) * NS_PER_S).to_integral_value())
        return -ns if neg else ns
    if dot == "" and (s.isdigit() or (s[:1] in "+-" and s[1:].isdigit())):
        return int(s) * NS_PER_S
    try:
        d = Decimal(s)
    except InvalidOperation:
        raise ValueError(f"not a number: {text!r}") from None
    if not d.is_finite():
        raise ValueError(f"not a finite number: {text!r}")
    return int((d * NS_PER_S).to_integral_value())


def format_stamp_s(stamp_ns: int) -> str:
    """Integer ns to seconds with 9 decimals, exact (``-1`` -> ``"-0.000000001"``)."""
    stamp_ns = int(stamp_ns)
    sign = "-" if stamp_ns < 0 else ""
    sec, nsec = divmod(abs(stamp_ns), NS_PER_S)
    return f"{sign}{sec}.{nsec:09d}"


# --------------------------------------------------------------------------- TUM


_FIRST_TOKEN = re.compile(r"^[ \t]*([^\s#]\S*)", re.MULTILINE)


def _stamps_from_tokens(tokens: list[str]) -> I64:
    """Stamp texts to exact ns, vectorized for the usual ``digits[.digits]`` form."""
    a = np.array(tokens)
    head, _, frac = np.strings.partition(a, ".")
    simple = (
        np.strings.isdigit(head)
        & ((frac == "") | np.strings.isdigit(frac))
        & (np.strings.str_len(frac) <= 9)
        & (np.strings.str_len(head) <= 10)
    )
    if bool(np.all(simple)):
        whole = head.astype(np.int64)
        if bool(np.all(whole < 9_000_000_000)):  # stays inside int64 nanoseconds
            return whole * NS_PER_S + np.strings.ljust(frac, 9, "0").astype(np.int64)
    return np.fromiter((parse_stamp_ns(t) for t in tokens), dtype=np.int64, count=len(tokens))


def _data_lines(text: str) -> list[tuple[int, str]]:
    out = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if line and not line.startswith("#"):
            out.append((lineno, line))
    return out


def _split(line: str) -> list[str]:
    return line.replace(",", " ").split()


def _check_increasing(path: Path | str, stamps_ns: I64, linenos: Sequence[int]) -> None:
    if stamps_ns.shape[0] < 2:
        return
    bad = np.flatnonzero(np.diff(stamps_ns) <= 0)
    if bad.size:
        i = int(bad[0])
        raise EvaluationError(
            f"{str(path)!r} line {linenos[i + 1]}: stamp {format_stamp_s(int(stamps_ns[i + 1]))} s "
            f"is not after {format_stamp_s(int(stamps_ns[i]))} s on line {linenos[i]}; "
            "expected strictly increasing stamps"
        )


def _tum_row_error(path: Path | str, lineno: int, line: str) -> EvaluationError | None:
    """The error for one bad TUM row, or None when the row is fine."""
    tokens = _split(line)
    if len(tokens) != 8:
        shown = line if len(line) <= 60 else line[:57] + "..."
        return EvaluationError(
            f"{str(path)!r} line {lineno}: {len(tokens)} values in {shown!r}; "
            "expected 8 numbers 't x y z qx qy qz qw'"
        )
    try:
        parse_stamp_ns(tokens[0])
    except ValueError:
        return EvaluationError(
            f"{str(path)!r} line {lineno}: stamp {tokens[0]!r} is not a number; "
            "expected 8 numbers 't x y z qx qy qz qw'"
        )
    names = ("x", "y", "z", "qx", "qy", "qz", "qw")
    for name, tok in zip(names, tokens[1:], strict=True):
        try:
            v = float(tok)
        except ValueError:
            return EvaluationError(
                f"{str(path)!r} line {lineno}: {name} {tok!r} is not a number; "
                "expected 8 numbers 't x y z qx qy qz qw'"
            )
        if not math.isfinite(v):
            return EvaluationError(
                f"{str(path)!r} line {lineno}: {name} is {tok}; expected a finite number"
            )
    q = [float(t) for t in tokens[4:]]
    if sum(v * v for v in q) == 0.0:
        return EvaluationError(
            f"{str(path)!r} line {lineno}: quaternion is all zeros; expected a rotation"
        )
    return None


def _read_text(path: Path | str) -> str:
    """A trajectory file's text; a missing or unreadable file is an EvaluationError naming it."""
    p = Path(path)
    if not p.is_file():
        raise EvaluationError(f"trajectory file {str(path)!r} does not exist")
    try:
        return p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise EvaluationError(f"cannot read trajectory file {str(path)!r}: {exc}") from None


def read_tum(path: Path | str) -> Trajectory:
    """Read a TUM trajectory file. Raises EvaluationError naming the file and line on bad input."""
    text = _read_text(path)
    # Fast path: numpy parses the numbers in C and the stamps as text (exact ns); any failure
    # falls back to the row-by-row check, which finds the offending line for the message.
    body = text.replace(",", " ") if "," in text else text
    tokens = _FIRST_TOKEN.findall(body)
    if not tokens:
        raise EvaluationError(
            f"trajectory file {str(path)!r} has no data rows; expected lines 't x y z qx qy qz qw'"
        )
    try:
        data = np.loadtxt(io.StringIO(body), dtype=np.float64, comments="#", ndmin=2)
        if data.shape != (len(tokens), 8):
            raise ValueError("column count")
        stamps = _stamps_from_tokens(tokens)
        vals = data[:, 1:]
        if not np.all(np.isfinite(vals)):
            raise ValueError("non-finite")
        qn = np.linalg.norm(vals[:, 3:7], axis=1)
        if np.any(qn == 0.0):
            raise ValueError("zero quaternion")
    except (ValueError, OverflowError):
        for lineno, line in _data_lines(text):
            err = _tum_row_error(path, lineno, line)
            if err is not None:
                raise err from None
        raise EvaluationError(f"cannot parse trajectory file {str(path)!r}") from None
    if stamps.size > 1 and np.any(np.diff(stamps) <= 0):
        _check_increasing(path, stamps, [n for n, _ in _data_lines(text)])
    positions = vals[:, 0:3].copy()
    quats = vals[:, 3:7] / qn[:, None]
    yaw = geometry.yaw_from_quat(quats)
    poses = np.column_stack([positions[:, 0], positions[:, 1], yaw])
    return Trajectory(stamps, poses, positions=positions, quats=quats, source=str(path))


def format_tum(
    stamps_ns: ArrayLike, poses: ArrayLike, *, z_m: ArrayLike | None = None,
    quats: ArrayLike | None = None, header: str | None = None,
) -> str:
    """The text of a TUM file. ``quats`` (N, 4) overrides the yaw-only rotation from ``poses``."""
    st = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    ps = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    n = st.shape[0]
    if ps.shape[0] != n:
        raise ValueError(f"{n} stamps but {ps.shape[0]} poses")
    z = np.zeros(n) if z_m is None else np.broadcast_to(np.asarray(z_m, np.float64), (n,))
    q = geometry.quat_from_yaw(ps[:, 2]) if quats is None else np.asarray(quats, np.float64)
    parts: list[str] = []
    if header:
        parts.extend(f"# {h}" if not h.startswith("#") else h for h in header.splitlines())
    nums = np.column_stack([ps[:, 0], ps[:, 1], z, q])
    body = [
        format_stamp_s(int(t)) + " " + " ".join(f"{v:.9f}" for v in row)
        for t, row in zip(st.tolist(), nums.tolist(), strict=True)
    ]
    parts.extend(body)
    return "\n".join(parts) + "\n"


def write_tum(
    path: Path | str, stamps_ns: ArrayLike, poses: ArrayLike, *, z_m: ArrayLike | None = None,
    quats: ArrayLike | None = None, header: str | None = None,
) -> None:
    """Write a TUM file atomically (temporary name, then rename). ``t`` gets 9 decimals
    from the integer ns, the pose numbers 9 decimals (nm / nrad)."""
    text = format_tum(stamps_ns, poses, z_m=z_m, quats=quats, header=header)
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


# --------------------------------------------------------------------------- run CSV


def read_run_csv(path: Path | str) -> RunTable:
    """Read a run folder's trajectory.csv (header row, then one row per filter update)."""
    text = _read_text(path)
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
    _check_increasing(path, stamps, linenos)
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
    )


# --------------------------------------------------------------------------- bracketing


@dataclass(frozen=True)
class StampBracket:
    """Where each query stamp falls among increasing sample stamps (:func:`bracket_stamps`).

    All arrays are ``(Q,)``. ``lo`` is the last sample at or before the query (0 when there is
    none), ``hi`` the sample after it (``lo`` itself at the last sample); ``frac`` is the
    query's fraction of the way from ``lo`` to ``hi``, 0 for exact and invalid queries. Every
    query is exactly one of ``valid``, ``before``, ``after`` or ``in_gap``."""

    lo: I64
    hi: I64
    frac: F64
    exact: NDArray[np.bool_]
    valid: NDArray[np.bool_]
    before: NDArray[np.bool_]
    after: NDArray[np.bool_]
    in_gap: NDArray[np.bool_]


def bracket_stamps(sample_ns: ArrayLike, query_ns: ArrayLike, max_gap_ns: int) -> StampBracket:
    """The one rule for interpolating timed samples at query stamps: a query is valid when it
    equals a sample stamp, or when a sample exists on each side and those two are at most
    ``max_gap_ns`` apart. Before the first or after the last sample, or inside a longer gap,
    nothing is known (interpolating across a gap would invent the data there).

    Vectorised with ``np.searchsorted`` (no Python loop); the evaluation's association with
    ground truth and the tag survey's robot poses both use it."""
    g = np.asarray(sample_ns, dtype=np.int64).reshape(-1)
    t = np.asarray(query_ns, dtype=np.int64).reshape(-1)
    if g.size == 0:
        none = np.zeros(t.size, dtype=bool)
        zeros = np.zeros(t.size, dtype=np.int64)
        return StampBracket(zeros, zeros, np.zeros(t.size), none, none, ~none, none, none)
    # i: last sample at or before t (-1 when t is before all of them).
    i = np.searchsorted(g, t, side="right") - 1
    before = i < 0
    lo = np.clip(i, 0, g.size - 1)
    exact = ~before & (g[lo] == t)
    hi = np.minimum(lo + 1, g.size - 1)
    after = ~before & ~exact & (lo == g.size - 1)
    inside = ~before & ~exact & ~after
    gap = g[hi] - g[lo]
    bridged = inside & (gap <= max_gap_ns)
    valid = exact | bridged
    frac = np.where(exact | ~valid, 0.0, (t - g[lo]) / np.where(gap > 0, gap, 1).astype(np.float64))
    return StampBracket(lo, hi, frac, exact, valid, before, after, inside & ~bridged)


def sort_by_stamp(stamps_ns: ArrayLike, values: NDArray[np.float64]) -> tuple[I64, NDArray[np.float64]]:
    """Samples in stamp order, the first of equal stamps kept: messages may be recorded out of
    header-stamp order, and a burst of equal stamps is one sample (``values`` rows follow)."""
    st = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    order = np.argsort(st, kind="stable")
    st, vals = st[order], values[order]
    keep = np.concatenate([[True], np.diff(st) > 0])
    return st[keep], vals[keep]


def interpolate_planar(
    stamps_ns: I64, poses: F64, query_ns: I64, max_gap_ns: int
) -> tuple[NDArray[np.bool_], F64]:
    """Planar poses ``(N, 3)`` at ``query_ns``: ``(valid (Q,), poses (Q, 3))``, NaN where not
    valid (:func:`bracket_stamps`); linear x, y and shortest-arc yaw between the bracketing
    samples (:func:`tagloc_cli.geometry.se2_interpolate`)."""
    t = np.asarray(query_ns, dtype=np.int64)
    out = np.full((t.size, 3), np.nan)
    if np.asarray(stamps_ns).size == 0 or t.size == 0:
        return np.zeros(t.size, dtype=bool), out
    b = bracket_stamps(stamps_ns, t, max_gap_ns)
    out[b.valid] = geometry.se2_interpolate(poses[b.lo], poses[b.hi], b.frac)[b.valid]
    return b.valid, out
