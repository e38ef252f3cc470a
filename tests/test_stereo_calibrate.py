"""stereo_calibrate on Bouguet's stereo example and synthetic rigs, against cv2.stereoCalibrate."""

import importlib

import cv2
import numpy as np
import pytest
from calib_helpers import D_TRUE, K_TRUE, SIZE, TIGHT, board, bouguet_corners, bouguet_reference, f32

from fitting.stereo_calibrate import stereo_calibrate
from fitting.zhang import rotation_np


@pytest.fixture(scope="module")
def bouguet():
    left, right, il, ir = bouguet_corners()
    names = lambda d: [p[-6:] for p in d.used]
    assert names(left) == names(right)
    obj = [board()] * len(il)
    return obj, il, ir, stereo_calibrate(obj, il, ir, (640, 480), fix=("k3",))


def test_bouguet_stereo_within_published(bouguet):
    _, _, _, res = bouguet
    g = bouguet_reference()["after_global_stereo_optimisation (7 iterations)"]
    assert res.converged, res.reason
    for side, K, D in (("left", res.camera_matrix_left, res.dist_coeffs_left),
                       ("right", res.camera_matrix_right, res.dist_coeffs_right)):
        p = g[side]
        got = np.r_[K[0, 0], K[1, 1], K[0, 2], K[1, 2], D[:4]]
        want = np.r_[p["fc"], p["cc"], p["kc"][:4]]
        pm = np.r_[p["fc_pm"], p["cc_pm"], p["kc_pm"][:4]]
        assert np.all(np.abs(got - want) <= pm), (side, got - want, pm)
    assert np.all(np.abs(res.om - g["om"]) <= g["om_pm"])
    assert np.all(np.abs(res.T - g["T_mm"]) <= g["T_pm"])
    # Bouguet's +- are about 3 sigma.
    np.testing.assert_allclose(3 * res.std_T, g["T_pm"], rtol=0.35)
    np.testing.assert_allclose(3 * res.std_om, g["om_pm"], rtol=0.35)


def test_bouguet_stereo_rms_not_worse_than_opencv(bouguet):
    obj, il, ir, res = bouguet
    out = cv2.stereoCalibrate(
        f32(obj), f32(il), f32(ir), res.camera_matrix_left.copy(), res.dist_coeffs_left.copy(),
        res.camera_matrix_right.copy(), res.dist_coeffs_right.copy(), (640, 480),
        flags=cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_K3, criteria=TIGHT)
    assert res.rms <= out[0] + 1e-9
    np.testing.assert_allclose(res.T, out[6].ravel(), atol=1e-3)
    np.testing.assert_allclose(res.R, out[5], atol=1e-6)
    # E, F as OpenCV defines them, and the epipolar constraint on the detected corners.
    np.testing.assert_allclose(res.E / np.linalg.norm(res.E), out[7] / np.linalg.norm(out[7]),
                               atol=1e-5)
    nF = lambda F: F / np.linalg.norm(F)
    np.testing.assert_allclose(nF(res.F), nF(out[8]), atol=1e-6)


def test_free_skew_has_its_sigma(bouguet):
    # std_skew_left/right: 0 with the skew held (the default), else the covariance's, per camera.
    obj, il, ir, res = bouguet
    assert res.std_skew_left == 0 and res.std_skew_right == 0
    r = stereo_calibrate(obj, il, ir, (640, 480), fix=("k3",), free=("skew",))
    sd = dict(zip(r.param_names, np.sqrt(np.diag(r.covariance)), strict=True))
    assert r.converged, r.reason
    assert r.std_skew_left == pytest.approx(sd["left.skew"]) and r.std_skew_left > 0
    assert r.std_skew_right == pytest.approx(sd["right.skew"]) and r.std_skew_right > 0
    assert r.camera_matrix_left[0, 1] != 0 and r.camera_matrix_right[0, 1] != 0


