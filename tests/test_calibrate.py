"""calibrate_camera: parity with cv2.calibrateCamera, real data (Bouguet, Zhang), bad input, robustness,
honest sigmas."""

import cv2
import numpy as np
import pytest
from calib_helpers import (
    K_TRUE,
    SIZE,
    TIGHT,
    board,
    bouguet_corners,
    bouguet_reference,
    f32,
    synthetic_poses,
    synthetic_views,
    zhang_data,
)
from hypothesis import given, settings
from hypothesis import strategies as st

from fitting import calibrate, lm
from fitting.calibrate import PINHOLE_START, calibrate_camera
from fitting.zhang import (
    DegenerateViewsError,
    dlt_homographies,
    intrinsics_from_homographies,
    nearest_rotation_vectors,
    poses_from_homographies,
    rotation_np,
)

N_VIEWS = 13  # the Bouguet shape: every synthetic test reuses the solver compiled for it


@pytest.fixture(scope="module")
def views():
    return synthetic_views(N_VIEWS, seed=0)


def test_matches_opencv_rms_and_parameters(views):
    obj, img = views
    res = calibrate_camera(obj, img, SIZE)
    rms, K, D, _, _, std, std_ext, pve = cv2.calibrateCameraExtended(
        f32(obj), f32(img), SIZE, None, None, criteria=TIGHT)
    assert res.converged, res.reason
    assert abs(res.rms - rms) <= 1e-6
    np.testing.assert_allclose(res.camera_matrix, K, atol=1e-3)
    np.testing.assert_allclose(res.dist_coeffs, D.ravel(), atol=1e-4)
    np.testing.assert_allclose(res.per_view_errors, pve.ravel(), atol=1e-5)
    np.testing.assert_allclose(res.std_intrinsics, std.ravel(), rtol=1e-3, atol=1e-9)
    np.testing.assert_allclose(res.std_extrinsics, std_ext.reshape(-1, 6), rtol=1e-3)
    # The truth is within a few sigma.
    assert abs(res.camera_matrix[0, 0] - K_TRUE[0, 0]) < 4 * res.std_intrinsics[0]
    # The dense covariance agrees with the reported blocks: shared, and each view's pose sigmas.
    C = res.full_covariance()
    n = len(res.param_names)
    np.testing.assert_allclose(C[:n, :n], res.covariance, rtol=1e-9, atol=1e-18)
    std_pose = np.sqrt(np.diag(C)[n:]).reshape(-1, 6)
    np.testing.assert_allclose(std_pose, res.std_extrinsics, rtol=1e-9)
    scale = np.sqrt(np.outer(np.diag(C), np.diag(C)))  # symmetric to rounding, as correlations
    assert np.all(np.abs(C - C.T) <= 1e-9 * scale + 1e-300)


@pytest.mark.parametrize("loss", ["l2", "huber"])
def test_default_stop_is_at_the_minimum(views, loss):
    # The default stopping tests (sigma_tol: the next step would move no parameter by more than
    # 5e-4 of its sigma; ftol: the last step's, or the next step's predicted, relative cost
    # decrease) leave every parameter within a tiny fraction of its sigma of where the iteration
    # stops when no test can stop it before the cost stalls at rounding. Huber: the IRLS path, which
    # converges linearly.
    obj, img = views
    res = calibrate_camera(obj, img, SIZE, loss=loss)
    full = calibrate_camera(obj, img, SIZE, loss=loss, xtol=0.0, ftol=0.0, gtol=0.0, sigma_tol=0.0,
                            max_iter=60)
    assert res.converged and full.converged, (res.reason, full.reason)
    assert full.iterations > res.iterations
    K, Kf, std = res.camera_matrix, full.camera_matrix, res.std_intrinsics
    got = np.r_[K[0, 0], K[1, 1], K[0, 2], K[1, 2], res.dist_coeffs]
    want = np.r_[Kf[0, 0], Kf[1, 1], Kf[0, 2], Kf[1, 2], full.dist_coeffs]
    assert np.max(np.abs(got - want) / std[:9]) < 1e-3
    poses, poses_full = np.c_[res.rvecs, res.tvecs], np.c_[full.rvecs, full.tvecs]
    assert np.max(np.abs(poses - poses_full) / res.std_extrinsics) < 1e-3
    # sigma_tol bounds the next step's decrease of the cost by (5e-4 sigma)^2, sigma^2 = SSE / dof
    # (fitting.lm); (1 + 0.1)^2 that for the undamped step (calibrate.damping_negligible), and
    # 1 / (1 - r^2) that for all the steps left at a contraction r <= 1/8 per step. Over 2 dof, a
    # bound on the relative rms.
    n = sum(len(x) for x in img)
    dof = 2 * n - (9 + 6 * len(img))
    bound = (1.1 * 5e-4) ** 2 / (1 - 1 / 64) / (2 * dof)
    assert 0 <= res.rms - full.rms <= bound * full.rms
    if loss == "l2":
        # The sigma_tol test is what stops it, an iteration before the ftol tests alone would; those
        # stop within 1e-12 of the rms.
        assert res.reason == lm.stop_message(lm.SIGMA_TOL)
        old = calibrate_camera(obj, img, SIZE, loss=loss, sigma_tol=0.0)
        assert old.converged and old.iterations > res.iterations, (old.reason, old.iterations)
        assert abs(old.rms - full.rms) <= 1e-12 * full.rms


def test_sigma_tol_stop_held_back_by_the_damping_goes_on_without_it(views, monkeypatch):
    # When damping_negligible says no (a nearly singular problem, test_lm's series), calibrate_camera
    # continues from where sigma_tol stopped it, with the ftol tests, within max_iter in all.
    obj, img = views
    res = calibrate_camera(obj, img, SIZE)
    old = calibrate_camera(obj, img, SIZE, sigma_tol=0.0)
    monkeypatch.setattr(calibrate, "damping_negligible", lambda *a, **k: False)
    cont = calibrate_camera(obj, img, SIZE)
    assert res.reason == lm.stop_message(lm.SIGMA_TOL)
    assert cont.converged and cont.reason == old.reason and cont.iterations > res.iterations
    assert abs(cont.rms - old.rms) <= 1e-12 * old.rms
    capped = calibrate_camera(obj, img, SIZE, max_iter=res.iterations)
    assert not capped.converged and capped.iterations == res.iterations, capped.reason


