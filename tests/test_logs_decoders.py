"""The reader's ROS1 decoders (only the ROS1 deserializer of each type, made with rosbags' own code
generator) give rosbags' messages, and refuse an incomplete definition as before."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rosbags.interfaces import Nodetype

from tagloc_cli.errors import LogError
from tagloc_cli.logs import LogWriter, build, open_log, typestore_for
from tagloc_cli.logs.formats.definitions import make_decoder, ros1_deserializers


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and a.tobytes() == b.tobytes()
    if isinstance(a, list | tuple):
        return type(a) is type(b) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if hasattr(a, "__dataclass_fields__"):
        return type(a) is type(b) and all(_same(getattr(a, f), getattr(b, f)) for f in a.__dataclass_fields__)
    return type(a) is type(b) and a == b


def _bag(path: Path) -> Path:
    s, t0 = typestore_for("ros1"), 1_700_000_000_000_000_000
    rng = np.random.default_rng(5)
    with LogWriter(path, "ros1") as w:
        w.add_topic("/cam/info", "sensor_msgs/msg/CameraInfo")
        w.add_topic("/cam/image", "sensor_msgs/msg/Image")
        w.add_topic("/odom", "nav_msgs/msg/Odometry")
        w.add_topic("/tf", "tf2_msgs/msg/TFMessage")
        for i in range(3):
            t = t0 + i * 100_000_000
            w.write("/cam/info", t, build.camera_info(s, t, "cam", 8, 6, np.diag([400.0 + i, 401.0, 1.0]),
                                                      rng.normal(size=5)))
            w.write("/cam/image", t, build.image(s, t, "cam", rng.integers(0, 255, (6, 8), dtype=np.uint8),
                                                 "mono8"))
            w.write("/odom", t, build.odometry(s, t, "odom", "base_link", (0.1 * i, 0.0, 0.2 * i)))
            w.write("/tf", t, build.tf_message(s, [(t, "odom", "base_link", (0.1 * i, 0.0, 0.0),
                                                    (0.0, 0.0, 0.1 * i, 1.0))]))
    return path


def test_ros1_decoders_give_rosbags_messages(tmp_path: Path) -> None:
    with open_log(_bag(tmp_path / "log.bag")) as r:
        store = r._src.store
        n = 0
        for topic, _t, raw in r._raw(list(r.topics), None, None):
            info = r.topics[topic]
            ours = make_decoder(store, info.msgtype, "ros1", topic)(raw)
            theirs = store.deserialize_ros1(bytes(raw), info.msgtype)  # rosbags' whole Msgdef
            assert _same(ours, theirs), topic
            n += 1
        assert n == 12
        # one deserializer per type and typestore, nested types included; none of rosbags' Msgdefs
        made = ros1_deserializers(store)._made
        assert {"sensor_msgs/msg/CameraInfo", "std_msgs/msg/Header", "sensor_msgs/msg/RegionOfInterest",
                "geometry_msgs/msg/TransformStamped"} <= set(made)
        assert ros1_deserializers(store) is ros1_deserializers(store)


def test_an_incomplete_definition_is_refused_when_its_decoder_is_made(tmp_path: Path) -> None:
    with open_log(_bag(tmp_path / "log.bag")) as r:
        store = r._src.store
        fields = store.fielddefs["sensor_msgs/msg/CameraInfo"]
        extra = ("extra", (Nodetype.NAME, "my_msgs/msg/Missing"))
        store.fielddefs["my_msgs/msg/Broken"] = (fields[0], [*fields[1], extra])
        store.types["my_msgs/msg/Broken"] = store.types["sensor_msgs/msg/CameraInfo"]
        with pytest.raises(LogError, match=r"definition of 'my_msgs/msg/Broken' is incomplete.*Missing"):
            make_decoder(store, "my_msgs/msg/Broken", "ros1", "t")
        with pytest.raises(LogError, match="incomplete"):  # and again: nothing half made is kept
            make_decoder(store, "my_msgs/msg/Broken", "ros1", "t")
        with pytest.raises(LogError, match="corrupt message"):
            make_decoder(store, "sensor_msgs/msg/CameraInfo", "ros1", "t")(b"\x00\x01")


def test_without_rosbags_generator_the_decoders_use_its_typestore(tmp_path: Path, monkeypatch) -> None:
    # a rosbags whose internals moved: the import fails, make_decoder falls back to get_msgdef
    from tagloc_cli.logs.formats import definitions

    monkeypatch.setattr(definitions, "_GENERATOR", False)
    with open_log(_bag(tmp_path / "log.bag")) as r:
        store = r._src.store
        for topic, _t, raw in r._raw(list(r.topics), None, None):
            info = r.topics[topic]
            ours = make_decoder(store, info.msgtype, "ros1", topic)(raw)
            assert _same(ours, store.deserialize_ros1(bytes(raw), info.msgtype)), topic
        assert store not in definitions._ROS1  # no deserializers of our own were made


def test_a_typestore_is_freed_with_its_decoders(tmp_path: Path) -> None:
    # one typestore per log opened: a batch worker must not keep every log's for good
    import gc
    import weakref

    from tagloc_cli.logs.formats import definitions

    with open_log(_bag(tmp_path / "log.bag")) as r:
        store = r._src.store
        decode = make_decoder(store, "sensor_msgs/msg/CameraInfo", "ros1", "t")
        assert store in definitions._ROS1
        gone = weakref.ref(store)
    del r, store, decode
    gc.collect()
    assert gone() is None