def test_fix_intrinsic_keeps_cameras(bouguet):
    obj, il, ir, res = bouguet
    # (fix as a single name, as calibrate_camera takes it: not split into letters)
    r2 = stereo_calibrate(obj, il, ir, (640, 480), fix="k3", fix_intrinsic=True,
                          camera_matrix_left=res.camera_matrix_left,
                          dist_coeffs_left=res.dist_coeffs_left,
                          camera_matrix_right=res.camera_matrix_right,
                          dist_coeffs_right=res.dist_coeffs_right)
    np.testing.assert_array_equal(r2.camera_matrix_left, res.camera_matrix_left)
    np.testing.assert_allclose(r2.T, res.T, atol=1e-4)
    assert np.all(r2.std_intrinsics_left == 0)
    with pytest.raises(ValueError, match="fix_intrinsic"):
        stereo_calibrate(obj, il, ir, (640, 480), fix_intrinsic=True)
    with pytest.raises(ValueError, match="views"):
        stereo_calibrate(obj, il, ir[:-1], (640, 480))


def test_board_far_from_its_origin(bouguet, monkeypatch):
    # The board's coordinates 3000 mm from their origin (a robot cell's frame): the same rig, the
    # same sigmas, and each pose moved by the lever arm, t' = t - R offset. (The solver works about
    # each board's centroid, `calibrate.target_centres`: this checks the poses and their sigmas
    # mapped back to the board's own origin, against the solve about that origin.)
    obj, il, ir, ref = bouguet
    offset = np.array([3000.0, -1500.0, 0.0])
    res = stereo_calibrate([o + offset for o in obj], il, ir, (640, 480), fix=("k3",))
    assert res.converged, res.reason
    assert abs(res.rms - ref.rms) <= 1e-9 and res.iterations <= ref.iterations + 1
    # (Both stop within 1e-3 sigma of the minimum.)
    assert np.max(np.abs(np.r_[res.om - ref.om, res.T - ref.T]) / np.r_[ref.std_om, ref.std_T]) < 1e-3
    np.testing.assert_allclose(np.r_[res.std_om, res.std_T], np.r_[ref.std_om, ref.std_T], rtol=1e-4)
    moved = np.c_[ref.rvecs, ref.tvecs - (rotation_np(ref.rvecs) @ offset)]
    assert np.max(np.abs(np.c_[res.rvecs, res.tvecs] - moved) / ref.std_extrinsics) < 1e-3
    np.testing.assert_allclose(res.std_extrinsics[:, :3], ref.std_extrinsics[:, :3], rtol=1e-4)
    # The translations' sigmas (which the pose Jacobians change), against the solve about the board's
    # own origin.
    monkeypatch.setattr(importlib.import_module("fitting.stereo_calibrate"), "target_centres",
                        lambda X: None)
    own = stereo_calibrate([o + offset for o in obj], il, ir, (640, 480), fix=("k3",))
    assert abs(own.rms - res.rms) <= 1e-9
    np.testing.assert_allclose(res.std_extrinsics, own.std_extrinsics, rtol=1e-4)


def test_zero_baseline_is_not_a_rig(bouguet):
    # The same images given for both cameras: the rig's T comes out ~1e-7 mm and F is noise scaled
    # by its near-zero F[2, 2]. Flagged, not converged (OpenCV returns T ~ 1e-5 without a word).
    obj, il, _, _ = bouguet
    res = stereo_calibrate(obj, il, il, (640, 480), fix=("k3",))
    assert not res.converged and "baseline is zero" in res.reason
    assert np.linalg.norm(res.T) < 1e-3


