"""Regenerate the evo comparison fixtures in this folder (numpy only, fixed seed).

    /work/venv/bin/python tests/data/evo/make_fixtures.py

gt.tum: 20 Hz for 40 s (stamps 1700000000 s + k * 0.05 s) on two laps of a circle, so the yaw
crosses ±π, with a 1 s hole (no samples strictly between 12.0 s and 13.0 s).
est.tum: 10 Hz from -0.5 s to 41.0 s: noisy ground truth (sigma 0.15 m, 0.04 rad) behind a fixed
offset (0.4 m, -0.25 m, 0.08 rad). Its stamps are a subset of gt.tum's where both exist, so evo's
nearest-stamp association and tagloc's interpolation pick the same pairs; the estimates before,
after and inside the hole are > 0.01 s from any ground-truth stamp and > --max-gap apart, so both
drop them.
"""

from pathlib import Path

import numpy as np

HERE = Path(__file__).parent
BASE_S = 1_700_000_000
NS = 1_000_000_000


def truth(t_s: np.ndarray) -> np.ndarray:
    w = 2 * np.pi / 20.0
    x = 2.0 + 3.0 * np.cos(w * t_s) + 0.1 * np.sin(3 * w * t_s)
    y = 1.0 + 3.0 * np.sin(w * t_s)
    yaw = np.arctan2(np.cos(w * t_s), -np.sin(w * t_s))  # direction of travel
    return np.column_stack([x, y, np.mod(yaw + np.pi, 2 * np.pi) - np.pi])


def write(path: Path, stamps_ns: np.ndarray, poses: np.ndarray) -> None:
    lines = ["# t x y z qx qy qz qw"]
    for t, (x, y, yaw) in zip(stamps_ns.tolist(), poses.tolist(), strict=True):
        s, n = divmod(t, NS)
        q = (0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2))
        lines.append(f"{s}.{n:09d} {x:.9f} {y:.9f} 0.000000000 "
                     + " ".join(f"{v:.9f}" for v in q))
    path.write_text("\n".join(lines) + "\n")


def main() -> None:
    rng = np.random.default_rng(20240611)
    k_gt = np.arange(0, 801)  # 0.00 .. 40.00 s at 20 Hz
    k_gt = k_gt[(k_gt <= 240) | (k_gt >= 260)]  # hole: 12.00 < t < 13.00
    gt_ns = BASE_S * NS + k_gt * (NS // 20)
    write(HERE / "gt.tum", gt_ns, truth(k_gt / 20.0))

    k_est = np.arange(-5, 411)  # -0.5 .. 41.0 s at 10 Hz
    t_est = k_est / 10.0
    est_ns = BASE_S * NS + k_est * (NS // 10)
    p = truth(t_est)
    p[:, :2] += rng.normal(0.0, 0.15, (len(p), 2))
    p[:, 2] += rng.normal(0.0, 0.04, len(p))
    off = np.array([0.4, -0.25, 0.08])
    c, s = np.cos(off[2]), np.sin(off[2])
    est = np.column_stack([
        off[0] + c * p[:, 0] - s * p[:, 1],
        off[1] + s * p[:, 0] + c * p[:, 1],
        np.mod(p[:, 2] + off[2] + np.pi, 2 * np.pi) - np.pi,
    ])
    write(HERE / "est.tum", est_ns, est)


if __name__ == "__main__":
    main()
