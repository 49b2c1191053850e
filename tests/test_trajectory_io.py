from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tagloc_cli import geometry
from tagloc_cli.errors import EvaluationError
from tagloc_cli.trajectory.run_csv import read_run_csv
from tagloc_cli.trajectory.stamps import format_stamp_s, parse_stamp_ns
from tagloc_cli.trajectory.tum import read_tum, write_tum
from test_evaluation_support import write_run_csv


def test_parse_stamp_exact_nanoseconds():
    assert parse_stamp_ns("12") == 12_000_000_000
    assert parse_stamp_ns("12.5") == 12_500_000_000
    assert parse_stamp_ns("1700000000.123456789") == 1_700_000_000_123_456_789
    assert parse_stamp_ns("1700000000.000000001") == 1_700_000_000_000_000_001
    assert parse_stamp_ns("-0.5") == -500_000_000
    assert parse_stamp_ns("1.5e3") == 1_500_000_000_000
    assert parse_stamp_ns("0.0000000015") == 2  # half to even on the 10th decimal
    assert parse_stamp_ns("3.") == 3_000_000_000
    with pytest.raises(ValueError):
        parse_stamp_ns("abc")
    with pytest.raises(ValueError):
        parse_stamp_ns("nan")


@settings(max_examples=200, deadline=None)
@given(st.integers(min_value=-(10**18), max_value=10**19))
def test_stamp_text_round_trip(ns):
    assert parse_stamp_ns(format_stamp_s(ns)) == ns


def test_write_read_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    stamps = 1_700_000_000_000_000_000 + np.cumsum(rng.integers(1, 10**8, 50))
    poses = np.column_stack([rng.normal(0, 10, 50), rng.normal(0, 10, 50),
                             rng.uniform(-np.pi, np.pi, 50)])
    path = tmp_path / "t.tum"
    write_tum(path, stamps, poses, header="made by a test")
    assert [p.name for p in tmp_path.iterdir()] == ["t.tum"]  # no temporary left behind
    text = path.read_text()
    assert text.startswith("# made by a test\n")
    assert all(len(line.split()) == 8 for line in text.splitlines()[1:])
    traj = read_tum(path)
    np.testing.assert_array_equal(traj.stamps_ns, stamps)
    np.testing.assert_allclose(traj.poses[:, :2], poses[:, :2], atol=1e-9)
    np.testing.assert_allclose(geometry.wrap_angle(traj.poses[:, 2] - poses[:, 2]), 0, atol=1e-8)
    assert traj.quats is not None and traj.positions is not None
    np.testing.assert_allclose(np.linalg.norm(traj.quats, axis=1), 1.0)
    assert traj.source == str(path)


def test_comments_blank_lines_and_commas(tmp_path):
    p = tmp_path / "c.tum"
    p.write_text("# header\n\n1.0 1 2 0 0 0 0 1\n# mid comment\n2.0,3,4,0,0,0,1,0\n\n")
    traj = read_tum(p)
    np.testing.assert_array_equal(traj.stamps_ns, [1_000_000_000, 2_000_000_000])
    np.testing.assert_allclose(traj.poses, [[1, 2, 0], [3, 4, np.pi]])


def test_unnormalised_quaternion_is_normalised(tmp_path):
    p = tmp_path / "q.tum"
    p.write_text("1.0 0 0 0 0 0 2 2\n")
    traj = read_tum(p)
    np.testing.assert_allclose(traj.poses[0, 2], np.pi / 2)
    assert traj.quats is not None
    np.testing.assert_allclose(traj.quats[0], [0, 0, np.sqrt(0.5), np.sqrt(0.5)])


@pytest.mark.parametrize(
    ("row", "expect"),
    [
        ("3.0 1 2 0 0 0 1", "7 values"),
        ("3.0 1 2 0 0 0 0 1 9", "9 values"),
        ("3.0 1 two 0 0 0 0 1", "y 'two' is not a number"),
        ("x3.0 1 2 0 0 0 0 1", "stamp 'x3.0' is not a number"),
        ("3.0 1 nan 0 0 0 0 1", "y is nan"),
        ("3.0 inf 2 0 0 0 0 1", "x is inf"),
        ("3.0 1 2 0 0 0 0 0", "quaternion is all zeros"),
    ],
)
def test_bad_row_names_file_and_line(tmp_path, row, expect):
    p = tmp_path / "bad.tum"
    p.write_text("# comment\n1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 0 1\n" + row + "\n")
    with pytest.raises(EvaluationError) as e:
        read_tum(p)
    msg = str(e.value)
    assert "bad.tum" in msg and "line 4" in msg and expect in msg
    assert "\n" not in msg
    if "values" in expect:
        assert "8 numbers" in msg


