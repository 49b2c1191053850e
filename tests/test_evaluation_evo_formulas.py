"""tagloc's APE and RPE against evo's rules written out from evo's documentation, to 1e-9.

The reference below is deliberately naive and independent of tagloc's code: SE(3) matrices, one
pose at a time, and evo's rules as its documentation and metric code describe them
(evo 1.x, evo/core/metrics.py, filters.py, sync.py):

- association (sync.associate_trajectories): each estimate stamp matched to the nearest
  ground-truth stamp within max_diff 0.01 s; the fixtures' stamps coincide where both exist.
- alignment: ``-a`` Umeyama (1991) without scale on the positions; ``--align_origin`` the
  estimate moved so its first pose equals the ground truth's first pose.
- APE ``-r trans_part``: |t_est - t_ref|; ``-r angle_rad``: the rotation angle of est⁻¹ ref.
- RPE ``-d DELTA -u m`` (evo's RPE with delta unit metres): pairs picked along the path of the
  (aligned) estimate. Consecutive pairs (default): the distance accumulates pose by pose, a pose
  is marked when it reaches delta and the accumulator restarts at zero; neighbouring marks pair
  up. ``--all_pairs``: each pose with the later pose whose accumulated distance from it is
  closest to delta (argmin: the first on a tie), dropped when more than 0.1 * delta off.
  E = (Q_i⁻¹ Q_j)⁻¹ (P_i⁻¹ P_j); trans_part |t(E)|, angle_rad the rotation angle of E.
- statistics: mean, median, RMSE, population std, min, max (numpy).
"""

from __future__ import annotations

import itertools
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from tagloc_cli.cli.app import app
from tagloc_cli.evaluation.api import evaluate_runs, evaluate_trajectory
from tagloc_cli.evaluation.metrics import rpe_pairs_all, rpe_pairs_consecutive
from tagloc_cli.trajectory.tum import read_tum
from test_evaluation_support import make_ground_truth, make_run

DATA = Path(__file__).parent / "data" / "evo"
TOL = 1e-9


# --------------------------------------------------------------------------- the reference


def load_tum_se3(path: Path) -> tuple[np.ndarray, list[np.ndarray]]:
    rows = [ln.split() for ln in path.read_text().splitlines() if ln.strip() and ln[0] != "#"]
    t = np.array([float(r[0]) for r in rows])
    poses = []
    for r in rows:
        x, y, z, qx, qy, qz, qw = (float(v) for v in r[1:])
        n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
        qx, qy, qz, qw = qx / n, qy / n, qz / n, qw / n
        m = np.eye(4)
        m[:3, :3] = [
            [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
            [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)],
            [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)],
        ]
        m[:3, 3] = [x, y, z]
        poses.append(m)
    return t, poses


def rotation_angle(r: np.ndarray) -> float:
    # The angle of a rotation matrix, accurate near zero (atan2 of sin and cos parts).
    s = 0.5 * math.sqrt((r[2, 1] - r[1, 2]) ** 2 + (r[0, 2] - r[2, 0]) ** 2
                        + (r[1, 0] - r[0, 1]) ** 2)
    c = 0.5 * (np.trace(r) - 1.0)
    return abs(math.atan2(s, c))


def associate(t_ref, ref, t_est, est, max_diff=0.01):
    pairs_ref, pairs_est = [], []
    for k, t in enumerate(t_est):
        j = int(np.argmin(np.abs(t_ref - t)))
        if abs(t_ref[j] - t) < max_diff:
            pairs_ref.append(ref[j])
            pairs_est.append(est[k])
    return pairs_ref, pairs_est


def align(mode: str, ref: list[np.ndarray], est: list[np.ndarray]) -> list[np.ndarray]:
    if mode == "none":
        return est
    if mode == "origin":
        t = ref[0] @ np.linalg.inv(est[0])
        return [t @ p for p in est]
    x = np.array([p[:3, 3] for p in est]).T
    y = np.array([p[:3, 3] for p in ref]).T
    mx, my = x.mean(axis=1), y.mean(axis=1)
    cov = sum(np.outer(y[:, i] - my, x[:, i] - mx) for i in range(x.shape[1])) / x.shape[1]
    u, _, vt = np.linalg.svd(cov)
    s = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        s[2, 2] = -1
    r = u @ s @ vt
    t = np.eye(4)
    t[:3, :3] = r
    t[:3, 3] = my - r @ mx
    return [t @ p for p in est]


def ape(ref, est):
    trans = [float(np.linalg.norm(e[:3, 3] - r[:3, 3])) for r, e in zip(ref, est, strict=True)]
    ang = [rotation_angle((np.linalg.inv(e) @ r)[:3, :3]) for r, e in zip(ref, est, strict=True)]
    return np.array(trans), np.array(ang)


def pairs_consecutive(est, delta):
    marks, acc, prev = [], 0.0, est[0]
    for i, p in enumerate(est):
        acc += float(np.linalg.norm(p[:3, 3] - prev[:3, 3]))
        prev = p
        if acc >= delta:
            marks.append(i)
            acc = 0.0
    return list(itertools.pairwise(marks))