@pytest.mark.parametrize("fix,flags", [
    (("k3",), cv2.CALIB_FIX_K3),
    (("k3", "tangential"), cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST),
    (("principal_point",), cv2.CALIB_FIX_PRINCIPAL_POINT),
    (("aspect_ratio", "k3"), cv2.CALIB_FIX_ASPECT_RATIO | cv2.CALIB_FIX_K3),
])
def test_fix_matches_opencv_flags(views, fix, flags):
    obj, img = views
    res = calibrate_camera(obj, img, SIZE, fix=fix)
    K0 = np.eye(3)  # OpenCV takes the fixed aspect ratio from here, 1
    rms, K, D, *_ = cv2.calibrateCamera(f32(obj), f32(img), SIZE, K0, None, flags=flags,
                                        criteria=TIGHT)
    assert res.converged, res.reason
    assert abs(res.rms - rms) <= 1e-6
    np.testing.assert_allclose(res.camera_matrix, K, atol=1e-2)
    if "principal_point" in fix:
        np.testing.assert_array_equal(res.camera_matrix[:2, 2], [(SIZE[0] - 1) / 2,
                                                                 (SIZE[1] - 1) / 2])
    if "aspect_ratio" in fix:
        assert res.camera_matrix[0, 0] == pytest.approx(res.camera_matrix[1, 1], rel=1e-12)
    if "k3" in fix:
        assert res.dist_coeffs[4] == 0 and res.std_intrinsics[8] == 0


def test_different_corner_counts_and_x64_independent(views):
    obj, img = views
    keep = [slice(None)] * N_VIEWS
    keep[2] = slice(0, 40)
    keep[5] = slice(10, 54)
    o = [x[k] for x, k in zip(obj, keep, strict=True)]
    i = [x[k] for x, k in zip(img, keep, strict=True)]
    res = calibrate_camera(o, i, SIZE)
    rms, *_ = cv2.calibrateCamera(f32(o), f32(i), SIZE, None, None, criteria=TIGHT)
    assert abs(res.rms - rms) <= 1e-6
    assert [len(r) for r in res.residuals] == [len(x) for x in o]


def test_many_views_match_opencv():
    # The suite's other calibrations have at most 15 views; the benchmark runs 50 to 1000. At the
    # minimum, to 1e-6: sigma_tol off, as OpenCV runs with tight criteria (the default stops within
    # 5e-4 sigma of it, test_default_stop_is_at_the_minimum).
    obj, img = synthetic_views(40, seed=40)
    res = calibrate_camera(obj, img, SIZE, sigma_tol=0.0)
    rms, K, D, *_ = cv2.calibrateCamera(f32(obj), f32(img), SIZE, None, None, criteria=TIGHT)
    assert res.converged and abs(res.rms - rms) <= 1e-6
    np.testing.assert_allclose(res.camera_matrix, K, atol=1e-3)
    np.testing.assert_allclose(res.dist_coeffs, D.ravel(), atol=1e-6)
    # The default: within 5e-4 of each sigma of OpenCV's minimum (and the same rms to 1e-6).
    dflt = calibrate_camera(obj, img, SIZE)
    assert dflt.converged and abs(dflt.rms - rms) <= 1e-6
    got = np.r_[dflt.camera_matrix[[0, 1, 0, 1], [0, 1, 2, 2]], dflt.dist_coeffs]
    want = np.r_[K[[0, 1, 0, 1], [0, 1, 2, 2]], D.ravel()]
    assert np.max(np.abs(got - want) / dflt.std_intrinsics[:9]) < 5e-4


def test_views_in_other_units(views):
    # Each view's pose absorbs its target's units (X -> s X, t -> s t projects the same), so views of
    # targets in units 1e-20 or 1e15 of the others' must give the same camera, the same sigmas and
    # the poses scaled by s. Before each pose block was eliminated Jacobi-scaled (fitting.lm._step),
    # the 1e-20 view froze its rotation and the solver stopped "converged" at rms 0.32 px, not 0.27.
    obj, img = views
    ref = calibrate_camera(obj, img, SIZE)
    scale = np.ones(len(obj))
    scale[3], scale[7] = 1e-20, 1e15
    res = calibrate_camera([o * s for o, s in zip(obj, scale)], img, SIZE)
    assert res.converged, res.reason
    assert abs(res.rms - ref.rms) <= 1e-9
    # Both stop within sigma_tol = 5e-4 of each sigma of the minimum, at slightly different points.
    K, Kr, std = res.camera_matrix, ref.camera_matrix, ref.std_intrinsics
    got = np.r_[K[0, 0], K[1, 1], K[0, 2], K[1, 2], res.dist_coeffs]
    want = np.r_[Kr[0, 0], Kr[1, 1], Kr[0, 2], Kr[1, 2], ref.dist_coeffs]
    assert np.max(np.abs(got - want) / std[:9]) < 2e-3
    poses = np.c_[res.rvecs, res.tvecs / scale[:, None]]
    assert np.max(np.abs(poses - np.c_[ref.rvecs, ref.tvecs]) / ref.std_extrinsics) < 2e-3
    np.testing.assert_allclose(res.std_intrinsics, std, rtol=1e-4)
    np.testing.assert_allclose(res.std_extrinsics[:, 3:] / scale[:, None], ref.std_extrinsics[:, 3:],
                               rtol=1e-4)


def test_array_inputs_match_lists_and_bad_arrays_are_named(views):
    # One (V, N, 3) array and OpenCV's (V, N, 1, 2) layout go through the stacked fast path: the
    # same calibration as lists of views, and the same named errors.
    obj, img = views
    ref = calibrate_camera(obj, img, SIZE)
    res = calibrate_camera(np.stack(obj), np.stack(img)[:, :, None, :], SIZE)
    assert res.rms == ref.rms
    np.testing.assert_array_equal(res.camera_matrix, ref.camera_matrix)
    np.testing.assert_array_equal(res.std_intrinsics, ref.std_intrinsics)
    assert [len(r) for r in res.residuals] == [len(x) for x in obj]
    bad = np.stack(img)
    bad[4, 7, 1] = np.inf
    with pytest.raises(ValueError, match=r"image_points\[4\] contains non-finite .* points \[7\]"):
        calibrate_camera(np.stack(obj), bad, SIZE)
    with pytest.raises(ValueError, match="view 0: 54 object points but 50 points in image_points"):
        calibrate_camera(np.stack(obj), np.stack(img)[:, :50], SIZE)
    with pytest.raises(ValueError, match="at least 4"):
        calibrate_camera(np.stack(obj)[:, :3], np.stack(img)[:, :3], SIZE)
    with pytest.raises(TypeError, match="object_points must be a sequence"):
        calibrate_camera(np.full((3, 5, 3), "x"), np.ones((3, 5, 2)), SIZE)
    # cv2.fisheye.calibrate's (1, N, 3) and (1, N, 2) views (rejected before).
    res = calibrate_camera([o[None] for o in obj], [p[None] for p in img], SIZE)
    assert res.rms == ref.rms
    with pytest.raises(ValueError, match=r"object_points\[0\] must have shape \(N, 3\)"):
        calibrate_camera([o[None, None] for o in obj], img, SIZE)


