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

The modules, one concern each: :mod:`~tagloc_cli.trajectory.stamps` (seconds as written <-> integer
ns), :mod:`~tagloc_cli.trajectory.types` (:class:`Trajectory`, :class:`RunTable`),
:mod:`~tagloc_cli.trajectory.reading` (what both readers share), :mod:`~tagloc_cli.trajectory.tum`
and :mod:`~tagloc_cli.trajectory.run_csv` (the two file formats), and
:mod:`~tagloc_cli.trajectory.interpolation` (timed samples at query stamps). The names below stay
importable from ``tagloc_cli.trajectory`` as before.
"""

from tagloc_cli.trajectory.interpolation import StampBracket, bracket_stamps, interpolate_planar, sort_by_stamp
from tagloc_cli.trajectory.run_csv import RUN_CSV_COLUMNS, read_run_csv
from tagloc_cli.trajectory.stamps import NS_PER_S, format_stamp_s, parse_stamp_ns
from tagloc_cli.trajectory.tum import format_tum, read_tum, write_tum
from tagloc_cli.trajectory.types import RunTable, Trajectory

__all__ = [
    "NS_PER_S", "RUN_CSV_COLUMNS", "RunTable", "StampBracket", "Trajectory", "bracket_stamps",
    "format_stamp_s", "format_tum", "interpolate_planar", "parse_stamp_ns", "read_run_csv",
    "read_tum", "sort_by_stamp", "write_tum",
]
