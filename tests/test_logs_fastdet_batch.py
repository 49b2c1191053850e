"""The batch parser of a kept ROS1 apriltag_ros detections topic against the message-by-message
parser (itself checked against rosbags in test_tags_batch): the same fields, to the bit, on
messages made here byte by byte, odd ones included."""

from __future__ import annotations

import struct

import numpy as np

from tagloc_cli.logs.fastdet import (
    ros1_detections_batch_parser,
    ros1_detections_parser,
)


def _message(rng: np.random.Generator, stamp_s: int, quats: list[tuple[float, ...]]) -> bytes:
    """An AprilTagDetectionArray in ROS1 bytes: one tag per quaternion, with 0-2 ids and 0-1 sizes."""
    frame = b"cam_optical"[: int(rng.integers(0, 12))]
    out = [struct.pack("<IiII", 7, stamp_s, 1234, len(frame)), frame, struct.pack("<I", len(quats))]
    for q in quats:
        ids = [int(v) for v in rng.integers(0, 40, int(rng.integers(0, 3)))]
        sizes = [float(v) for v in rng.uniform(0.05, 0.3, int(rng.integers(0, 2)))]
        pose_frame = b"cam"
        out += [struct.pack(f"<I{len(ids)}i", len(ids), *ids), struct.pack(f"<I{len(sizes)}d", len(sizes), *sizes),
                struct.pack("<IiII", 1, stamp_s, 0, len(pose_frame)), pose_frame,
                struct.pack("<7d", *rng.uniform(-3.0, 3.0, 3), *q), rng.normal(size=36).astype("<f8").tobytes()]
    return b"".join(out)


def _same(a, b) -> bool:
    if a is None or b is None:
        return a is b
    (sa, ea), (sb, eb) = a, b
    if (sa, ea.stamp_ns, ea.topic, ea.frame_id, ea.msgtype, len(ea.tags)) != (
            sb, eb.stamp_ns, eb.topic, eb.frame_id, eb.msgtype, len(eb.tags)):
        return False
    for x, y in zip(ea.tags, eb.tags, strict=True):
        if (x.id, x.family, x.corners_px, x.hamming, x.ids, repr(x.decision_margin), repr(x.size_m)) != (
                y.id, y.family, y.corners_px, y.hamming, y.ids, repr(y.decision_margin), repr(y.size_m)):
            return False
        for u, v in ((x.T_cam_tag, y.T_cam_tag), (x.cov, y.cov)):
            if (u.tobytes(), u.shape, u.dtype, u.flags.owndata, u.flags.writeable) != (
                    v.tobytes(), v.shape, v.dtype, v.flags.owndata, v.flags.writeable):
                return False
    return True


def test_the_batch_parser_gives_each_messages_fields():
    rng = np.random.default_rng(5)
    one, many = ros1_detections_parser("/det"), ros1_detections_batch_parser("/det")
    raws = []
    for k in range(300):
        quats = [tuple(rng.normal(size=4) * 10.0 ** rng.uniform(-5, 5)) for _ in range(int(rng.integers(0, 4)))]
        kind = k % 10
        if kind == 1 and quats:
            quats[0] = (0.0, 0.0, 0.0, 0.0)  # unset orientation: the identity
        elif kind == 2 and quats:
            quats[-1] = (1e-200, 0.0, -1e-200, 0.0)  # zero length, not zero: the message refused
        elif kind == 3 and quats:
            quats[0] = (0.0, -0.0, 0.0, 1.0)
        raw = _message(rng, 1_700_000_000 + k, quats)
        if kind == 4:
            raw = raw[:-9]  # cut short: not the layout
        elif kind == 5:
            raw = raw + bytes(8)  # bytes beyond it
        raws.append(memoryview(raw) if kind == 6 else raw)
    want = [one(raw) for raw in raws]
    got = many(raws)
    assert len(got) == len(want)
    assert all(_same(a, b) for a, b in zip(got, want, strict=True))
    assert sum(w is None for w in want) > 30 and sum(w is not None and len(w[1].tags) > 1 for w in want) > 30
    assert many([]) == [] and many([raws[4], raws[14]]) == [None, None]  # nothing to batch