def test_board_far_from_its_origin_and_a_view_out_of_order(views):
    # A board whose coordinates start far from the origin (a room's or a robot cell's frame): the
    # same calibration as OpenCV's (and as without the offset). The start's poses were found about
    # the plane's origin, and the rotation's projection onto SO(3) then moved the board's image by
    # that change times 3000 mm: points behind the camera, rms NaN "check image_size". Then the
    # solver took 21 iterations instead of 5 (15 views), with the poses about the target's origin:
    # rotation and translation coupled by the 3000 mm lever arm. It now works about each board's
    # centroid, and the poses and their sigmas are mapped back (OpenCV's are the oracle).
    obj, img = views
    ref = calibrate_camera(obj, img, SIZE)
    far = [o + [3000.0, -1500.0, 0.0] for o in obj]
    res = calibrate_camera(far, img, SIZE)
    rms, _, _, rvecs, tvecs, _, std_ext, _ = cv2.calibrateCameraExtended(
        f32(far), f32(img), SIZE, None, None, criteria=TIGHT)
    assert res.converged, res.reason
    assert abs(res.rms - rms) <= 1e-6 and abs(res.rms - ref.rms) <= 1e-9
    assert res.iterations <= ref.iterations + 1, (res.iterations, ref.iterations)
    np.testing.assert_allclose(res.camera_matrix, ref.camera_matrix, atol=1e-3)
    poses = np.c_[np.reshape(rvecs, (-1, 3)), np.reshape(tvecs, (-1, 3))]
    assert np.max(np.abs(np.c_[res.rvecs, res.tvecs] - poses) / res.std_extrinsics) < 1e-3
    np.testing.assert_allclose(res.std_extrinsics, std_ext.reshape(-1, 6), rtol=1e-3)
    C = res.full_covariance()
    n = len(res.param_names)
    np.testing.assert_allclose(np.sqrt(np.diag(C)[n:]).reshape(-1, 6), res.std_extrinsics, rtol=1e-9)
    # The whole covariance, cross terms too, against the solve about the board's own origin.
    with pytest.MonkeyPatch.context() as m:
        m.setattr(calibrate, "target_centres", lambda X: None)
        own = calibrate_camera(far, img, SIZE)
    C0, d = own.full_covariance(), np.sqrt(np.diag(C))
    d = np.where(d > 0, d, 1.0)  # (the fixed skew's row and column are 0)
    assert np.max(np.abs(C - C0) / np.outer(d, d)) < 1e-4
    # A view whose corners are off by one in their order: the start cannot be evaluated there, and
    # the reason names that view (it blamed image_size and the camera matrix, before).
    bad = [p.copy() for p in img]
    bad[4] = np.roll(bad[4], 1, axis=0)
    res = calibrate_camera(obj, bad, SIZE)
    assert not res.converged and "in view(s) [4]: check those views' corners" in res.reason


def test_bouguet_left_right_within_published():
    left, right, il, ir = bouguet_corners()
    assert len(left.used) == 13 and len(right.used) == 13 and not left.skipped
    ref = bouguet_reference()["individual_calibrations_loaded (Calib_Results_left/right.mat)"]
    obj = [board()] * 13
    for side, img in (("left", il), ("right", ir)):
        res = calibrate_camera(obj, img, (640, 480), fix=("k3",))
        rms, K, D, *_ = cv2.calibrateCamera(f32(obj), f32(img), (640, 480), None, None,
                                            flags=cv2.CALIB_FIX_K3, criteria=TIGHT)
        assert res.converged and abs(res.rms - rms) <= 1e-6
        p = ref[side]
        K = res.camera_matrix
        got = np.r_[K[0, 0], K[1, 1], K[0, 2], K[1, 2], res.dist_coeffs[:4]]
        want = np.r_[p["fc"], p["cc"], p["kc"][:4]]
        pm = np.r_[p["fc_pm"], p["cc_pm"], p["kc_pm"][:4]]
        assert np.all(np.abs(got - want) <= pm), (side, got - want, pm)
        # Bouguet's +- are about 3 sigma: ours should be of the same size.
        np.testing.assert_allclose(3 * res.std_intrinsics[:4], pm[:4], rtol=0.35)


def test_two_views_start_like_opencv():
    # Two views give Zhang's closed form (zero skew) exactly as many equations as unknowns, and on
    # Bouguet's images its conic is not positive definite; OpenCV's start (the principal point at
    # the centre) is taken then, and the calibration ends where OpenCV's does (it raised before).
    il = bouguet_corners()[2]
    obj, img = [board()] * 2, il[:2]
    res = calibrate_camera(obj, img, (640, 480), fix=("k3",))
    assert res.converged and "principal point at the centre" in res.init_method
    rms, K, *_ = cv2.calibrateCamera(f32(obj), f32(img), (640, 480), None, None,
                                     flags=cv2.CALIB_FIX_K3, criteria=TIGHT)
    assert abs(res.rms - rms) < 1e-6
    np.testing.assert_allclose(res.camera_matrix, K, atol=1e-2)


def test_tilted_model_ends_at_opencvs_minimum():
    # A sensor tilt moves the image much as a principal-point shift does. On Bouguet's left views
    # Zhang's start alone ended in another minimum (rms 0.18124 px, cx 366, against OpenCV's 0.17862
    # and cx 209); the tilted model also starts from the centre's principal point, and keeps the
    # lower cost.
    il = bouguet_corners()[2]
    obj = [board()] * len(il)
    flags = cv2.CALIB_RATIONAL_MODEL | cv2.CALIB_THIN_PRISM_MODEL | cv2.CALIB_TILTED_MODEL
    rms, K, D, *_ = cv2.calibrateCamera(f32(obj), f32(il), (640, 480), None, None, flags=flags,
                                        criteria=TIGHT)
    res = calibrate_camera(obj, il, (640, 480), distortion="opencv14")
    assert res.converged, res.reason
    assert "two starts" in res.init_method and "at the centre" in res.init_method
    assert res.rms <= rms + 1e-6, (res.rms, rms)
    np.testing.assert_allclose(res.camera_matrix, K, atol=1e-2)  # (4e-4 px on 2026-12-20)


def test_zhang1998_published():
    obj, img, ref = zhang_data()
    res = calibrate_camera(obj, img, (640, 480), fix=("k3", "tangential"), free=("skew",))
    assert res.converged, res.reason
    K = res.camera_matrix
    assert abs(K[0, 0] / ref["alpha"] - 1) < 1e-3
    assert abs(K[1, 1] / ref["beta"] - 1) < 1e-3
    assert abs(K[0, 2] - ref["u0"]) < 0.5 and abs(K[1, 2] - ref["v0"]) < 0.5
    assert abs(res.dist_coeffs[0] - ref["k1"]) < 0.002
    assert abs(res.dist_coeffs[1] - ref["k2"]) < 0.01
    assert res.std_skew > 0


