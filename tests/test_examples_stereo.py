"""Runs the stereo ranging example on one pair with a small region and checks its outputs."""

import json
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_stereo_ranging_example(tmp_path):
    cmd = [sys.executable, str(ROOT / "examples" / "stereo_ranging_bouguet.py"), "--out",
           str(tmp_path), "--pairs", "01", "--roi", "48", "--max-disparity", "128"]
    subprocess.run(cmd, check=True, capture_output=True, timeout=300)
    res = json.loads((tmp_path / "ranging.json").read_text())
    assert abs(res["baseline_mm"] - 99.8) < 1.0
    (pair,) = res["pairs"]
    assert pair["status"] == "ok"
    # the board's 30 mm squares come back from the triangulated corners
    assert abs(pair["square_mm_mean"] - 30.0) < 0.5
    # rectification puts corresponding corners on the same row
    assert pair["rectified_row_error_px"] < 0.5
    # the dense ROI range (census-sgm) agrees with the triangulated corners, within its sigma
    assert pair["dense_agrees"]
    assert abs(pair["z_dense_mm"] - pair["z_triangulated_mm"]) < 3 * pair["z_sigma_mm"] + 2.0
    assert 0 < pair["z_sigma_mm"] < 5.0
    assert (tmp_path / "disparity_01.png").exists()
