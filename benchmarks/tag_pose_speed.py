"""The per-tag pose estimate of a log's images (``tags.pose.estimate_tag_pose``), CPU per tag.

    python benchmarks/tag_pose_speed.py LOG [--tags maps/corridor_tags.yaml] [--reps 5]

Detects every image of the log once (the official library, tagloc's defaults), then times
``estimate_tag_pose`` over every detection, best of ``--reps`` (CPU clock): as a fused replay
calls it (``covariance=False``, the level-base refinement makes its own) and with the pixel-noise
covariance. Run it with another tree's ``PYTHONPATH`` to compare two versions of tags.pose on the
same detections; the printed digest (of every pose, error and flag) says whether they agree bit
for bit.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from tag_path_speed import best_of  # (a sibling script)


def main() -> None:
    from tagloc_cli.logs import open_log
    from tagloc_cli.tagmap import load_tagmap
    from tagloc_cli.tags.camera import log_camera
    from tagloc_cli.tags.detect import make_detector
    from tagloc_cli.tags.pose import estimate_tag_pose

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log", type=Path)
    ap.add_argument("--tags", type=Path, default=Path("maps/corridor_tags.yaml"))
    ap.add_argument("--reps", type=int, default=5)
    args = ap.parse_args()
    tagmap = load_tagmap(args.tags)
    detector = make_detector(tagmap.family)
    with open_log(args.log) as r:
        camera = log_camera(r)
        if camera is None:
            raise SystemExit(f"{args.log}: no camera_info")
        dets = [d for ev in r.events(roles={"image"}) for d in detector.detect(ev.gray())
                if d.id in tagmap.tags]
    print(f"# {args.log}: {len(dets)} detections of known tags")
    for cov in (False, True):
        def run(cov: bool = cov) -> list:
            return [estimate_tag_pose(d, camera, tagmap.size_of(d.id), covariance=cov) for d in dets]
        best, out = best_of(run, args.reps)
        h = hashlib.sha256()
        for e in out:
            for a in (e.T_cam_tag, e.alt_T_cam_tag, e.cov_cam_tag):
                h.update(a.tobytes())
            h.update(repr((e.reprojection_error_px, e.alt_reprojection_error_px, e.ambiguous,
                           e.cov_singular)).encode())
        print(f"covariance={cov!s:5}  {best * 1e3 / max(len(dets), 1):.4f} ms/tag "
              f"(best of {args.reps})  digest {h.hexdigest()[:16]}")


if __name__ == "__main__":
    main()