def test_outlier_rejection(bouguet):
    # 20 corners displaced by 15 px, each in one camera: k-sigma rejection finds every one of them
    # (in the camera where it is off) and brings T back within a sigma of the clean rig's.
    obj, il, ir, clean = bouguet
    rng = np.random.default_rng(3)
    bad = {"left": [p.copy() for p in il], "right": [p.copy() for p in ir]}
    truth = set()
    for _ in range(20):
        v, j, cam = int(rng.integers(len(il))), int(rng.integers(54)), ("left", "right")[rng.integers(2)]
        bad[cam][v][j] += rng.choice([-1.0, 1.0], 2) * 15.0
        truth.add((v, j, cam))
    res = stereo_calibrate(obj, bad["left"], bad["right"], (640, 480), fix=("k3",),
                           reject_outliers=3.0)
    assert res.converged, res.reason
    # (61 of the 1404 corners: a corner rejected while the outliers still pulled the rig comes back
    # once it fits; without that, 120 stayed out)
    assert truth <= set(res.rejected) and len(res.rejected) < 0.06 * 2 * 54 * len(il)
    assert np.all(np.abs(res.T - clean.T) < clean.std_T)
    inliers = {"left": res.inliers_left, "right": res.inliers_right}
    other = {"left": "right", "right": "left"}
    # Removed in the camera where it is off; the same corner in the other camera is kept, but for
    # the few that are rejected on their own (about 7 % of Bouguet's corners at 3 sigma: with a
    # rejection in both cameras, all 20 would go).
    assert all(not inliers[cam][v][j] for v, j, cam in truth)
    residuals = {"left": res.residuals_left, "right": res.residuals_right}
    assert all(np.linalg.norm(residuals[cam][v][j]) > 10 for v, j, cam in truth)  # (15 px off)
    kept = sum(bool(inliers[other[cam]][v][j]) for v, j, cam in truth)
    assert kept >= 16, kept


KR = np.array([[790.0, 0, 325.0], [0, 785.0, 240.0], [0, 0, 1]])
DR = np.array([-0.22, 0.08, -0.0008, 0.0006, 0.0])


def _rig(om, T, seed=11, n=13, noise=None):
    """Left and right corners of a 9 x 6 board in `n` views of a synthetic rig (left: K_TRUE, D_TRUE;
    right: KR, DR), every corner inside both images: noise-free, or with `noise` px drawn as each
    view is accepted."""
    Rr = cv2.Rodrigues(np.asarray(om, float))[0]
    X = board()
    inside = lambda p: p.min() >= 5 and p[:, 0].max() <= SIZE[0] - 5 and p[:, 1].max() <= SIZE[1] - 5
    rng = np.random.default_rng(seed)
    clean = []
    while len(clean) < n:
        r = rng.normal(size=3) * 0.35
        t = np.array([rng.uniform(-30, 130), rng.uniform(-60, 60), rng.uniform(450, 800)])
        R = cv2.Rodrigues(r)[0]
        t = t - R @ X.mean(0)
        pl = cv2.projectPoints(X, r, t, K_TRUE, D_TRUE)[0][:, 0]
        pr = cv2.projectPoints(X, cv2.Rodrigues(Rr @ R)[0], Rr @ t + T, KR, DR)[0][:, 0]
        if inside(pl) and inside(pr):
            if noise is not None:
                pl, pr = (p + rng.normal(size=p.shape) * noise for p in (pl, pr))
            clean.append((pl, pr))
    return [X] * n, clean


def _noisy(clean, seed):
    rng = np.random.default_rng(seed)
    draw = lambda p: (p + rng.normal(size=p.shape) * 0.2).astype(np.float32).astype(float)
    return [draw(pl) for pl, _ in clean], [draw(pr) for _, pr in clean]


