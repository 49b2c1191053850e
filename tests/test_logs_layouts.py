"""logs/std_layouts.py (the byte parsers' reference layouts) is the default typestores' own.

Run as a script to regenerate the module: ``python tests/test_logs_layouts.py``.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from rosbags.interfaces import Nodetype

from tagloc_cli.logs import std_layouts
from tagloc_cli.logs.fastdet import CDR_DETECTION_NAMES, DETECTION_NAMES
from tagloc_cli.logs.fastmsg import ODOM_NAMES, TF_NAMES, standard_layout
from tagloc_cli.logs.fastscan import SCAN_NAMES
from tagloc_cli.logs.typestores import ros1_typestore, ros2_typestore

NAMES = sorted(set(TF_NAMES + ODOM_NAMES + SCAN_NAMES + DETECTION_NAMES + CDR_DETECTION_NAMES))
MODULE = Path(std_layouts.__file__)


def _r(x: Any) -> str:
    if isinstance(x, Nodetype):
        return f"T.{x.name}"
    if isinstance(x, tuple):
        return "(" + ", ".join(_r(e) for e in x) + ("," if len(x) == 1 else "") + ")"
    if isinstance(x, list):
        return "[" + ", ".join(_r(e) for e in x) + "]"
    return repr(x)


def render() -> str:
    """The module's text, from the default typestores."""
    text = MODULE.read_text()
    out = [text[: text.index("ROS1: dict")].rstrip("\n") + "\n"]
    for var, store in (("ROS1", ros1_typestore()), ("CDR", ros2_typestore())):
        out.append(f"{var}: dict[str, Fields] = {{")
        for n in NAMES:
            if n in store.fielddefs:
                out.append(f"    {n!r}: [")
                out.extend(f"        {_r(f)}," for f in store.fielddefs[n][1])
                out.append("    ],")
        out.append("}")
        out.append("")
    return "\n".join(out)


def test_layouts_are_the_default_typestores() -> None:
    for table, store in ((std_layouts.ROS1, ros1_typestore()), (std_layouts.CDR, ros2_typestore())):
        expected = {n: list(store.fielddefs[n][1]) for n in NAMES if n in store.fielddefs}
        assert table == expected
    # ROS1's header has seq, CDR's not: the two tables are not the same
    assert std_layouts.ROS1["std_msgs/msg/Header"] != std_layouts.CDR["std_msgs/msg/Header"]
    assert MODULE.read_text() == render()


def test_standard_layout_against_the_tables() -> None:
    assert standard_layout(ros1_typestore(), "ros1", ODOM_NAMES)
    assert standard_layout(ros2_typestore(), "cdr", TF_NAMES)
    # a ROS1 header where CDR is expected, a type the CDR table lacks, an unknown encoding
    assert not standard_layout(ros1_typestore(), "cdr", SCAN_NAMES)
    assert not standard_layout(ros1_typestore(), "cdr", ("apriltag_ros/msg/AprilTagDetection",))
    assert not standard_layout(ros1_typestore(), "json", TF_NAMES)


def test_default_typestore_built_only_for_missing_definitions(tmp_path: Path, monkeypatch: Any) -> None:
    """A log with every definition reads without the default typestore; one without any is
    completed from it (and still gets the fast parsers' events)."""
    import tagloc_cli.logs.formats.rosbags_source as rs
    from tagloc_cli.logs import open_log

    sys.path.insert(0, str(Path(__file__).parent))
    from logbuild import _strip_definitions, write_log

    built: list[str] = []
    for name, real in (("ros1_typestore", ros1_typestore), ("ros2_typestore", ros2_typestore)):
        monkeypatch.setattr(rs, name, lambda name=name, real=real: (built.append(name), real())[1])
    bag = write_log(tmp_path / "log.bag", "ros1")
    with open_log(bag) as r:
        full = [(type(e).__name__, e.stamp_ns) for e in r.events({"scan", "odom"})]
    assert built == [] and len(full) > 0
    bare = write_log(tmp_path / "bare", "ros2-sqlite3")
    _strip_definitions(bare)
    with open_log(bare) as r:
        stripped = [(type(e).__name__, e.stamp_ns) for e in r.events({"scan", "odom"})]
    assert built == ["ros2_typestore"]
    assert stripped == full


if __name__ == "__main__":
    MODULE.write_text(render())
    sys.exit(0)
