"""tagloc's absolute errors equal evo's on the same TUM files.

Fixtures: tests/data/evo/gt.tum and est.tum, made by tests/data/evo/make_fixtures.py (fixed
seed; read its docstring for what they contain). The expected numbers were computed once with
evo 1.38.1 (in a separate venv, never a tagloc dependency), from inside tests/data/evo/:

    evo_ape tum gt.tum est.tum -r trans_part                --no_warnings --save_results R.zip
    evo_ape tum gt.tum est.tum -r angle_rad                 --no_warnings --save_results R.zip
    evo_ape tum gt.tum est.tum -r trans_part -a             --no_warnings --save_results R.zip
    evo_ape tum gt.tum est.tum -r angle_rad  -a             --no_warnings --save_results R.zip
    evo_ape tum gt.tum est.tum -r trans_part --align_origin --no_warnings --save_results R.zip
    evo_ape tum gt.tum est.tum -r angle_rad  --align_origin --no_warnings --save_results R.zip

and the values copied from stats.json inside each R.zip (full precision); evo matched 392 pose
pairs (len of error_array.npy) in every case. EVO_SE2 is alignment_transformation_sim3.npy of
the -a run as (m[0,3], m[1,3], atan2(m[1,0], m[0,0])); its third row was [0, 0, 1, 0].
evo's -a is SE(3) Umeyama without scale; on these planar trajectories it must equal tagloc's
--align se2.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from tagloc_cli.evaluation.api import evaluate_runs, evaluate_trajectory
from tagloc_cli.trajectory.tum import read_tum

DATA = Path(__file__).parent / "data" / "evo"

EVO = {
    ("none", "trans_part"): {
        "rmse": 0.45863836763207316, "mean": 0.4090740353966701,
        "median": 0.41143376459758685, "std": 0.20738270378335955,
        "min": 0.0060730322877923185, "max": 1.1248495724952483,
    },
    ("none", "angle_rad"): {
        "rmse": 0.0889528807976735, "mean": 0.08006521038510157,
        "median": 0.0788320921830925, "std": 0.03875792935896515,
        "min": 0.0012226077080643588, "max": 0.21474178609694367,
    },
    ("se2", "trans_part"): {
        "rmse": 0.2112877788991805, "mean": 0.18628391561714766,
        "median": 0.16603373266908023, "std": 0.09970370251145337,
        "min": 0.008673203839989995, "max": 0.5612534247601352,
    },
    ("se2", "angle_rad"): {
        "rmse": 0.040403982511104046, "mean": 0.03262446357659716,
        "median": 0.027947274854612805, "std": 0.023835397607274912,
        "min": 4.2529289995374054e-05, "max": 0.14358362895200605,
    },
    ("origin", "trans_part"): {
        "rmse": 0.24780380080563646, "mean": 0.21561164575918335,
        "median": 0.19918433756903825, "std": 0.12214066442727414,
        "min": 0.0, "max": 0.6979057448588741,
    },
    ("origin", "angle_rad"): {
        "rmse": 0.04029922063161727, "mean": 0.03245054479402019,
        "median": 0.027227456345166642, "std": 0.023895382944976132,
        "min": 3.9501331663383765e-18, "max": 0.1401986838250534,
    },
}
EVO_MATCHED = 392
EVO_SE2 = (-0.3812804684980131, 0.2885959626488992, -0.08224318630848358)


@pytest.mark.parametrize("align", ["none", "se2", "origin"])
def test_matches_evo_ape(align):
    gt = read_tum(DATA / "gt.tum")
    est = read_tum(DATA / "est.tum")
    ev = evaluate_trajectory(gt, est, align=align)
    assert ev.association.n_matched == EVO_MATCHED
    for relation, stats in (("trans_part", ev.metrics.position_m),
                            ("angle_rad", ev.metrics.yaw_rad)):
        want = EVO[(align, relation)]
        got = stats.to_dict()
        for key, value in want.items():
            assert got[key] == pytest.approx(value, abs=1e-9), (align, relation, key)
    if align == "se2":
        assert tuple(ev.transform) == pytest.approx(EVO_SE2, abs=1e-9)


def test_matches_evo_through_run_folder(tmp_path):
    # A run folder with only trajectory.tum (as evo would read it), ground truth as a TUM file.
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(DATA / "est.tum", run / "trajectory.tum")
    res = evaluate_runs([run], ground_truth=DATA / "gt.tum", align="se2")
    m = res.runs[0].metrics
    assert m.position_m.rmse == pytest.approx(EVO[("se2", "trans_part")]["rmse"], abs=1e-9)
    assert m.yaw_rad.mean == pytest.approx(EVO[("se2", "angle_rad")]["mean"], abs=1e-9)
    assert res.runs[0].evaluation.association.n_unmatched == 416 - EVO_MATCHED
