"""TUM trajectory files (read by evo and most SLAM tools): read, format, write.

Rows are ``t x y z qx qy qz qw`` separated by blanks (commas are accepted too), ``t`` in seconds,
``#`` comment lines and blank lines anywhere. A NaN or infinite pose value is an error naming the
file and line. Quaternions are normalised on reading; a zero quaternion is an error.
"""

from __future__ import annotations

import io
import math
import re
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tagloc_cli import geometry
from tagloc_cli.errors import EvaluationError
from tagloc_cli.io_utils import atomic_path
from tagloc_cli.trajectory.reading import check_increasing, read_text
from tagloc_cli.trajectory.stamps import NS_PER_S, format_stamp_s, parse_stamp_ns
from tagloc_cli.trajectory.types import Trajectory

I64 = NDArray[np.int64]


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


def read_tum(path: Path | str) -> Trajectory:
    """Read a TUM trajectory file. Raises EvaluationError naming the file and line on bad input."""
    text = read_text(path)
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
        check_increasing(path, stamps, [n for n, _ in _data_lines(text)])
    positions = vals[:, 0:3].copy()
    quats = vals[:, 3:7] / qn[:, None]
    yaw = geometry.yaw_from_quat(quats)
    poses = np.column_stack([positions[:, 0], positions[:, 1], yaw])
    return Trajectory(stamps, poses, positions=positions, quats=quats, source=str(path))


def format_tum(
    stamps_ns: ArrayLike, poses: ArrayLike, *, z_m: ArrayLike | None = None,
    quats: ArrayLike | None = None, header: str | None = None, decimals: int = 9,
) -> str:
    """The text of a TUM file. ``quats`` (N, 4) overrides the yaw-only rotation from ``poses``;
    ``decimals`` of the pose numbers (the stamp always has 9: exact ns)."""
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
        format_stamp_s(int(t)) + " " + " ".join(f"{v:.{decimals}f}" for v in row)
        for t, row in zip(st.tolist(), nums.tolist(), strict=True)
    ]
    parts.extend(body)
    return "\n".join(parts) + "\n"


def write_tum(
    path: Path | str, stamps_ns: ArrayLike, poses: ArrayLike, *, z_m: ArrayLike | None = None,
    quats: ArrayLike | None = None, header: str | None = None, decimals: int = 9,
) -> None:
    """Write a TUM file atomically (temporary name, then rename). ``t`` gets 9 decimals
    from the integer ns, the pose numbers ``decimals`` (default 9: nm / nrad)."""
    text = format_tum(stamps_ns, poses, z_m=z_m, quats=quats, header=header, decimals=decimals)
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