def pairs_all(est, delta, rel_tol=0.1):
    pos = np.array([p[:3, 3] for p in est])
    d = np.concatenate([[0.0], np.cumsum(np.linalg.norm(pos[:-1] - pos[1:], axis=1))])
    out = []
    for i in range(d.size - 1):
        ahead = d[i + 1:] - d[i]
        k = int(np.argmin(np.abs(ahead - delta)))
        if abs(ahead[k] - delta) <= delta * rel_tol:
            out.append((i, i + 1 + k))
    return out


def rpe(ref, est, pairs):
    trans, ang = [], []
    for i, j in pairs:
        e = np.linalg.inv(np.linalg.inv(ref[i]) @ ref[j]) @ (np.linalg.inv(est[i]) @ est[j])
        trans.append(float(np.linalg.norm(e[:3, 3])))
        ang.append(rotation_angle(e[:3, :3]))
    return np.array(trans), np.array(ang)


def stats(v: np.ndarray) -> dict[str, float]:
    return {"mean": float(np.mean(v)), "median": float(np.median(v)),
            "rmse": math.sqrt(float(np.mean(v ** 2))), "std": float(np.std(v)),
            "min": float(np.min(v)), "max": float(np.max(v))}


def reference(gt_path: Path, est_path: Path, mode: str, delta: float, pairs: str):
    t_ref, ref = load_tum_se3(gt_path)
    t_est, est = load_tum_se3(est_path)
    ref, est = associate(t_ref, ref, t_est, est)
    est = align(mode, ref, est)
    ids = pairs_consecutive(est, delta) if pairs == "consecutive" else pairs_all(est, delta)
    return ape(ref, est), rpe(ref, est, ids), ids


def assert_stats(got, want: dict[str, float], what: str) -> None:
    d = got.to_dict()
    for key, value in want.items():
        assert abs(d[key] - value) <= TOL, (what, key, d[key], value)


# --------------------------------------------------------------------------- the tests


@pytest.mark.parametrize("pairs", ["consecutive", "all"])
@pytest.mark.parametrize("delta", [0.5, 1.0, 2.5])
@pytest.mark.parametrize("mode", ["none", "origin", "se2"])
def test_ape_and_rpe_equal_evo_formulas(mode, delta, pairs):
    (a_t, a_r), (r_t, r_r), ids = reference(DATA / "gt.tum", DATA / "est.tum", mode, delta, pairs)
    ev = evaluate_trajectory(read_tum(DATA / "gt.tum"), read_tum(DATA / "est.tum"), align=mode,
                             delta_m=delta, rpe_pairs=pairs)
    m = ev.metrics
    assert m.n_matched == a_t.size
    assert_stats(m.position_m, stats(a_t), "APE trans")
    assert_stats(m.yaw_rad, stats(a_r), "APE angle")
    assert m.rpe.n_pairs == len(ids) > 5
    assert m.rpe.pairs == pairs
    assert_stats(m.rpe.translation, stats(r_t), "RPE trans")
    assert_stats(m.rpe.yaw, stats(r_r), "RPE angle")


def random_path(rng: np.random.Generator, n: int) -> np.ndarray:
    steps = rng.uniform(0.0, 0.3, (n, 2))
    steps[rng.random(n) < 0.2] = 0.0  # standstills: runs of equal distances (ties)
    return np.vstack([[0.0, 0.0], np.cumsum(steps, axis=0)])


@pytest.mark.parametrize("seed", range(4))
def test_pairs_equal_evo_scan_with_standstills_and_ties(seed):
    rng = np.random.default_rng(seed)
    xy = random_path(rng, 300)
    est = []
    for x, y in xy:
        m = np.eye(4)
        m[:2, 3] = [x, y]
        est.append(m)
    for delta in (0.3, 1.0, 3.0):
        i, j = rpe_pairs_all(xy, delta)
        assert list(zip(i.tolist(), j.tolist(), strict=True)) == pairs_all(est, delta)
        i, j = rpe_pairs_all(xy, delta, rel_tol=10.0)  # every pose paired: all choices checked
        assert list(zip(i.tolist(), j.tolist(), strict=True)) == pairs_all(est, delta, 10.0)
        i, j = rpe_pairs_consecutive(xy, delta)
        assert list(zip(i.tolist(), j.tolist(), strict=True)) == pairs_consecutive(est, delta)


