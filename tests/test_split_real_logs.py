"""benchmarks/split_real_logs.py as the README runs it: ``--data ../shared/real_logs``, relative."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from logbuild import DT, T0, write_log
from tagloc_cli.maps import load_map

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "split_real_logs.py"


def test_the_halves_maps_resolve_with_a_relative_data_folder(tmp_path: Path) -> None:
    # before: map.yaml -> '../shared/real_logs/freiburg/aces/map.yaml', a link relative to the
    # half's own folder, so dangling: the README's tune manifest failed with "map ... does not
    # exist", and a second run failed on the dangling link (FileExistsError)
    src = tmp_path / "shared" / "real_logs" / "freiburg" / "aces"
    src.mkdir(parents=True)
    write_log(src / "aces.bag", "ros1")
    (src / "gt.tum").write_text("".join(f"{(T0 + i * DT) / 1e9:.3f} {i * 0.1} 0 0 0 0 0 1\n"
                                        for i in range(6)))
    (src / "map.pgm").write_bytes(b"P5\n4 4\n255\n" + bytes([254] * 16))
    (src / "map.yaml").write_text("image: map.pgm\nresolution: 0.5\norigin: [0, 0, 0]\n"
                                  "negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n")
    work = tmp_path / "repo"
    work.mkdir()
    for _ in range(2):  # a second run over the first one's output
        res = subprocess.run([sys.executable, str(SCRIPT), "runs/split", "--data",
                              "../shared/real_logs", "--logs", "aces"], cwd=work,
                             capture_output=True, text=True, timeout=120)
        assert res.returncode == 0, res.stderr
    for half in ("aces_a", "aces_b"):
        assert load_map(work / "runs" / "split" / half / "map.yaml").grid.shape == (4, 4)