def test_homographies_match_diffcam_and_zhang_recovers_truth():
    import jax

    from diffcam.homography import find_homography

    obj, img = synthetic_views(5, seed=3, noise=0.0, D=np.zeros(5))
    src = np.stack([o[:, :2] for o in obj])
    dst = np.stack(img)
    H = dlt_homographies(src, dst)
    Hj = np.asarray(jax.jit(jax.vmap(find_homography))(src, dst))
    np.testing.assert_allclose(H, Hj, rtol=1e-6, atol=1e-9)
    # Views padded to a common count with weight-0 points give the same homographies.
    src5, dst5 = src.copy(), dst.copy()
    src5[1, 40:], dst5[1, 40:] = src5[1, 0], dst5[1, 0] + 50.0  # padding: repeated, and wrong
    wts = np.ones(src.shape[:2])
    wts[1, 40:] = 0.0
    Hp = dlt_homographies(src5, dst5, wts)
    np.testing.assert_allclose(Hp[1], np.asarray(find_homography(src[1, :40], dst[1, :40])),
                               rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(np.delete(Hp, 1, 0), np.delete(H, 1, 0), rtol=1e-12, atol=1e-12)
    K = intrinsics_from_homographies(H, SIZE, skew=True)
    np.testing.assert_allclose(K, K_TRUE, atol=0.05)  # float32 rounding of the corners only
    poses = poses_from_homographies(K_TRUE, H)
    for (r, t), p in zip(synthetic_poses(5, seed=3, D=np.zeros(5)), poses, strict=True):
        np.testing.assert_allclose(p[:3], r, atol=1e-4)
        np.testing.assert_allclose(p[3:], t, rtol=1e-4)


@given(st.integers(0, 2**32 - 1), st.floats(0.0, np.pi), st.floats(0.0, 0.1))
@settings(max_examples=60, deadline=None)
def test_nearest_rotation_is_the_svd_projection(seed, angle, noise):
    # The quaternion projection (poses_from_homographies) against the SVD projection onto SO(3) with
    # the determinant fixed, compared as matrices: the same rotation, at any angle (0 and pi
    # included) and for matrices some way off a rotation (not so far that the nearest rotation is
    # ill-conditioned).
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=(4, 3))
    r = axis / np.linalg.norm(axis, axis=1, keepdims=True) * np.array([angle, 0.0, np.pi, 1e-9])[:, None]
    B = rotation_np(r) + noise * rng.normal(size=(4, 3, 3))
    U, _, Vt = np.linalg.svd(B)
    U[:, :, 2] *= np.linalg.det(U @ Vt)[:, None]
    got = nearest_rotation_vectors(B)
    np.testing.assert_allclose(rotation_np(got), U @ Vt, atol=1e-12)
    assert np.all(np.linalg.norm(got, axis=1) <= np.pi + 1e-12)
    # Away from pi (where r and -r are the same rotation) an exact rotation gives its own vector.
    if noise == 0.0:
        rows = [0, 1, 3] if angle < 3.1 else [1, 3]
        np.testing.assert_allclose(got[rows], r[rows], atol=1e-12)


def test_initialisation_paths(views):
    # A planar target that is not at Z = 0 (the plane is found, poses are of the object frame), and
    # a closed form whose principal point falls outside the image (three views, strong distortion:
    # replaced by the centre, as OpenCV initialises): both reach OpenCV's minimum.
    obj, img = views
    Rt, _ = cv2.Rodrigues(np.array([0.3, -0.2, 0.1]))
    tilted = [o @ Rt.T + np.array([10.0, -5.0, 20.0]) for o in obj]
    # sigma_tol off: the two starts are compared at the minimum, not where the default stops (within
    # 5e-4 sigma of it, from either side).
    ref = calibrate_camera(obj, img, SIZE, sigma_tol=0.0)
    res = calibrate_camera(tilted, img, SIZE, sigma_tol=0.0)
    assert res.converged, res.reason
    assert abs(res.rms - ref.rms) <= 1e-9
    np.testing.assert_allclose(res.camera_matrix, ref.camera_matrix, rtol=1e-8)
    # Two starts stop at the same minimum to within the ftol tests (k2 moves ~1e-7).
    np.testing.assert_allclose(res.dist_coeffs, ref.dist_coeffs, atol=1e-6)
    R0, _ = cv2.Rodrigues(ref.rvecs[4])
    R1, _ = cv2.Rodrigues(res.rvecs[4])
    np.testing.assert_allclose(R1, R0 @ Rt.T, atol=1e-8)
    obj3, img3 = synthetic_views(3, seed=5, D=np.array([-0.45, 0.2, 0.0, 0.0, 0.0]), noise=0.3)
    res = calibrate_camera(obj3, img3, SIZE)
    assert "centre" in res.init_method
    rms, *_ = cv2.calibrateCamera(f32(obj3), f32(img3), SIZE, None, None, criteria=TIGHT)
    assert res.converged and abs(res.rms - rms) <= 1e-6
    # The fallback keeps a fixed aspect ratio at 1.
    obj3, img3 = synthetic_views(3, seed=6, D=np.array([0.4, 0.0, 0.0, 0.0, 0.0]), noise=0.3)
    res = calibrate_camera(obj3, img3, SIZE, fix=("aspect_ratio",))
    assert "centre" in res.init_method
    K = res.camera_matrix
    np.testing.assert_allclose(K[1, 1], K[0, 0], rtol=1e-12)


def test_fisheye_initial_poses_from_a_given_camera():
    # Fisheye views start from the homographies of the points undistorted by the camera guess,
    # whether the guess is the standard one or the caller's (here the same matrix).
    from fitting import zhang

    obj, img = synthetic_views(4, seed=3, D=np.zeros(5))
    X, uv = np.stack(obj), np.stack(img)
    w = np.ones(X.shape[:2])
    std = zhang.initial_guess("fisheye", X[..., :2], uv, w, SIZE)
    given = zhang.initial_guess("given", X[..., :2], uv, w, SIZE, K=std.K, fisheye=True)
    pinhole = zhang.initial_guess("given", X[..., :2], uv, w, SIZE, K=std.K)
    np.testing.assert_allclose(given.poses, std.poses, rtol=1e-12, atol=1e-12)
    assert np.abs(pinhole.poses - std.poses).max() > 1e-3
    with pytest.raises(ValueError, match="mode"):
        zhang.initial_guess("given", X[..., :2], uv, w, SIZE)  # no K
    # With skew, the undistortion inverts the whole camera matrix.
    Ks = std.K.copy()
    Ks[0, 1] = 5.0
    ref = np.linalg.solve(Ks, np.c_[uv[0], np.ones(len(uv[0]))].T).T[:, :2]
    r = np.linalg.norm(ref, axis=1, keepdims=True)
    ref = ref * np.tan(np.minimum(r, np.pi / 2 * 0.95)) / r
    np.testing.assert_allclose(zhang.fisheye_undistort_guess(Ks, uv[0]),
                               ref @ Ks[:2, :2].T + Ks[:2, 2], rtol=1e-12)


