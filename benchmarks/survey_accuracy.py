"""Accuracy of ``tagloc tag-survey`` against a true tag map.

Prints, per tag, the position error (m), the yaw error of the tag's facing direction (deg) and
the full rotation error (deg) of the surveyed pose, for each variant asked for: the robust
mean alone (``mean``), with the joint least-squares refinement (``refine``), and, with --map,
both again snapped onto the map's walls.

    python benchmarks/survey_accuracy.py sample_logs/corridor_low.bag \
        --truth maps/corridor_tags.yaml [--poses ground-truth|RUN_DIR] [--map maps/corridor.yaml]

Tag sizes are taken from the true tag map (a surveyor knows what was printed).
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np

from tagloc_cli.tagmap import load_tagmap
from tagloc_cli.tags.survey.aggregate import facing_yaw
from tagloc_cli.tags.survey.api import survey_tags
from tagloc_cli.tags.survey.poses import GROUND_TRUTH


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log", type=Path)
    ap.add_argument("--truth", type=Path, required=True, help="true tag map YAML")
    ap.add_argument("--poses", default=GROUND_TRUTH, help="ground-truth or a replay RUN_DIR")
    ap.add_argument("--map", type=Path, default=None, help="occupancy map YAML (adds snapped variants)")
    ap.add_argument("--detector", default="apriltag", choices=("apriltag", "opencv"))
    args = ap.parse_args()

    truth = load_tagmap(args.truth)
    sizes = {tid: t.size_m for tid, t in truth.tags.items()}
    variants = [("mean", False, False), ("refine", True, False)]
    if args.map is not None:
        variants += [("mean+snap", False, True), ("refine+snap", True, True)]
    summary = []
    for name, refine, snap in variants:
        t0 = time.perf_counter()
        res = survey_tags(args.log, args.poses, tag_size_m=truth.default_size_m,
                          tag_sizes_m=sizes, refine=refine, map_path=args.map,
                          snap_to_map=snap, backend=args.detector)
        wall = time.perf_counter() - t0
        print(f"\n== {name}: {len(res.tags)} tags, {res.n_sightings} sightings, poses "
              f"{res.poses_kind} ({res.poses_source}), {wall:.1f} s")
        print(f"{'id':>4} {'used':>7} {'pos err cm':>11} {'yaw err deg':>12} {'rot err deg':>12}"
              f" {'dz cm':>7} {'std cm':>7} {'dist m':>7}")
        pos_e, yaw_e, rot_e = [], [], []
        for tid in sorted(res.tags):
            if tid not in truth.tags:
                print(f"{tid:>4} (not in the true map)")
                continue
            est = res.tags[tid]
            T, Tt = est.T_map_tag, truth.tags[tid].T_map_tag
            dp = float(np.linalg.norm(T[:3, 3] - Tt[:3, 3]))
            dyaw = math.degrees(abs(math.remainder(
                float(facing_yaw(T[:3, :3])) - float(facing_yaw(Tt[:3, :3])), 2 * math.pi)))
            cosang = np.clip((np.trace(T[:3, :3].T @ Tt[:3, :3]) - 1) / 2, -1, 1)
            drot = math.degrees(math.acos(cosang))
            pos_e.append(dp)
            yaw_e.append(dyaw)
            rot_e.append(drot)
            print(f"{tid:>4} {est.n_used:>3}/{est.n_sightings:<3} {dp * 100:>11.2f} {dyaw:>12.2f} "
                  f"{drot:>12.2f} {(T[2, 3] - Tt[2, 3]) * 100:>7.2f} "
                  f"{est.std_position_m * 100:>7.2f} {est.mean_distance_m:>7.2f}")
        missing = sorted(set(truth.tags) - set(res.tags))
        if missing:
            print(f"not surveyed: {missing}")
        if pos_e:
            summary.append((name, max(pos_e), float(np.mean(pos_e)), max(yaw_e), max(rot_e),
                            float(np.mean(rot_e))))
    print(f"\n{'variant':<12} {'max pos cm':>11} {'mean pos cm':>12} {'max yaw deg':>12} "
          f"{'max rot deg':>12} {'mean rot deg':>13}")
    for name, mp, ap_, my, mr, ar in summary:
        print(f"{name:<12} {mp * 100:>11.2f} {ap_ * 100:>12.2f} {my:>12.2f} {mr:>12.2f} {ar:>13.2f}")


if __name__ == "__main__":
    main()