def test_run_folder_poses_come_from_the_tum(tmp_path):
    # trajectory.csv rounds to 6 decimals, trajectory.tum keeps 9: the evaluation reads the TUM
    # (what evo reads) and keeps the CSV's segment column.
    gt = make_ground_truth(tmp_path / "gt.tum")
    run = make_run(tmp_path / "run")
    csv_path = run / "trajectory.csv"
    lines = csv_path.read_text().splitlines()
    out = [lines[0]]
    for ln in lines[1:]:
        f = ln.split(",")
        f[1:4] = [f"{float(v):.6f}" for v in f[1:4]]
        out.append(",".join(f))
    csv_path.write_text("\n".join(out) + "\n")
    res = evaluate_runs([run], ground_truth=gt, align="origin")
    (a_t, a_r), (r_t, r_r), _ = reference(gt, run / "trajectory.tum", "origin", 1.0,
                                          "consecutive")
    m = res.runs[0].metrics
    assert_stats(m.position_m, stats(a_t), "APE trans")
    assert_stats(m.yaw_rad, stats(a_r), "APE angle")
    assert_stats(m.rpe.translation, stats(r_t), "RPE trans")
    assert_stats(m.rpe.yaw, stats(r_r), "RPE angle")
    assert set(m.segments) == {"tags", "no_tags"}
    assert not res.runs[0].warnings
    ev = evaluate_runs([run], ground_truth=gt).runs[0].evaluation
    np.testing.assert_array_equal(ev.est_aligned, read_tum(run / "trajectory.tum").poses)
    # Stamps that disagree: the CSV alone, with a warning naming both files.
    (run / "trajectory.tum").write_text(
        "\n".join((run / "trajectory.tum").read_text().splitlines()[:-1]) + "\n")
    res = evaluate_runs([run], ground_truth=gt)
    assert any("different stamps" in w and "trajectory.csv" in w for w in res.runs[0].warnings)


def test_saved_ground_truth_gives_evo_the_same_pairs(tmp_path):
    # The ground truth at 20 Hz, the estimate at 10 Hz halfway between its stamps: evo's
    # nearest-stamp association (0.01 s) on the raw files would match nothing; on the saved
    # ground truth it matches every estimate tagloc matched, and gets tagloc's numbers.
    gt = make_ground_truth(tmp_path / "gt.tum", rate_hz=20.0)
    run = make_run(tmp_path / "run", t0_s=0.025, duration_s=19.0)
    rep = tmp_path / "rep"
    res = CliRunner().invoke(app, ["evaluate", str(run), "-g", str(gt), "-o", str(rep),
                                   "--align", "se2", "--rpe-pairs", "all",
                                   "--save-ground-truth"])
    assert res.exit_code == 0, res.stderr
    saved = rep / "ground_truth_run.tum"
    doc = json.loads((rep / "metrics.json").read_text())
    assert doc["files"]["ground_truth"] == {"run": "ground_truth_run.tum"}
    assert doc["settings"]["rpe_pairs"] == "all"
    m = doc["runs"][0]["metrics"]
    assert m["rpe"]["pairs"] == "all"
    (a_t, a_r), (r_t, r_r), ids = reference(saved, run / "trajectory.tum", "se2", 1.0, "all")
    assert a_t.size == m["n_matched"] == len(read_tum(saved))
    for key, value in stats(a_t).items():
        assert abs(m["position_m"][key] - value) <= TOL, key
    for key, value in stats(a_r).items():
        assert abs(m["yaw_rad"][key] - value) <= TOL, key
    assert m["rpe"]["n_pairs"] == len(ids)
    for key, value in stats(r_t).items():
        assert abs(m["rpe"]["translation_m"][key] - value) <= TOL, key
    for key, value in stats(r_r).items():
        assert abs(m["rpe"]["yaw_rad"][key] - value) <= TOL, key
    # The raw ground truth, by evo's association, would have matched none of the estimates.
    t_ref, ref = load_tum_se3(gt)
    t_est, est = load_tum_se3(run / "trajectory.tum")
    assert associate(t_ref, ref, t_est, est)[0] == []


def test_rpe_pairs_option_checked(tmp_path):
    gt = make_ground_truth(tmp_path / "gt.tum")
    run = make_run(tmp_path / "run")
    res = CliRunner().invoke(app, ["evaluate", str(run), "-g", str(gt), "-o",
                                   str(tmp_path / "rep"), "--rpe-pairs", "nearest"])
    assert res.exit_code == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "--rpe-pairs" in lines[0] and "consecutive" in lines[0]
    assert not (tmp_path / "rep").exists()


def test_fixture_copy_through_a_run_folder(tmp_path):
    # A run folder with trajectory.tum only: the same numbers as the file itself.
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(DATA / "est.tum", run / "trajectory.tum")
    res = evaluate_runs([run], ground_truth=DATA / "gt.tum", align="none", delta_m=1.0,
                        rpe_pairs="consecutive")
    _, (r_t, _), _ = reference(DATA / "gt.tum", DATA / "est.tum", "none", 1.0, "consecutive")
    assert_stats(res.runs[0].metrics.rpe.translation, stats(r_t), "RPE trans")


def test_no_rpe_pairs_is_a_warning(tmp_path):
    # 20 m of driving and a 50 m delta: evo stops with "empty index list"; tagloc keeps the
    # absolute errors and says why the RPE is empty.
    gt = make_ground_truth(tmp_path / "gt.tum")
    run = make_run(tmp_path / "run")
    res = evaluate_runs([run], ground_truth=gt, delta_m=50.0)
    r = res.runs[0]
    assert r.metrics.rpe.n_pairs == 0 and r.metrics.position_m.n > 0
    assert any("no RPE pairs over 50 m" in w and "--delta" in w for w in r.warnings)
