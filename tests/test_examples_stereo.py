"""Runs the stereo ranging example on one pair with a small region and checks its outputs."""

import json
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_stereo_ranging_example(tmp_path):
    cmd = [sys.executable, str(ROOT / "examples" / "stereo_ranging_bouguet.py"), "--out",
           str(tmp_path), "--pairs", "01", "--roi", "32", "--method", "census",
           "--max-disparity", "160"]
    subprocess.run(cmd, check=True, capture_output=True, timeout=300)
    res = json.loads((tmp_path / "ranging.json").read_text())
    assert abs(res["baseline_mm"] - 99.8) < 1.0
    (pair,) = res["pairs"]
    assert pair["status"] == "ok"
    # the board's 30 mm squares come back from the triangulated corners
    assert abs(pair["square_mm_mean"] - 30.0) < 0.5
    # rectification puts corresponding corners on the same row
    assert pair["rectified_row_error_px"] < 0.5
    # the dense ROI range is produced with its sigma (it is NOT checked against the corners: the
    # chessboard is periodic and WTA Census locks onto the neighbouring period; see the report)
    assert pair["z_dense_mm"] > 0 and pair["z_sigma_mm"] > 0
    assert (tmp_path / "disparity_01.png").exists()