def test_non_increasing_stamps_rejected(tmp_path):
    p = tmp_path / "order.tum"
    p.write_text("1.0 0 0 0 0 0 0 1\n\n2.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 0 1\n")
    with pytest.raises(EvaluationError, match=r"line 4.*not after.*line 3"):
        read_tum(p)
    p.write_text("2.0 0 0 0 0 0 0 1\n1.5 0 0 0 0 0 0 1\n")
    with pytest.raises(EvaluationError, match="line 2"):
        read_tum(p)


def test_missing_and_empty_files(tmp_path):
    with pytest.raises(EvaluationError, match="does not exist"):
        read_tum(tmp_path / "nope.tum")
    (tmp_path / "empty.tum").write_text("# only a comment\n")
    with pytest.raises(EvaluationError, match="no data rows"):
        read_tum(tmp_path / "empty.tum")


def test_run_csv_round_trip(tmp_path):
    stamps = np.array([10, 20, 30], dtype=np.int64) * 10**8
    poses = np.array([[0.0, 0.0, 0.1], [1.0, 0.5, 3.0], [2.0, 1.0, -3.0]])
    p = tmp_path / "trajectory.csv"
    write_run_csv(p, stamps, poses, n_tags=np.array([0, 2, 1]), segment=["", "tags", "tags"])
    table = read_run_csv(p)
    np.testing.assert_array_equal(table.stamps_ns, stamps)
    np.testing.assert_array_equal(table.poses, poses)
    assert table.tag_ids == [(), (3, 4), (3,)]
    np.testing.assert_array_equal(table.n_tags, [0, 2, 1])
    assert table.segment == ["", "tags", "tags"]
    assert table.reason == ["gate"] * 3
    np.testing.assert_allclose(table.n_eff, 250.5)


def test_run_csv_minimal_columns(tmp_path):
    p = tmp_path / "t.csv"
    p.write_text("stamp_ns,x_m,y_m,yaw_rad\n5,1,2,0.5\n6,1,2,0.5\n")
    table = read_run_csv(p)
    assert table.segment == ["", ""]
    np.testing.assert_array_equal(table.n_tags, [0, 0])


@pytest.mark.parametrize(
    ("body", "expect"),
    [
        ("stamp_ns,x_m,yaw_rad\n1,2,3\n", "missing column(s) ['y_m']"),
        ("stamp_ns,x_m,y_m,yaw_rad\n1,2,3,0\n2,nan,3,0\n", "line 3: x_m is nan"),
        ("stamp_ns,x_m,y_m,yaw_rad\n1,2,3,0\n2,,3,0\n", "line 3: x_m is empty"),
        ("stamp_ns,x_m,y_m,yaw_rad\n1,2,3,0\n2,3,0\n", "line 3: 3 fields; expected 4"),
        ("stamp_ns,x_m,y_m,yaw_rad\n1.5,2,3,0\n", "line 2: stamp_ns '1.5'"),
        ("stamp_ns,x_m,y_m,yaw_rad\n1,a,3,0\n", "line 2: x_m 'a' is not a number"),
        ("stamp_ns,x_m,y_m,yaw_rad\n2,2,3,0\n1,2,3,0\n", "line 3"),
    ],
)
def test_run_csv_bad_input(tmp_path, body, expect):
    p = tmp_path / "trajectory.csv"
    p.write_text(body)
    with pytest.raises(EvaluationError) as e:
        read_run_csv(p)
    assert expect in str(e.value) and "trajectory.csv" in str(e.value)


def test_unusual_stamp_forms_take_the_exact_slow_path(tmp_path):
    p = tmp_path / "forms.tum"
    p.write_text("1 0 0 0 0 0 0 1\n1.5 0 0 0 0 0 0 1\n2e0 0 0 0 0 0 0 1\n"
                 "2.0000000016 0 0 0 0 0 0 1\n9100000000.000000001 0 0 0 0 0 0 1\n")
    traj = read_tum(p)
    np.testing.assert_array_equal(
        traj.stamps_ns,
        [1_000_000_000, 1_500_000_000, 2_000_000_000, 2_000_000_002, 9_100_000_000_000_000_001],
    )
    # The usual form with ten-digit seconds stays exact on the fast path.
    p.write_text("1700000000.000000001 0 0 0 0 0 0 1\n1700000000.000000002 0 0 0 0 0 0 1\n")
    np.testing.assert_array_equal(read_tum(p).stamps_ns,
                                  [1_700_000_000_000_000_001, 1_700_000_000_000_000_002])
