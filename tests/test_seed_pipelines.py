"""Run the S2 picking, S3 and S4 pipeline examples in-process on small settings and check the numbers
they write.

Each example is loaded once (module registered in sys.modules before exec: eqx.Module dataclasses
look their module up there) and its `main(argv)` called, so its jitted functions compile once.
"""

import csv
import math

import cv2
import jax
import numpy as np
import pytest

from diffcam import mono
from diffcam.kinematics import scara_forward
from fitting.cli import load_example

_load = load_example  # examples/NAME.py, imported once per session


def _rows(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


# ------------------------------------------------------------------------------------ S2 picking

@pytest.fixture(scope="module")
def s2(tmp_path_factory):
    out = tmp_path_factory.mktemp("s2")
    res = _load("s2_scara_picking").main(["--out", str(out), "--repeats", "2"])
    return out, res


def test_s2_table_has_every_depth_and_matches_trials(s2):
    out, _ = s2
    table, trials = _rows(out / "s2_picking_table.csv"), _rows(out / "s2_picking_trials.csv")
    assert {(r["method"], float(r["height_cm"])) for r in table} == {
        (m, z) for m in ("mono", "stereo") for z in (5.0, 10.0, 15.0)}
    for r in table:
        sel = [t for t in trials if t["method"] == r["method"]
               and float(t["z_cm"]) == float(r["height_cm"])]
        assert len(sel) == int(r["trials"]) == 18  # 9 placements x 2 repeats
        e = np.array([abs(float(t["est_z_cm"]) - float(t["z_cm"])) for t in sel])
        g = np.array([float(t["gripper_error_cm"]) for t in sel])
        # The CSV holds 9 significant digits: ~1e-8 cm on positions of ~10 cm.
        tol = dict(rel=1e-6, abs=1e-7)
        assert float(r["rmse_cm"]) == pytest.approx(np.sqrt(np.mean(e ** 2)), **tol)
        assert float(r["error_max_cm"]) == pytest.approx(e.max(), **tol)
        assert float(r["error_min_cm"]) == pytest.approx(e.min(), **tol)
        assert float(r["gripper_mean_cm"]) == pytest.approx(g.mean(), **tol)
    assert "0.46" in (out / "s2_picking_table.md").read_text()  # S2's figures printed beside


def test_s2_gripper_error_is_estimation_error_through_exact_ik(s2):
    _, res = s2
    tr = res["trials"]
    assert all(t["reachable"] == 1 for t in tr)
    q = np.array([[t["d1_cm"], t["theta2_rad"], t["theta3_rad"]] for t in tr])
    grip = np.asarray(scara_forward(q, 15.0, 15.0))[:, :3, 3]
    est = np.array([[t["est_x_cm"], t["est_y_cm"], t["est_z_cm"]] for t in tr])
    true = np.array([[t["x_cm"], t["y_cm"], t["z_cm"]] for t in tr])
    # FK o IK is exact on the workspace: the gripper lands on the estimate ...
    np.testing.assert_allclose(grip, est, atol=1e-9)
    # ... so the gripper error is the 3-D estimation error, to 1e-9 cm.
    err = np.array([t["gripper_error_cm"] for t in tr])
    np.testing.assert_allclose(err, np.linalg.norm(est - true, axis=1), atol=1e-9)
    np.testing.assert_allclose(err, [t["position_error_cm"] for t in tr], atol=1e-9)


def test_s2_errors_match_the_stated_noise(s2):
    _, res = s2
    f = math.hypot(1280, 720) / (2 * math.tan(math.radians(45)))  # 90 deg diagonal FOV
    for r in res["table"]:
        d = 35.0 - r["height_cm"]
        if r["method"] == "stereo":
            # First-order z noise of a triangulated point: d^2 sqrt(2) sigma_px / (f B).
            pred = d * d * math.sqrt(2) * 2.5 / (f * 6.0)
            assert r["predicted_sigma_cm"] == pytest.approx(pred, rel=1e-9)
        else:
            # Inverse-depth noise (bias and window-averaged flicker) in distance: d^2 times it.
            pred = d * d * math.hypot(0.025, 0.05 / math.sqrt(10)) * (1 / 19 - 1 / 35)
        # 18 trials: the sample RMSE stays within a factor 2 of sigma (calibration error included).
        assert 0.4 * pred < r["rmse_cm"] < 2.0 * pred, (r, pred)
        # S2-sized: below 1.2 cm RMSE and gripper errors well under 1.5 cm on average.
        assert r["rmse_cm"] < 1.2 and r["gripper_mean_cm"] < 1.5


def test_s2_noise_free(tmp_path):
    res = _load("s2_scara_picking").main(
        ["--out", str(tmp_path), "--repeats", "2", "--noise", "0", "--bias", "0",
         "--stereo-noise", "0", "--centroid-noise", "0"])
    for r in res["table"]:
        if r["method"] == "stereo":
            assert r["rmse_cm"] < 1e-9 and r["gripper_mean_cm"] < 1e-9
        else:
            # S2 eq 3's quadratic in X only approximates the hyperbola 1/d = s X + t (< 0.1 cm on
            # 20-31 cm), so the noise-free error is small but not zero.
            assert 1e-6 < r["rmse_cm"] < 0.1


def test_s2_rejects_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="window"):
        _load("s2_scara_picking").main(["--out", str(tmp_path), "--window", "20"])
    with pytest.raises(ValueError, match="links"):
        _load("s2_scara_picking").main(["--out", str(tmp_path), "--links", "15,-1"])


