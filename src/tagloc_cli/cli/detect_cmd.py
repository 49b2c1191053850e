"""``tagloc detect``: find AprilTags in images or logs; print corners and, if possible, poses."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from tagloc_cli.cli.common import out, print_warning, user_errors
from tagloc_cli.cli.detector_options import (
    DecodeSharpeningOpt,
    DetectorAliasOpt,
    DetectorOpt,
    MinMarginOpt,
    NthreadsOpt,
    QuadDecimateOpt,
    RefineEdgesOpt,
    build_detector,
    detector_settings,
)

if TYPE_CHECKING:  # numpy and OpenCV are imported when the command runs, not for --help
    import numpy as np

    from tagloc_cli.tags.detect import FrameDetections

HELP = (
    "Detect AprilTags in image files (png/jpg/pgm) or in the images of logs.\n\n"
    "Corners are printed in the official AprilTag order (p0..p3: bottom-left, bottom-right, "
    "top-right, top-left of an upright tag) and pixel convention (centre of pixel i at "
    "i + 0.5), whatever the detector.\n\n"
    "With intrinsics (--camera-info, or the log's CameraInfo) and --tag-size, each tag's pose "
    "is printed: the official tag frame (x right, y down, z into the tag) in the camera "
    "optical frame; t in metres, q as a quaternion x, y, z, w."
)


def register(app: typer.Typer) -> None:
    app.command("detect", help=HELP)(detect)


def _num(v: float, nd: int = 3) -> float | None:
    return None if not math.isfinite(v) else round(float(v), nd)


def frame_to_json(fr: FrameDetections) -> dict[str, Any]:
    from tagloc_cli import geometry as geo

    if fr.error is not None:
        rec: dict[str, Any] = {"image": fr.source}
        if fr.log_path is not None:
            rec["log"] = fr.log_path
        rec["error"] = fr.error
        return rec
    dets = []
    for d, p in zip(fr.detections, fr.poses, strict=True):
        entry: dict[str, Any] = {
            "id": int(d.id),
            "family": d.family,
            "corners": [[round(float(x), 3), round(float(y), 3)] for x, y in d.corners_px],
            "center": [round(float(v), 3) for v in d.center_px],
            "decision_margin": _num(d.decision_margin),
            "hamming": None if d.hamming < 0 else int(d.hamming),
        }
        if p is not None:
            t, q = geo.se3_to_tq(p.T_cam_tag)
            entry["pose"] = {"t": [round(float(v), 6) for v in t],
                             "q": [round(float(v), 9) for v in q]}
            entry["distance_m"] = round(p.distance_m, 6)
            entry["reprojection_error_px"] = _num(p.reprojection_error_px, 4)
            entry["alt_reprojection_error_px"] = _num(p.alt_reprojection_error_px, 4)
            entry["ambiguous"] = bool(p.ambiguous)
            # 6x6 over [tx, ty, tz, rx, ry, rz], rotation vector left-multiplied in the
            # camera frame (tags.pose).
            entry["cov"] = [[float(f"{v:.6g}") for v in row] for row in p.cov_cam_tag]
        dets.append(entry)
    rec = {"image": fr.source}
    if fr.log_path is not None:
        rec.update({"log": fr.log_path, "topic": fr.topic, "stamp_ns": fr.stamp_ns,
                    "frame_id": fr.frame_id})
    rec["width"] = fr.width
    rec["height"] = fr.height
    rec["detections"] = dets
    return rec


def frame_to_text(fr: FrameDetections) -> list[str]:
    from tagloc_cli import geometry as geo

    lines = [f"{fr.source}: {len(fr.detections)} tag(s)"]
    for d, p in zip(fr.detections, fr.poses, strict=True):
        quality = (f"margin {d.decision_margin:.1f}" if math.isfinite(d.decision_margin) else
                   "margin -")
        if d.hamming >= 0:
            quality += f", hamming {d.hamming}"
        corners = " ".join(f"({x:.2f}, {y:.2f})" for x, y in d.corners_px)
        lines.append(f"  id {d.id}: center ({d.center_px[0]:.2f}, {d.center_px[1]:.2f}), "
                     f"{quality}; corners {corners}")
        if p is not None:
            t, q = geo.se3_to_tq(p.T_cam_tag)
            flag = ", AMBIGUOUS" if p.ambiguous else ""
            lines.append(
                f"    pose t [{t[0]:.4f}, {t[1]:.4f}, {t[2]:.4f}] m, "
                f"q [{q[0]:.5f}, {q[1]:.5f}, {q[2]:.5f}, {q[3]:.5f}], "
                f"distance {p.distance_m:.3f} m, reprojection {p.reprojection_error_px:.3f} px "
                f"(alt {p.alt_reprojection_error_px:.3f} px{flag})"
            )
    return lines


def _annotated(fr: FrameDetections) -> np.ndarray:
    import cv2
    import numpy as np

    from tagloc_cli.tags.camera import OFFICIAL_TO_CAMERA_PX

    assert fr.gray is not None
    img = cv2.cvtColor(fr.gray, cv2.COLOR_GRAY2BGR)
    shift = 4
    scale = 1 << shift
    for d in fr.detections:
        # Drawing uses OpenCV's pixel convention (centre at i): undo the official +0.5.
        pts = np.rint((d.corners_px + OFFICIAL_TO_CAMERA_PX) * scale).astype(np.int32)
        cv2.polylines(img, [pts.reshape(-1, 1, 2)], True, (0, 255, 0), 1, cv2.LINE_AA, shift)
        cv2.circle(img, (int(pts[0, 0]), int(pts[0, 1])), 4 * scale, (0, 0, 255), 1,
                   cv2.LINE_AA, shift)
        c = d.center_px + OFFICIAL_TO_CAMERA_PX
        cv2.putText(img, str(d.id), (int(c[0]) - 6, int(c[1]) + 6), cv2.FONT_HERSHEY_SIMPLEX,
                    0.6, (255, 0, 0), 2, cv2.LINE_AA)
    return img


def _annotation_name(fr: FrameDetections, used: set[str]) -> str:
    if fr.image_path is not None:
        base = Path(fr.image_path).stem
    else:
        topic = re.sub(r"[^A-Za-z0-9]+", "_", fr.topic or "").strip("_")
        base = f"{Path(fr.log_path or 'log').stem}_{topic}_{fr.stamp_ns}"
    name = f"{base}_tags.png"
    k = 1
    while name in used:
        k += 1
        name = f"{base}_tags_{k}.png"
    used.add(name)
    return name


def detect(
    inputs: Annotated[
        list[Path],
        typer.Argument(help="Image files (png/jpg/pgm) or logs (bag, rosbag2 folder, mcap).",
                       show_default=False),
    ],
    image_topic: Annotated[
        str | None, typer.Option("--image-topic", help="Only images on this topic (logs).")
    ] = None,
    camera_info: Annotated[
        Path | None,
        typer.Option("--camera-info", help="ROS camera calibration YAML (overrides the log's "
                     "CameraInfo).", show_default=False),
    ] = None,
    tag_size_m: Annotated[
        float | None,
        typer.Option("--tag-size", help="Tag size in metres (black border edge); needed for "
                     "poses.", show_default=False),
    ] = None,
    family: Annotated[str, typer.Option("--family", help="AprilTag family.")] = "tag36h11",
    backend: DetectorOpt = "apriltag",
    backend_alias: DetectorAliasOpt = None,
    quad_decimate: QuadDecimateOpt = None,
    refine_edges: RefineEdgesOpt = None,
    decode_sharpening: DecodeSharpeningOpt = None,
    nthreads: NthreadsOpt = None,
    min_decision_margin: MinMarginOpt = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of text.")] = False,
    annotate: Annotated[
        Path | None,
        typer.Option("--annotate", help="Folder to write the images with detections drawn "
                     "(outline, id, corner 0 circled).", show_default=False),
    ] = None,
    sigma_px: Annotated[
        float, typer.Option("--sigma-px", help="Corner noise (px, 1 sigma) for the pose "
                            "covariance.")
    ] = 1.0,
    tag_source: Annotated[
        str, typer.Option("--tag-source", help="Logs: images, detections (a recorded detections "
                          "topic), or auto (the images, else the detections).")
    ] = "auto",
) -> None:
    with user_errors():
        backend, det_options = detector_settings(backend, backend_alias, quad_decimate,
                                                 refine_edges, decode_sharpening, nthreads,
                                                 min_decision_margin)
        failed = _detect(inputs, image_topic, camera_info, tag_size_m, family, backend,
                         det_options, as_json, annotate, sigma_px, tag_source)
    if failed:
        # Exit 1, not 2: the other inputs were processed and their results printed (an input
        # none of which could be read is a user error, exit 2: _detect raises it).
        raise typer.Exit(code=1)


def _detect(inputs: list[Path], image_topic: str | None, camera_info: Path | None,
            tag_size_m: float | None, family: str, backend: str, det_options: dict[str, object],
            as_json: bool, annotate: Path | None, sigma_px: float, tag_source: str = "auto") -> int:
    """Run the detection and print it; the number of inputs that could not be read."""
    import cv2

    from tagloc_cli.errors import CameraError, OutputError, ParamError
    from tagloc_cli.io_utils import check_writable, write_bytes_atomic
    from tagloc_cli.tags.camera import load_camera_yaml
    from tagloc_cli.tags.families import FAMILIES
    from tagloc_cli.tags.recorded import frames_of_inputs

    if family not in FAMILIES:
        raise ParamError(f"--family {family!r} unknown; known: {sorted(FAMILIES)}")
    if tag_size_m is not None and not (tag_size_m > 0 and math.isfinite(tag_size_m)):
        raise ParamError(f"--tag-size {tag_size_m!r}: expected a positive number of metres")
    if not (sigma_px > 0 and math.isfinite(sigma_px)):
        raise ParamError(f"--sigma-px {sigma_px!r}: expected a positive number of pixels")
    camera = load_camera_yaml(camera_info) if camera_info is not None else None
    if annotate is not None:
        if annotate.exists() and not annotate.is_dir():
            raise OutputError(f"--annotate {str(annotate)!r} exists and is not a folder")
        check_writable(annotate / "x.png")
    detector = build_detector(family, backend, det_options)
    notes: list[str] = []
    frames = frames_of_inputs(inputs, detector, tag_source=tag_source, camera=camera,
                              tag_size_m=tag_size_m, image_topic=image_topic, sigma_px=sigma_px,
                              keep_images=annotate is not None, warnings=notes, keep_going=True)
    records: list[dict[str, Any]] = []
    used: set[str] = set()
    failed = 0
    read = 0
    # an unreadable input's message, said as a warning once another input was read; if none is,
    # the first is the command's one error line (nothing was produced: exit 2, not 1)
    unread: list[str] = []
    no_pose_said = False
    # Ctrl-C or an error half-way: the images this run wrote are removed (and the folder, when
    # this run made it), so an interrupted --annotate leaves no partial set behind.
    written: list[Path] = []
    made_folder = annotate is not None and not annotate.exists()
    try:
        for fr in frames:
            if fr.error is not None:
                failed += 1
                unread.append(fr.error + ("; skipped" if len(inputs) > 1 else ""))
                if read:
                    print_warning(unread.pop())
                if as_json:
                    records.append(frame_to_json(fr))
                continue
            read += 1
            while unread:
                print_warning(unread.pop(0))
            if tag_size_m is not None and fr.camera is None and not no_pose_said:
                no_pose_said = True
                where = ("no --camera-info" if fr.image_path is not None else
                         f"no --camera-info and no CameraInfo in {fr.log_path} for {fr.topic}")
                print_warning(f"--tag-size given but {where}: no pose can be computed "
                              f"(first: {fr.source})")
            if annotate is not None and fr.gray is not None:  # recorded detections: no image
                annotate.mkdir(parents=True, exist_ok=True)
                ok, buf = cv2.imencode(".png", _annotated(fr))
                if not ok:
                    raise CameraError(f"{fr.source}: the annotated image cannot be encoded")
                target = annotate / _annotation_name(fr, used)
                write_bytes_atomic(target, buf.tobytes())
                written.append(target)
            if as_json:
                records.append(frame_to_json(fr))
            else:
                for line in frame_to_text(fr):
                    out.print(line, markup=False, highlight=False, soft_wrap=True)
    except BaseException:
        for path in written:
            path.unlink(missing_ok=True)
        if made_folder and annotate is not None and annotate.is_dir() and not any(annotate.iterdir()):
            annotate.rmdir()
        raise
    if not read and unread:
        from tagloc_cli.errors import LogError

        first = unread[0].removesuffix("; skipped")
        more = f" (and {len(unread) - 1} more could not be read)" if len(unread) > 1 else ""
        raise LogError(f"{first}{more}; nothing detected")
    for note in notes:
        print_warning(note)
    if as_json:
        # One frame per line: valid JSON that stays readable and greppable.
        typer.echo("[" + ",\n ".join(json.dumps(r) for r in records) + "]")
    return failed
