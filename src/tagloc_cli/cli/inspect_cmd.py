"""``tagloc inspect LOG``: what a log holds for localization (like ``ros2 bag info``)."""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from tagloc_cli.cli.common import out, print_warning, user_errors

HELP = (
    "Show a log's topics (type, count, rate, stamps, frames), the topics chosen for each role "
    "(scan, odom, image, camera_info, tf, tf_static, ground_truth), the TF tree, the camera "
    "and laser, and what is missing for replay, tag fusion and evaluation.\n\n"
    "Reads ROS1 .bag, rosbag2 folders (sqlite3 or mcap) and .mcap files."
)


def register(app: typer.Typer) -> None:
    app.command("inspect", help=HELP)(inspect)


def _sec(ns: int | None) -> str:
    return "-" if ns is None else f"{ns / 1e9:.3f}"


def inspect(
    log: Annotated[Path, typer.Argument(help="ROS1 .bag, rosbag2 folder or .mcap file.")],
    json_out: Annotated[bool, typer.Option("--json", help="Print the result as JSON on stdout.")] = False,
    scan_topic: Annotated[
        str | None, typer.Option("--scan-topic", help="LaserScan topic (default: detected).")
    ] = None,
    odom_topic: Annotated[
        str | None, typer.Option("--odom-topic", help="Odometry topic (default: detected).")
    ] = None,
    image_topic: Annotated[
        str | None,
        typer.Option("--image-topic", help="Image or CompressedImage topic (default: detected)."),
    ] = None,
    camera_info_topic: Annotated[
        str | None,
        typer.Option("--camera-info-topic", help="CameraInfo topic (default: detected)."),
    ] = None,
    ground_truth_topic: Annotated[
        str | None,
        typer.Option(
            "--ground-truth-topic",
            help="Ground-truth topic: Odometry, PoseStamped or PoseWithCovarianceStamped.",
        ),
    ] = None,
    odom_frame: Annotated[
        str, typer.Option("--odom-frame", help="Odometry frame, for odometry from TF (as replay).")
    ] = "odom",
    base_frame: Annotated[
        str | None,
        typer.Option("--base-frame", help="Robot base frame, for odometry from TF when the odometry frame "
                     "has several dynamic children (as replay)."),
    ] = None,
) -> None:
    with user_errors():
        from tagloc_cli.logs.inspect import inspect_log

        chosen = {
            role: topic
            for role, topic in (
                ("scan", scan_topic),
                ("odom", odom_topic),
                ("image", image_topic),
                ("camera_info", camera_info_topic),
                ("ground_truth", ground_truth_topic),
            )
            if topic
        }
        res = inspect_log(log, chosen, odom_frame=odom_frame, base_frame=base_frame)
    for w in res.warnings:
        print_warning(w)
    if json_out:
        sys.stdout.write(json.dumps(res.to_dict(), indent=2, allow_nan=False) + "\n")
        return

    # Piped output gets a wide console so that the tables are not cut to 80 columns.
    con = out if out.is_terminal else Console(width=240)
    con.print(
        f"[bold]{res.path}[/bold]  format {res.format}, {res.message_count} messages, "
        f"{res.duration_s:.3f} s ({_sec(res.start_ns)} .. {_sec(res.end_ns)})",
        highlight=False,
    )
    table = Table(title="topics", title_justify="left")
    for col in ("topic", "type", "count", "rate Hz", "first s", "last s", "frames", "role"):
        table.add_column(col, no_wrap=col in ("topic", "type"))
    for t in res.topics:
        table.add_row(
            t.name,
            t.msgtype + ("" if t.has_definition else " (no definition)"),
            str(t.count),
            "-" if t.rate_hz is None else f"{t.rate_hz:.2f}",
            _sec(t.first_stamp_ns),
            _sec(t.last_stamp_ns),
            ", ".join(t.frame_ids),
            t.role or "",
        )
    con.print(table)

    roles = Table(title="roles", title_justify="left")
    roles.add_column("role")
    roles.add_column("topic")
    from tagloc_cli.logs.roles import ROLES

    for role in ROLES:
        if role in res.roles:
            roles.add_row(role, res.roles[role])
        elif role in res.ambiguous:
            roles.add_row(role, "ambiguous: " + ", ".join(res.ambiguous[role]))
        else:
            roles.add_row(role, "-")
    con.print(roles)

    tf = Table(title="TF tree", title_justify="left")
    for col in ("parent", "child", "kind", "samples"):
        tf.add_column(col)
    for e in res.tf_edges:
        tf.add_row(e["parent"], e["child"], "static" if e["static"] else "dynamic", str(e["samples"]))
    con.print(tf)

    if res.scan is not None:
        s = res.scan
        con.print(
            f"laser {s['topic']} ({s['frame_id']}): {s['beams']} beams, field of view "
            f"{s['fov_deg']:.1f} deg ({s['angle_min_deg']:.1f} .. {s['angle_max_deg']:.1f}), "
            f"range {s['range_min_m']:.2f} .. {s['range_max_m']:.2f} m",
            highlight=False,
        )
    if res.camera is not None:
        c = res.camera
        size = f"{c['width']}x{c['height']}" if c.get("decodes") else "first frame not decodable"
        con.print(f"camera {c['topic']} ({c['frame_id']}): {size}, {c['encoding']}", highlight=False)
    if res.camera_info is not None:
        ci = res.camera_info
        con.print(
            f"camera_info {ci['topic']}: {ci['width']}x{ci['height']}, {ci['distortion_model']}, "
            f"fx {ci['fx']:.1f} fy {ci['fy']:.1f} cx {ci['cx']:.1f} cy {ci['cy']:.1f}",
            highlight=False,
        )

    def verdict(name: str, ok: bool, problems: list[str], notes: Sequence[str] = ()) -> None:
        con.print(f"{name}: {'ok' if ok else 'NOT possible'}", highlight=False)
        for p in problems:
            con.print(f"  - {p}", highlight=False, markup=False)
        # What replay or evaluation does with the log, apart from what stops them.
        for n in notes:
            con.print(f"  note: {n}", highlight=False, markup=False)

    replay_notes = [f"no odom topic: odometry from {res.odometry_from_tf}"] if res.odometry_from_tf else []
    for edge in res.localizer_tf:
        what = ("a placeholder, not a localizer" if "placeholder" in edge else
                "another localizer's output (what the robot believed)")
        replay_notes.append(f"{edge}: {what}; replay ignores it and estimates map -> odom itself")
    verdict("replay", res.replay_ok, res.replay_problems, replay_notes)
    verdict("tag fusion", res.fusion_ok, res.fusion_problems)
    verdict("evaluation", res.evaluation_ok, res.evaluation_problems, res.evaluation_notes)
    if res.localizers:
        con.print("onboard localizer output (evaluate --reference log compares a run with the "
                  "first; --reference-topic chooses):", highlight=False)
        for c in res.localizers:
            con.print(f"  - {c['description']}", highlight=False, markup=False)
