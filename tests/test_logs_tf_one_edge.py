"""The TF pass reads a tf topic of one transform per message, always the same frames, as one edge at
once (tf_pass.one_edge_ros1): the same TF buffer as adding each message's transform, bit for bit,
and each message as before when the topic is not like that."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from tagloc_cli.logs import LogWriter, build, open_log, tf_pass, typestore_for

T0 = 1_700_000_000_000_000_000


def _bag(path: Path, *, second_child: str | None = None, static_child: str = "laser") -> Path:
    s, rng = typestore_for("ros1"), np.random.default_rng(11)
    with LogWriter(path, "ros1") as w:
        w.add_topic("/tf", "tf2_msgs/msg/TFMessage")
        w.add_topic("/tf_static", "tf2_msgs/msg/TFMessage")
        w.add_topic("/odom", "nav_msgs/msg/Odometry")
        parent = "map" if static_child.lstrip("/") == "base_link" else "base_link"
        for i in range(60):
            t = T0 + i * 33_000_000
            if i == 30:  # mid-log: where adding statics first and the edge at once would differ
                w.write("/tf_static", t, build.tf_message(s, [(t, parent, static_child, (0.1, 0.0, 0.2),
                                                              (0.0, 0.0, 0.0, 1.0))]))
            stamp = 0 if i == 7 else t - 40_000_000 if i == 20 else t  # unset, and one going back
            q = tuple(rng.normal(size=4) * 10.0 ** rng.uniform(-3, 3))
            child = second_child if second_child is not None and i % 2 else "base_link"
            w.write("/tf", t, build.tf_message(s, [(stamp, "odom", child, tuple(rng.normal(size=3) * 50.0), q)]))
            w.write("/odom", t, build.odometry(s, t, "odom", "base_link", (0.01 * i, 0.0, 0.0)))
    return path


def _read(path: Path, one_edge: bool, monkeypatch: pytest.MonkeyPatch) -> tuple[object, list[bytes], int]:
    calls: list[bool] = []
    real = tf_pass.one_edge_ros1

    def spy(msgs: list) -> object:
        out = real(msgs) if one_edge else None
        calls.append(out is not None)
        return out

    monkeypatch.setattr(tf_pass, "one_edge_ros1", spy)
    with open_log(path) as r:
        r.keep_for_events({"odom"})
        buf = r.tf_buffer()
        kept = r.kept_raw("/odom") or []
    monkeypatch.setattr(tf_pass, "one_edge_ros1", real)
    return buf, [bytes(k) for k in kept], sum(calls)


def _same_buffers(a: object, b: object) -> None:
    ea, eb = a._edges, b._edges  # type: ignore[attr-defined]
    assert ea.keys() == eb.keys() and a.reparented == b.reparented  # type: ignore[attr-defined]
    for c in ea:
        x, y = ea[c], eb[c]
        assert (x.parent, x.static, x.stamps, x._sorted) == (y.parent, y.static, y.stamps, y._sorted)
        assert len(x.mats) == len(y.mats)
        for m, n in zip(x.mats, y.mats, strict=True):
            assert m.dtype == n.dtype and m.shape == n.shape and m.tobytes() == n.tobytes()


def test_one_edge_gives_the_buffer_of_each_message_added(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = _bag(tmp_path / "log.bag")
    fast, kept_fast, used = _read(path, True, monkeypatch)
    slow, kept_slow, _ = _read(path, False, monkeypatch)
    assert used == 1  # the one-edge path was taken
    _same_buffers(fast, slow)
    assert kept_fast == kept_slow and len(kept_fast) == 60
    edge = fast._edges["base_link"]  # type: ignore[attr-defined]
    assert len(edge.stamps) == 60 and not edge._sorted and T0 + 7 * 33_000_000 in edge.stamps
    stamp = T0 + 30 * 33_000_000 + 5_000_000
    assert fast.lookup("odom", "laser", stamp).tobytes() == slow.lookup("odom", "laser", stamp).tobytes()


@pytest.mark.parametrize("case", ["two_children", "static_child", "static_child_slash"])
def test_other_tf_topics_are_read_message_by_message(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                    case: str) -> None:
    # frames that change between messages; the edge's child also on tf_static (order decides),
    # spelt alike or with a leading slash
    static = {"static_child": "base_link", "static_child_slash": "/base_link"}.get(case, "laser")
    path = _bag(tmp_path / "log.bag", second_child="base_footprint" if case == "two_children" else None,
                static_child=static)
    fast, _, _ = _read(path, True, monkeypatch)
    slow, _, _ = _read(path, False, monkeypatch)
    _same_buffers(fast, slow)
    assert len(fast._edges) == (3 if case == "two_children" else 1)  # type: ignore[attr-defined]


def _raw(child: str, q: tuple[float, ...]) -> bytes:
    s = typestore_for("ros1")
    raw = bytes(s.serialize_ros1(build.tf_message(s, [(T0, "odom", child, (1.0, 2.0, 3.0), (0, 0, 0, 1))]),
                                 "tf2_msgs/msg/TFMessage"))
    return raw[:-32] + struct.pack("<4d", *q)  # the quaternion as given (build normalizes it)


def test_an_unset_orientation_is_the_identity_as_per_message() -> None:
    from tagloc_cli.logs import events as ev
    from tagloc_cli.logs.fastmsg import tf_parser

    msgs = [("/tf", T0, _raw("base_link", q)) for q in [(0.0, 0.0, 0.0, 0.0), (1e-3, 2.0, -3e2, 0.5)]]
    got = tf_pass.one_edge_ros1(msgs)
    assert got is not None
    parse = tf_parser("ros1")
    want = ev.tf_matrices([r for m in msgs for r in parse(m[2]) or []])
    assert got[3].tobytes() == want.tobytes() and np.array_equal(got[3][0][:3, :3], np.eye(3))


def test_one_edge_refuses_what_the_per_message_parser_refuses() -> None:
    raw = _raw
    a = raw("base_link", (0.0, 0.0, 0.0, 1.0))
    assert tf_pass.one_edge_ros1([("/tf", T0, a), ("/tf", T0, a)]) is not None
    assert tf_pass.one_edge_ros1([("/tf", T0, a)]) is None  # not worth it
    assert tf_pass.one_edge_ros1([("/tf", T0, a), ("/tf", T0, raw("base_lin", (0.0, 0.0, 0.0, 1.0)))]) is None
    # the same length, other frames: refused by the frames' bytes
    assert tf_pass.one_edge_ros1([("/tf", T0, a), ("/tf", T0, raw("base_lonk", (0.0, 0.0, 0.0, 1.0)))]) is None
    assert tf_pass.one_edge_ros1([("/tf", T0, a), ("/tf", T0, a[:-8])]) is None
    assert tf_pass.one_edge_ros1([("/tf", T0, a), ("/tf", T0, raw("odom", (0.0, 0.0, 0.0, 1.0)))]) is None
    tiny = raw("base_link", (1e-200, 1e-200, 1e-200, 1e-200))  # its norm underflows
    assert tf_pass.one_edge_ros1([("/tf", T0, a), ("/tf", T0, tiny)]) is None