def test_bad_input():
    obj, img = synthetic_views(3, seed=1)
    with pytest.raises(ValueError, match="views"):
        calibrate_camera(obj, img[:2], SIZE)
    with pytest.raises(ValueError, match="object points but"):
        calibrate_camera(obj, [img[0][:10], img[1], img[2]], SIZE)
    bad = [x.copy() for x in img]
    bad[1][3, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        calibrate_camera(obj, bad, SIZE)
    with pytest.raises(ValueError, match="distortion"):
        calibrate_camera(obj, img, SIZE, distortion="brown")
    with pytest.raises(ValueError, match="unknown parameter"):
        calibrate_camera(obj, img, SIZE, fix=("k9",))
    with pytest.raises(ValueError, match="too few|views"):
        calibrate_camera(obj[:1], img[:1], SIZE, distortion="opencv14")
    with pytest.raises(ValueError, match="views"):
        calibrate_camera(obj[:1], img[:1], SIZE)  # Zhang needs >= 2 views (zero skew)
    with pytest.raises(ValueError, match="image_size"):
        calibrate_camera(obj, img, (0, 480))
    # (height, width): corners outside the image that fit it turned (OpenCV calibrates on).
    with pytest.raises(ValueError, match=r"inside a 640 x 480 one: image_size must be \(width"):
        calibrate_camera(obj, img, SIZE[::-1])
    with pytest.raises(ValueError, match="sigma_tol"):
        calibrate_camera(obj, img, SIZE, sigma_tol=-1e-3)
    # A view whose corners are one row of the board (collinear): the closed form names it.
    obj5, img5 = synthetic_views(5, seed=2)
    row = [o[:9] for o in obj5], [p[:9] for p in img5]
    with pytest.raises(DegenerateViewsError):
        calibrate_camera(obj5[:4] + [row[0][4]], img5[:4] + [row[1][4]], SIZE)


def test_negative_focal_lengths_are_not_converged():
    from fitting.calibrate import focal_verdict

    K = np.array([[-791.0, 0, 324], [0, -786.0, 239], [0, 0, 1]])
    converged, reason = focal_verdict(True, "converged: ftol", K, "right camera's ")
    assert not converged and "right camera's focal lengths came out negative" in reason
    assert focal_verdict(True, "converged: ftol", np.abs(K)) == (True, "converged: ftol")
    assert focal_verdict(False, "max_iter", K) == (False, "max_iter")


def test_bad_options_and_guesses_are_named(views):
    # Each of these once gave numpy's or Python's own error (or was taken silently); each must name
    # the argument and the problem.
    obj, img = views
    K = K_TRUE.copy()
    cases = [
        (dict(fix=None), TypeError, "fix= must be"),
        (dict(fix=[["k1"]]), TypeError, "parameter names"),
        (dict(free=("skew",), fix=("skew",)), ValueError, "both fix= and free="),
        (dict(loss="huber", loss_scale="1"), ValueError, "loss_scale"),
        (dict(reject_outliers=True), ValueError, "reject_outliers"),
        (dict(reject_outliers="3"), ValueError, "reject_outliers"),
        (dict(max_iter=1.5), ValueError, "max_iter must be an integer"),
        (dict(xtol=-1.0), ValueError, "xtol"),
        (dict(ftol=np.nan), ValueError, "ftol"),
        (dict(camera_matrix=K[:2]), ValueError, "3 x 3"),
        (dict(camera_matrix=np.r_[K[:2], [[1.0, 0.0, 1.0]]]), ValueError, r"\[0, 0, 1\]"),
        (dict(camera_matrix=np.diag([1e-6, 1e-6, 1.0])), ValueError, "at least 1 pixel"),
        # Held at the closed form's rough guess (5 % off), reported as converged, before.
        (dict(fix=("fx",)), ValueError, "fixing fx needs an initial camera_matrix"),
        (dict(fix=("fy",)), ValueError, "fixing fy needs an initial camera_matrix"),
        (dict(fix=("fx", "aspect_ratio")), ValueError, "fixing fx needs"),
        (dict(distortion="fisheye", fix=("focal_length",)), ValueError,
         "fixing fx and fy needs an initial camera_matrix"),  # (held at max(w, h) / pi before)
        # Padded or cut to the model's count without a word, before (OpenCV raises).
        (dict(camera_matrix=K, dist_coeffs=[0.1, 0.0, 0.0]), ValueError, "3 coefficients"),
        (dict(camera_matrix=K, dist_coeffs=np.r_[np.zeros(5), 0.1, 0, 0]), ValueError,
         "extra ones are not zero"),
        # A guess's skew was kept for the whole fit, with the skew "held at 0" (OpenCV raises).
        (dict(camera_matrix=K + [[0, 3.0, 0], [0, 0, 0], [0, 0, 0]]), ValueError,
         r"skew K\[0, 1\] = 3, but the skew is held at 0 unless free=\('skew',\)"),
    ]
    for kw, error, match in cases:
        with pytest.raises(error, match=match):
            calibrate_camera(obj, img, SIZE, **kw)
    far = [p.copy() for p in img]
    far[3][2, 1] = 1e30  # overflowed in the normalisation and read as "collinear" before
    with pytest.raises(ValueError, match=r"image_points\[3\] has points far outside"):
        calibrate_camera(obj, far, SIZE)
    with pytest.raises(ValueError, match="within .* px of the origin"):
        calibrate_camera(obj, img, (10**9, 10**9))  # read as "tilt the board" before
    # Coefficients the model does not have may be given as 0 (an 8-coefficient guess, say); numpy
    # scalars, integral floats and a camera matrix with rounding below its last row are valid.
    Kr = K.copy()
    Kr[1, 0], Kr[2, 2], Kr[0, 1] = 1e-17, 1.0 + 1e-16, 1e-10
    res = calibrate_camera(obj, img, SIZE, camera_matrix=Kr, dist_coeffs=np.zeros(8),
                           max_iter=200.0, loss_scale=np.array(1.0), reject_outliers=np.float64(5))
    assert res.converged and len(res.dist_coeffs) == 5
    # A start the solver cannot evaluate (a guess with skew 1e4 puts points behind the camera): a
    # result flagged not converged that says what to check, not LAPACK's LinAlgError on NaN.
    Ks = K.copy()
    Ks[0, 1] = 1e4
    res = calibrate_camera(obj, img, SIZE, camera_matrix=Ks, free=("skew",))
    assert not res.converged and "image_size is (width, height)" in res.reason
    assert np.isnan(res.rms)
    # A too-small rejection threshold is named as a possible cause, not only the views.
    with pytest.raises(ValueError, match="threshold is too small"):
        calibrate_camera(obj, img, SIZE, reject_outliers=1.0)


def test_nearly_planar_targets_and_one_bad_view(views):
    obj, img = views
    ref = calibrate_camera(obj, img, SIZE)
    # A tilted planar target in float32 (OpenCV's type) or rounded to microns: planar within
    # rounding, rejected as "not planar" before.
    R = cv2.Rodrigues(np.array([0.3, -0.2, 0.1]))[0]
    for tilt in (lambda o: (o @ R.T + 10.0).astype(np.float32), lambda o: np.round(o @ R.T + 10, 3)):
        res = calibrate_camera([tilt(o) for o in obj], img, SIZE)
        assert res.converged
        # (the rounding moves the minimum by well under a percent of a sigma)
        dK = (res.camera_matrix - ref.camera_matrix)[[0, 1, 0, 1], [0, 1, 2, 2]]
        assert np.all(np.abs(dK) < 0.02 * ref.std_intrinsics[:4]), dK / ref.std_intrinsics[:4]
    bumpy = [o.copy() for o in obj]
    bumpy[0][:, 2] = np.random.default_rng(0).uniform(-20, 20, len(bumpy[0]))
    with pytest.raises(ValueError, match="view 0: the object points are not planar.*not supported"):
        calibrate_camera(bumpy, img, SIZE)
    # One view whose corners are a row of the board and one more corner (a bad detection) among
    # good ones: the closed form fails, and the error names the view.
    o, i = list(obj), list(img)
    o[N_VIEWS - 1], i[N_VIEWS - 1] = obj[-1][:10], img[-1][:10]
    with pytest.raises(DegenerateViewsError, match=rf"without view\(s\) \[{N_VIEWS - 1}\]"):
        calibrate_camera(o, i, SIZE)


def test_start_behind_the_camera_is_non_finite():
    # A start with the board behind the camera: the residuals are NaN (as the projection gives them),
    # the solver reports a non-finite start, and nothing is silently finite.
    from fitting.calibrate import DISTORTIONS, CameraModel, pad_views

    obj, img = synthetic_views(3, seed=1)
    X, uv, w = pad_views(obj, img)
    m = CameraModel(*DISTORTIONS["opencv5"])
    a0 = np.r_[800.0, 790.0, 320.0, 240.0, 0.0, np.zeros(5)]
    poses = np.tile(np.r_[0.0, 0.0, 0.0, 0.0, 0.0, -500.0], (3, 1))
    sol = lm.structured_lm(m, a0, poses, (X, uv, np.zeros(3)), w)
    assert int(sol.stop) == lm.NONFINITE
    assert np.all(np.isnan(sol.residuals)) and not np.isfinite(sol.cost)


def test_degenerate_parallel_boards():
    # Every board parallel to the image plane (rotations about the optical axis only): the focal
    # length trades against the distance. Without distortion the closed form sees it and raises; with
    # distortion (which mimics perspective in the homographies) the solver flags the singular system.
    poses = [(np.array([0.0, 0.0, a]), np.array([-120.0 + 5 * i, -75.0 + 2 * i, 600.0 + 20 * i]))
             for i, a in enumerate(np.linspace(-0.5, 0.5, N_VIEWS))]
    obj, img = synthetic_views(N_VIEWS, poses=poses, noise=0.1, D=np.zeros(5))
    with pytest.raises(DegenerateViewsError, match="parallel"):
        calibrate_camera(obj, img, SIZE)
    for seed in (0, 1):
        obj, img = synthetic_views(N_VIEWS, seed=seed, poses=poses, noise=0.1)
        try:
            res = calibrate_camera(obj, img, SIZE)
        except DegenerateViewsError as e:
            assert "parallel" in str(e)
        else:
            assert not res.converged and "singular" in res.reason


def test_robust_loss_and_outlier_rejection(views):
    obj, img = views
    rng = np.random.default_rng(7)
    bad = [x.copy() for x in img]
    flat = [(v, j) for v in range(N_VIEWS) for j in range(len(img[v]))]
    pick = rng.choice(len(flat), size=int(0.05 * len(flat)), replace=False)
    for k in pick:
        v, j = flat[k]
        ang = rng.uniform(0, 2 * np.pi)
        bad[v][j] += 20.0 * np.array([np.cos(ang), np.sin(ang)])
    # 13 views at 0.2 px noise give sigma(fx) ~ 1.6 px, so the yardstick is the estimate from the
    # clean corners: the robust fit must land within 0.5 px of it, OpenCV's L2 fit does not.
    clean = calibrate_camera(obj, img, SIZE)
    fx = clean.camera_matrix[0, 0]
    res_cv = cv2.calibrateCamera(f32(obj), f32(bad), SIZE, None, None, criteria=TIGHT)
    err_cv = abs(res_cv[1][0, 0] - fx)
    res = calibrate_camera(obj, bad, SIZE, loss="huber", loss_scale=1.0)
    err = abs(res.camera_matrix[0, 0] - fx)
    print(f"fx vs clean-data fit: huber {err:.3f} px, OpenCV {err_cv:.3f} px")
    assert res.converged and err < 0.5 and err_cv > 1.0
    rej = calibrate_camera(obj, bad, SIZE, reject_outliers=5.0)
    truth = {flat[k] for k in pick}
    assert truth <= set(rej.rejected)
    assert len(set(rej.rejected) - truth) <= 0.01 * len(flat)
    # Dropping 5 % of the corners moves the estimate by a fraction of its sigma.
    assert abs(rej.camera_matrix[0, 0] - fx) < rej.std_intrinsics[0]
    assert not rej.inliers[flat[pick[0]][0]][flat[pick[0]][1]]
    # A rejected corner's residual is its error at the solution that left it out (20 px), not 0.
    assert all(np.linalg.norm(rej.residuals[v][j]) > 15 for v, j in truth)
    assert abs(rej.rms - clean.rms) < 0.05
    # A whole view that fits nothing loses every corner: a clear error naming it, not a singular
    # pose block (numpy's LinAlgError before).
    wrong = [x.copy() for x in img]
    wrong[3] = wrong[3] + rng.normal(scale=40.0, size=wrong[3].shape)
    with pytest.raises(ValueError, match=r"view\(s\) \[3\]: fewer than 4 corners"):
        calibrate_camera(obj, wrong, SIZE, reject_outliers=3.0)


def test_rejection_readmits_a_corner_that_fits():
    # Each round judges every corner at the current solution: one rejected earlier (while an outlier
    # pulled the solution) that fits now comes back; the outlier stays out; then the set is stable.
    e = np.random.default_rng(0).normal(scale=0.3, size=(3, 20, 2))
    e[0, 7], e[1, 4] = [0.1, 0.0], [9.0, 0.0]
    w0 = np.ones((3, 20))
    w = w0.copy()
    w[0, 7] = 0.0
    w_new = calibrate.reject_step(e, w, w0, 3.0)
    assert w_new[0, 7] == 1 and w_new[1, 4] == 0
    assert calibrate.reject_step(e, w_new, w0, 3.0) is None
    with pytest.raises(ValueError, match=r"view\(s\) \[2\]: fewer than 4 corners"):
        e[2, 3:] = 50.0
        calibrate.reject_step(e, w_new, w0, 3.0)


def test_monte_carlo_sigma_is_honest():
    # 100 noise draws on fixed poses; the empirical spread must match the reported 1-sigma.
    poses = synthetic_poses(N_VIEWS, seed=11)
    est, std = [], []
    for k in range(100):
        obj, img = synthetic_views(N_VIEWS, seed=100 + k, noise=0.3, poses=poses)
        r = calibrate_camera(obj, img, SIZE)
        est.append([r.camera_matrix[0, 0], r.camera_matrix[0, 2], r.dist_coeffs[0]])
        std.append(r.std_intrinsics[[0, 2, 4]])
    ratio = np.std(est, axis=0, ddof=1) / np.mean(std, axis=0)
    print("empirical / reported sigma (fx, cx, k1):", ratio)
    assert np.all((ratio > 0.8) & (ratio < 1.25)), ratio


@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_monte_carlo_robust_sigma_is_honest(loss):
    # As above, with 5 % of the corners 20 px off in random directions (fresh each draw): the robust
    # sigmas (Huber's correction, `calibrate.robust_s2`) match the spread. Huber's were 2.1-2.3x too
    # large with sum(rho' s) / dof (an outlier's pull c |e| taken for its variance c^2). 200 draws:
    # the outliers make the estimates heavy-tailed (kurtosis ~4 for k1), and 100 draws put k1's
    # ratio anywhere in 0.94-1.33 (24 seeds; 1.02-1.09 over 1600 draws).
    poses = synthetic_poses(N_VIEWS, seed=11)
    rng = np.random.default_rng(3)
    est, std = [], []
    for k in range(200):
        obj, img = synthetic_views(N_VIEWS, seed=100 + k, noise=0.3, poses=poses)
        for q in rng.choice(N_VIEWS * 54, size=int(0.05 * N_VIEWS * 54), replace=False):
            ang = rng.uniform(0, 2 * np.pi)
            img[q // 54][q % 54] += 20.0 * np.array([np.cos(ang), np.sin(ang)])
        r = calibrate_camera(obj, img, SIZE, loss=loss, loss_scale=1.0)
        est.append([r.camera_matrix[0, 0], r.camera_matrix[0, 2], r.dist_coeffs[0]])
        std.append(r.std_intrinsics[[0, 2, 4]])
    ratio = np.std(est, axis=0, ddof=1) / np.mean(std, axis=0)
    print(f"{loss}, 5 % outliers: empirical / reported sigma (fx, cx, k1):", ratio)
    assert np.all((ratio > 0.8) & (ratio < 1.25)), ratio


def test_robust_scale_undefined_is_flagged():
    # For arctan with nearly every corner far beyond loss_scale, mean(psi') <= 0: the robust
    # covariance scale is not defined (NaN), and the result says so rather than report sigmas of 0.
    s = np.full(500, 100.0)
    assert np.isnan(calibrate.robust_s2(s, "arctan", 1.0, 400))
    assert np.isfinite(calibrate.robust_s2(s * 1e-4, "arctan", 1.0, 400))
    # Huber with no corner beyond loss_scale: the l2 scale.
    assert calibrate.robust_s2(s * 1e-3, "huber", 1.0, 400) == pytest.approx(0.1 * 500 / 400)
    ok, why = calibrate.robust_verdict(True, "converged", np.nan, "arctan", 400)
    assert not ok and "raise loss_scale" in why
    assert calibrate.robust_verdict(True, "converged", 0.1, "arctan", 400) == (True, "converged")


def test_robust_scale_undefined_gives_nan_sigmas(views, monkeypatch):
    # ... and every sigma is NaN then, not 0 (the shared block's were 0 next to NaN pose sigmas).
    obj, img = views
    monkeypatch.setattr(calibrate, "robust_s2", lambda *a: np.nan)
    res = calibrate_camera(obj, img, SIZE, loss="huber")
    assert not res.converged and "raise loss_scale" in res.reason
    assert np.all(np.isnan(res.std_intrinsics[:5])) and np.all(np.isnan(res.std_extrinsics))


def test_float32_caller_setting_still_float64(views):
    import jax

    obj, img = views
    with jax.enable_x64(False):
        res = calibrate_camera(obj, img, SIZE)
    ref = calibrate_camera(obj, img, SIZE)
    assert res.rms == pytest.approx(ref.rms, abs=1e-12)
    assert res.camera_matrix.dtype == np.float64


def test_hand_jacobian_matches_jacfwd():
    # The solver's chain-rule Jacobian (CameraModel.linearize_views, with its left-perturbation
    # rotation columns mapped by the per-view factor) against jacfwd of the projection
    # (diffcam.Camera), across the Taylor switch of the left Jacobian (|r|^2 = 1e-4), at r = 0 and
    # near pi, with and without the tied aspect ratio. One compiled program per model (compile time
    # dominates this test): fisheye, and opencv14, whose rational, prism and tilt terms contain every
    # term of the smaller OpenCV models.
    import jax
    import jax.numpy as jnp

    from fitting.calibrate import DISTORTIONS, CameraModel

    rng = np.random.default_rng(5)
    X = np.c_[rng.uniform(-100, 100, (20, 2)), rng.uniform(-5, 5, 20)]
    uv = rng.uniform(0, 600, (20, 2))
    axis = np.array([0.6, -0.48, 0.64])
    angles = [0.0, 1e-7, 0.0099, 0.01, 0.0101, 0.3, np.pi - 1e-3]
    poses = jnp.asarray(np.array([np.r_[t * axis, 10.0, -5.0, 600.0] for t in angles]))
    V = len(angles)
    Xs, uvs = jnp.asarray(np.broadcast_to(X, (V, 20, 3))), jnp.asarray(np.broadcast_to(uv, (V, 20, 2)))
    opts = lm.compiler_options()  # the options the solver compiles with
    for distortion in ("opencv14", "fisheye"):
        m = CameraModel(*DISTORTIONS[distortion])
        a = jnp.asarray(np.r_[800.0, 0.99, 320.0, 240.0, 1.5, rng.normal(size=m.nd) * 0.02])

        def both(tie, m=m, a=a):
            d = (Xs, uvs, jnp.full(V, tie))
            ref = jax.vmap(lambda p, X, uv, t: (m(a, p, (X, uv, t)), *jax.jacfwd(m, (0, 1))(
                a, p, (X, uv, t))))(poses, *d)
            return m.linearize_views(a, poses, d), ref

        for tie in (0.0, 1.0):
            (e, cols, T), (e2, Ja2, Jb2) = jax.jit(both, compiler_options=opts)(tie)
            np.testing.assert_allclose(e, e2, atol=1e-9)
            J = np.asarray(cols).reshape(V, m.n + 6, 2, 20).transpose(0, 3, 2, 1)  # (V, P, 2, K)
            Jb = np.einsum("vpck,vkl->vpcl", J[..., m.n:], np.asarray(T))
            for got, want in ((J[..., :m.n], Ja2), (Jb, Jb2)):
                np.testing.assert_allclose(got, want, rtol=1e-9,
                                           atol=1e-9 * float(jnp.max(jnp.abs(want))))


def test_pinhole_without_distortion_matches_opencv():
    # distortion="none" (no coefficient columns in the solver's Jacobian) against cv2.calibrateCamera
    # with every distortion term held at 0, on distortion-free views.
    obj, img = synthetic_views(12, seed=3, D=np.zeros(5))
    res = calibrate_camera(obj, img, SIZE, distortion="none", sigma_tol=0)
    flags = (cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST)
    rms, K, D, _, _ = cv2.calibrateCamera(f32(obj), f32(img), SIZE, None, None, flags=flags,
                                          criteria=TIGHT)
    assert res.converged, res.reason
    assert res.dist_coeffs.shape == (0,)
    assert abs(res.rms - rms) <= 1e-8
    np.testing.assert_allclose(res.camera_matrix, K, atol=1e-5)
    assert np.all(res.std_intrinsics[:4] > 0)


@pytest.mark.parametrize("f, depth, seed", [(420.0, 300.0, 3), (800.0, 450.0, 4)])
def test_fisheye_matches_opencv_fisheye_calibrate(f, depth, seed, monkeypatch):
    # A fisheye lens (Kannala-Brandt k1..k4) on 13 synthetic views, 0.2 px noise: the same minimum as
    # cv2.fisheye.calibrate (skew fixed, extrinsics recomputed) from diffcam's own initialisation
    # (sigma_tol off: at the minimum, as OpenCV runs with tight criteria). With f = 800 px the
    # standard start (f = max(w, h) / pi = 204) put the board behind the camera in some views (in 3
    # of 18 seeds and depths tried) until the start's poses were found about each board's centroid;
    # where that start is still not finite (below, simulated: the first solve's result replaced by
    # a non-finite one), Zhang's pinhole closed form starts it instead.
    K = np.array([[f, 0.0, 322.0], [0.0, f - 2, 236.0], [0.0, 0.0, 1.0]])
    D = np.array([0.05, -0.02, 0.01, -0.004])
    rng = np.random.default_rng(seed)
    X = board()
    obj, img = [], []
    while len(obj) < N_VIEWS:
        r = rng.normal(size=3) * 0.5
        t = np.array([rng.uniform(-100, 100), rng.uniform(-80, 80), rng.uniform(depth, 2 * depth)])
        t = t - cv2.Rodrigues(r)[0] @ X.mean(0)
        p = cv2.fisheye.projectPoints(X[None], r, t, K, D)[0][0]
        if p.min() < 5 or p[:, 0].max() > SIZE[0] - 5 or p[:, 1].max() > SIZE[1] - 5:
            continue
        obj.append(X.astype(np.float32).astype(float))
        img.append((p + rng.normal(size=p.shape) * 0.2).astype(np.float32).astype(float))
    res = calibrate_camera(obj, img, SIZE, distortion="fisheye", sigma_tol=0.0)
    assert res.converged, res.reason
    assert res.init_method != PINHOLE_START, res.init_method
    if f == 800.0:
        import equinox as eqx

        real, calls = lm.structured_lm, []

        def first_not_finite(*a, **kw):
            sol = real(*a, **kw)
            calls.append(1)
            if len(calls) == 1:
                sol = eqx.tree_at(lambda s: (s.cost, s.stop), sol, (np.nan, np.asarray(lm.NONFINITE)))
            return sol

        monkeypatch.setattr(lm, "structured_lm", first_not_finite)
        pin = calibrate_camera(obj, img, SIZE, distortion="fisheye", sigma_tol=0.0)
        assert pin.converged and pin.init_method == PINHOLE_START, (pin.init_method, pin.reason)
        assert abs(pin.rms - res.rms) <= 1e-9
        # (The pinhole closed form with free skew and a fixed principal point raised.)
        calls.clear()
        held = calibrate_camera(obj, img, SIZE, distortion="fisheye", free=("skew",),
                                fix=("principal_point",))
        assert held.converged and held.init_method == PINHOLE_START, held.reason
        monkeypatch.undo()
    flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
    # (100 iterations, not TIGHT's 1000: OpenCV's rms is the same to 1e-15 after 30 as after 1000,
    # which took 14 s with f = 800.)
    rms, K2, D2, _, _ = cv2.fisheye.calibrate([x[None].astype(np.float32) for x in obj],
                                              [x[None].astype(np.float32) for x in img], SIZE, None,
                                              None, flags=flags, criteria=(TIGHT[0], 100, TIGHT[2]))
    assert abs(res.rms - rms) <= 1e-6
    np.testing.assert_allclose(res.camera_matrix, K2, atol=1e-4)
    # The coefficients within 1e-4 of their sigma of OpenCV's (k4's sigma is 55 with f = 800: both
    # stop within 3e-4 of each other along that nearly flat direction; k1's is 0.04).
    assert np.all(np.abs(res.dist_coeffs - D2.ravel()) <= 1e-4 * res.std_intrinsics[4:8])
    assert res.dist_coeffs.shape == (4,) and res.std_intrinsics.shape == (8,)
    # The truth within 4 sigma (k3, k4 are weakly determined by 13 views: sigma ~1).
    truth = np.r_[K[0, 0], K[1, 1], K[0, 2], K[1, 2], D]
    assert np.all(np.abs(np.r_[res.camera_matrix[0, 0], res.camera_matrix[1, 1],
                               res.camera_matrix[0, 2], res.camera_matrix[1, 2], res.dist_coeffs]
                         - truth) < 4 * res.std_intrinsics)