# ------------------------------------------------------------------------------------ S3 pipeline

def test_s3_pipeline_exact_distance_from_segmented_image(tmp_path):
    _load("s3_pipeline").main(["--out", str(tmp_path), "--scale", "0.1"])
    rows = {r["method"]: r for r in _rows(tmp_path / "s3_pipeline.csv")}
    W, H = 400, 600
    f = float(mono.focal_px_from_fov(mono.diagonal_fov(50.0, (23.5, 15.6)), (W, H)))
    pitch = math.atan2(81.0 - 0.5 * 69.0, 200.0)
    vt, vb = (float(v) for v in mono.project_target_rows(200.0, 81.0, 69.0, pitch, f, (H - 1) / 2))
    ex = rows["exact"]
    # The segmented rows are within one pixel of the projected edges ...
    assert abs(float(ex["v_top"]) - vt) <= 1.0 and abs(float(ex["v_bottom"]) - vb) <= 1.0
    # ... and the exact distance within the one-pixel propagated bound, itself below 0.6 % (1.2 cm
    # at 200 cm for this 400 x 600 image).
    bound = float(ex["row_bound_cm"])
    assert abs(float(ex["estimate_cm"]) - 200.0) <= bound <= 0.006 * 200.0
    # S3's far approximation is an approximation: worse than the exact solve here.
    assert abs(float(rows["far"]["error_cm"])) > abs(float(ex["error_cm"]))
    img = cv2.imread(str(tmp_path / "s3_annotated.png"))
    assert img.shape == (H, W, 3)
    # The red box is drawn.
    assert np.sum(np.all(img == (0, 0, 255), axis=-1)) > 100


# ------------------------------------------------------------------------------------ S4 pipeline

def test_s4_pipeline_distance_and_sigma(tmp_path):
    _load("s4_pipeline").main(["--out", str(tmp_path), "--scale", "0.5"])
    (r,) = _rows(tmp_path / "s4_pipeline.csv")
    f = 3.0e-3 / 8.4e-6 * 0.5
    d_true = f * 6.0 / 80.0
    assert float(r["true_disparity_px"]) == pytest.approx(d_true, rel=1e-8)  # 9 digits
    # Stated tolerance: a quarter-pixel disparity error, z * 0.25 / d (1.9 % at 13.4 px).
    assert abs(float(r["distance_cm"]) - 80.0) <= 80.0 * 0.25 / d_true
    sigma = float(r["sigma_cm"])
    assert np.isfinite(sigma) and sigma > 0
    assert r["box_source"] == "colour mask"
    # The mask's box is the target's face: 16 x 12 cm at 80 cm, centred at (2, -1) cm.
    cx, cy = (320 - 1) / 2, (240 - 1) / 2
    expect = [cx + 0.5 + f * (2 - 8) / 80, cy + 0.5 + f * (-1 - 6) / 80,
              cx + 0.5 + f * (2 + 8) / 80, cy + 0.5 + f * (-1 + 6) / 80]
    got = [float(r[k]) for k in ("box_x1", "box_y1", "box_x2", "box_y2")]
    np.testing.assert_allclose(got, expect, atol=1.0)
    img = cv2.imread(str(tmp_path / "s4_annotated.png"))
    assert img.shape == (240, 320, 3)


def test_s4_pipeline_bbox_argument(tmp_path):
    _load("s4_pipeline").main(["--out", str(tmp_path), "--scale", "0.5", "--bbox",
                               "147,105,182,131"])
    (r,) = _rows(tmp_path / "s4_pipeline.csv")
    assert r["box_source"] == "argument"
    assert abs(float(r["distance_cm"]) - 80.0) <= 80.0 * 0.25 / (357.142857 * 0.5 * 6 / 80)
    with pytest.raises(ValueError, match="too small"):
        _load("s4_pipeline").main(["--out", str(tmp_path), "--scale", "0.5", "--bbox",
                                   "150,99,155,104"])


def test_x64_enabled():
    # The examples switch x64 on at import; the tests rely on float64 numbers.
    assert jax.config.jax_enable_x64