def test_monte_carlo_sigma_is_honest():
    # 200 noise draws (0.2 px) on a fixed synthetic rig of 13 views, the Bouguet fixture's shape (no
    # second compilation): the empirical spread of each camera's fx, cx and k1 and of the rig's T
    # and rotation vector must match the mean reported 1-sigma. (1000 draws gave 0.96-1.04.)
    obj, clean = _rig(np.deg2rad([1.5, -3.0, 0.8]), np.array([-100.0, 2.0, 3.0]))
    est, std = [], []
    for k in range(200):
        res = stereo_calibrate(obj, *_noisy(clean, 5000 + k), SIZE, fix=("k3",))
        assert res.converged, res.reason
        sl, sr = res.std_intrinsics_left, res.std_intrinsics_right
        est.append(np.r_[res.camera_matrix_left[0, [0, 2]], res.dist_coeffs_left[0],
                         res.camera_matrix_right[0, [0, 2]], res.dist_coeffs_right[0], res.T, res.om])
        std.append(np.r_[sl[[0, 2, 4]], sr[[0, 2, 4]], res.std_T, res.std_om])
    ratio = np.std(est, axis=0, ddof=1) / np.mean(std, axis=0)
    print("empirical / reported sigma (fx, cx, k1 left and right, T, om):", ratio)
    assert np.all((ratio > 0.8) & (ratio < 1.25)), ratio


def test_camera_upside_down():
    # The right camera turned half a turn about its axis: the per-view rotation vectors of the rig
    # point both ways (+-pi), and with an even number of views the median of their components
    # averaged the two, a start 180 degrees off, which the refinement absorbed into negative focal
    # lengths (fx = -791, "converged"; OpenCV gives the same). The median of the rotation matrices
    # is not fooled. (12 views: with 13 the median is one of the views' and this does not occur.)
    om, T = np.array([0.0, 0.0, np.pi]), np.array([-100.0, 0.0, 0.0])
    obj, views = _rig(om, T, seed=8, n=12, noise=0.2)  # (a rig where the components' signs split)
    f32 = lambda p: p.astype(np.float32).astype(float)
    res = stereo_calibrate(obj, [f32(pl) for pl, _ in views], [f32(pr) for _, pr in views], SIZE,
                           fix=("k3",))
    assert res.converged, res.reason
    angle = np.linalg.norm(cv2.Rodrigues(res.R @ cv2.Rodrigues(om)[0].T)[0])
    assert angle < 1e-2 and np.linalg.norm(res.T - T) < 3.0, (angle, res.T)
    assert abs(res.camera_matrix_right[0, 0] - KR[0, 0]) < 5 * res.std_intrinsics_right[0]


def test_failed_camera_start_is_named(bouguet, monkeypatch):
    # A camera whose own calibration (the rig's start) is not finite (a fisheye guess of f = 60 px
    # did this): the rig is flagged with that camera's reason, not a generic one.
    import dataclasses
    import importlib

    sc = importlib.import_module("fitting.stereo_calibrate")  # (the package exports the function)

    obj, il, ir, _ = bouguet
    real, calls = sc.calibrate_camera, []

    def right_fails(*a, **kw):  # (the left camera is calibrated first, then the right)
        calls.append(res := real(*a, **kw))
        if len(calls) == 2:
            res = dataclasses.replace(res, rms=float("nan"), converged=False, reason="not finite")
        return res

    monkeypatch.setattr(sc, "calibrate_camera", right_fails)
    res = sc.stereo_calibrate(obj, il, ir, (640, 480), fix=("k3",))
    assert not res.converged and res.reason == "the right camera's own calibration failed: not finite"

    # Both cameras' calibrations not finite, poses too (boards far from their coordinates' origin
    # did this before the start was found about each board's centroid): the rig's normal equations
    # are then singular, which raised numpy's LinAlgError instead of a flagged result.
    def both_fail(*a, **kw):
        res = real(*a, **kw)
        nan = np.full_like(res.rvecs, np.nan)
        return dataclasses.replace(res, rms=float("nan"), converged=False, reason="not finite",
                                   rvecs=nan, tvecs=nan)

    monkeypatch.setattr(sc, "calibrate_camera", both_fail)
    res = sc.stereo_calibrate(obj, il, ir, (640, 480), fix=("k3",))
    assert not res.converged and res.reason == "the left camera's own calibration failed: not finite"
