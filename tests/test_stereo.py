"""Rectification, triangulation and disparity/depth against OpenCV, with gradients and bad input."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from jax.test_util import check_grads

from diffcam.projection import init_undistort_rectify_map
from diffcam.stereo import (
    depth_from_disparity,
    depth_sigma,
    disparity_from_depth,
    reproject_image_to_3d,
    stereo_rectify,
    triangulate_points,
)

SIZE = (640, 480)


def random_rig(seed, vertical=False, flip=False, distortion=True):
    rng = np.random.default_rng(seed)

    def K():
        f = rng.uniform(400, 700)
        return np.array([[f, 0, rng.uniform(290, 350)], [0, f * rng.uniform(0.98, 1.02),
                                                          rng.uniform(210, 270)], [0, 0, 1.0]])

    def D():
        if not distortion:
            return np.zeros(5)
        return np.array([rng.uniform(-0.3, 0.1), rng.uniform(-0.05, 0.1),
                         *rng.uniform(-1e-3, 1e-3, 2), rng.uniform(-0.01, 0.01)])

    R, _ = cv2.Rodrigues(rng.normal(0, 0.05, 3))
    T = np.array([-100.0, rng.normal(0, 3), rng.normal(0, 3)])
    if vertical:
        T = T[[1, 0, 2]]
    if flip:
        T = -T
    return K(), D(), K(), D(), R, T


def rel(a, b):
    return np.max(np.abs(np.asarray(a) - b)) / np.max(np.abs(b))


@given(seed=st.integers(0, 10_000), vertical=st.booleans(), flip=st.booleans(),
       zero_disparity=st.booleans(), alpha=st.sampled_from([-1.0, 0.0, 0.3, 1.0]))
def test_stereo_rectify_matches_opencv(seed, vertical, flip, zero_disparity, alpha):
    K1, d1, K2, d2, R, T = random_rig(seed, vertical, flip)
    flags = cv2.CALIB_ZERO_DISPARITY if zero_disparity else 0
    ref = cv2.stereoRectify(K1, d1, K2, d2, SIZE, R, T.reshape(3, 1), flags=flags, alpha=alpha)
    out = stereo_rectify(K1, d1, K2, d2, SIZE, R, T, zero_disparity=zero_disparity, alpha=alpha,
                         return_roi=True)
    for a, b in zip(out, ref[:5]):
        assert rel(a, b) <= 1e-8
    # The valid rectangles: integer rounding of values equal to ~1e-13 px may differ by one.
    for mine, theirs in zip(out[5], ref[5:7]):
        assert np.max(np.abs(np.asarray(mine) - np.array(theirs))) <= 1


def test_stereo_rectify_rotation_vector_and_geometry():
    K1, d1, K2, d2, R, T = random_rig(3)
    R1, R2, P1, P2, Q = stereo_rectify(K1, d1, K2, d2, SIZE, cv2.Rodrigues(R)[0], T)
    R1b, *_ = stereo_rectify(K1, d1, K2, d2, SIZE, R, T)
    np.testing.assert_allclose(R1, R1b, atol=1e-12)
    # The rectified cameras differ by a pure translation along x: R2 R R1^T = I.
    np.testing.assert_allclose(np.asarray(R2) @ R @ np.asarray(R1).T, np.eye(3), atol=1e-12)
    assert abs(float(P2[1, 3])) < 1e-9 and float(P2[0, 3]) < 0


def test_stereo_rectify_alpha_without_distortion_and_new_size():
    K1, d1, K2, d2, R, T = random_rig(5, distortion=False)
    for alpha in (0.0, 0.5, 1.0):
        ref = cv2.stereoRectify(K1, None, K2, None, SIZE, R, T.reshape(3, 1), alpha=alpha,
                                newImageSize=(800, 600))
        out = stereo_rectify(K1, None, K2, None, SIZE, R, T, alpha=alpha, new_image_size=(800, 600),
                             return_roi=True)
        for a, b in zip(out, ref[:5]):
            assert rel(a, b) <= 1e-8
        for mine, theirs in zip(out[5], ref[5:7]):
            assert np.max(np.abs(np.asarray(mine) - np.array(theirs))) <= 1


def test_stereo_rectify_baseline_into_the_view_is_an_error():
    # A rig looking along its baseline (an epipole inside the image) has no planar rectification:
    # OpenCV returns rotations turned by 60-90 degrees without a word.
    K1, d1, K2, d2, R, _ = random_rig(3)
    for T, which in (([-60.0, 0.0, 100.0], "left"), ([0.5, 0.2, -100.0], "left")):
        with pytest.raises(ValueError, match=f"baseline points into the {which} camera's view: its "
                                             r"epipole \(at pixel"):
            stereo_rectify(K1, d1, K2, d2, SIZE, R, T)
    # The right camera's alone: 100 mm to the left camera's right (its epipole at infinity), turned
    # 75 degrees towards it.
    Rr = cv2.Rodrigues(np.array([0.0, np.radians(75.0), 0.0]))[0]
    with pytest.raises(ValueError, match="the right camera's view"):
        stereo_rectify(K1, d1, K2, d2, SIZE, Rr, -Rr @ [100.0, 0.0, 0.0])
    with pytest.raises(Exception, match="baseline points into"):  # (jitted: at run time)
        jax.block_until_ready(jax.jit(lambda T: stereo_rectify(K1, d1, K2, d2, SIZE, R, T))(
            jnp.array([0.5, 0.2, -100.0])))
    # A converging rig with its baseline 27 degrees out of the image plane keeps its epipoles outside.
    stereo_rectify(K1, d1, K2, d2, SIZE, np.eye(3), [-60.0, 1.0, 30.0])


def test_rectification_maps_match_opencv():
    K1, d1, K2, d2, R, T = random_rig(7)
    R1, R2, P1, P2, Q = stereo_rectify(K1, d1, K2, d2, SIZE, R, T)
    mx, my = init_undistort_rectify_map(K1, d1, R1, np.asarray(P1)[:, :3], SIZE)
    rx, ry = cv2.initUndistortRectifyMap(K1, d1, np.asarray(R1), np.asarray(P1), SIZE,
                                         cv2.CV_32FC1)
    assert np.max(np.abs(np.asarray(mx) - rx)) < 1e-2
    assert np.max(np.abs(np.asarray(my) - ry)) < 1e-2


def projections(seed=0):
    rng = np.random.default_rng(seed)
    K = np.array([[500.0, 0, 320], [0, 510, 240], [0, 0, 1]])
    P1 = K @ np.hstack([np.eye(3), np.zeros((3, 1))])
    R, _ = cv2.Rodrigues(rng.normal(0, 0.05, 3))
    P2 = K @ np.hstack([R, np.array([[-100.0], [2.0], [3.0]])])
    return P1, P2


def project(P, X):
    h = np.column_stack([X, np.ones(len(X))]) @ P.T
    return h[:, :2] / h[:, 2:]


N_PTS = 64


@given(seed=st.integers(0, 10_000), noise=st.sampled_from([0.0, 0.5, 2.0]))
def test_triangulate_dlt_matches_opencv(seed, noise):
    rng = np.random.default_rng(seed)
    P1, P2 = projections(seed % 7)
    X = np.column_stack([rng.uniform(-800, 800, N_PTS), rng.uniform(-600, 600, N_PTS),
                         rng.uniform(300, 8000, N_PTS)])
    x1 = project(P1, X) + rng.normal(0, noise, (N_PTS, 2))
    x2 = project(P2, X) + rng.normal(0, noise, (N_PTS, 2))
    ref = cv2.triangulatePoints(P1, P2, x1.T, x2.T)
    ref = (ref[:3] / ref[3]).T
    out = np.asarray(triangulate_points(P1, P2, x1, x2))
    err = np.linalg.norm(out - ref, axis=1) / np.linalg.norm(ref, axis=1)
    assert np.max(err) <= 1e-8


@pytest.mark.parametrize("method", ["dlt", "midpoint", "optimal"])
def test_triangulate_exact_points(method):
    rng = np.random.default_rng(1)
    P1, P2 = projections()
    X = np.column_stack([rng.uniform(-800, 800, 20), rng.uniform(-600, 600, 20),
                         rng.uniform(300, 8000, 20)])
    out = triangulate_points(P1, P2, project(P1, X), project(P2, X), method=method)
    np.testing.assert_allclose(out, X, rtol=1e-9)


def test_triangulate_optimal_minimises_reprojection_error():
    rng = np.random.default_rng(2)
    P1, P2 = projections()
    X = np.column_stack([rng.uniform(-800, 800, 50), rng.uniform(-600, 600, 50),
                         rng.uniform(300, 8000, 50)])
    x1 = project(P1, X) + rng.normal(0, 1.0, (50, 2))
    x2 = project(P2, X) + rng.normal(0, 1.0, (50, 2))

    def err(Y):
        Y = np.asarray(Y)
        return np.sum((project(P1, Y) - x1) ** 2, 1) + np.sum((project(P2, Y) - x2) ** 2, 1)

    e_opt = err(triangulate_points(P1, P2, x1, x2, method="optimal"))
    for m in ("dlt", "midpoint"):
        assert np.all(e_opt <= err(triangulate_points(P1, P2, x1, x2, method=m)) + 1e-9)


def test_triangulate_batched_and_float32():
    P1, P2 = projections()
    X = np.array([[10.0, -20.0, 1500.0], [100.0, 50.0, 3000.0]])
    x1, x2 = project(P1, X), project(P2, X)
    out = triangulate_points(P1, P2, np.stack([x1, x1]), np.stack([x2, x2]))
    assert out.shape == (2, 2, 3)
    for m in ("dlt", "optimal"):
        o32 = triangulate_points(P1.astype(np.float32), P2.astype(np.float32),
                                 x1.astype(np.float32), x2.astype(np.float32), method=m)
        assert o32.dtype == jnp.float32 and np.all(np.isfinite(o32))
        np.testing.assert_allclose(o32, X, rtol=1e-3)


@pytest.mark.parametrize("method", ["dlt", "midpoint", "optimal"])
def test_triangulate_undetermined_and_behind_are_flagged(method):
    # Zero disparity (parallel rays), a negative one (behind both cameras) and no baseline gave a
    # point on the baseline, NaN, 3e15 or Z = -7 without a word.
    K = np.array([[700.0, 0, 320], [0, 700, 240], [0, 0, 1]])
    P1 = K @ np.hstack([np.eye(3), np.zeros((3, 1))])
    P2 = K @ np.hstack([np.eye(3), [[-0.1], [0.0], [0.0]]])
    x1 = np.array([[320.0, 240.0], [400.0, 240.0], [300.0, 200.0]])
    x2 = x1 - [[0.0, 0.0], [-10.0, 0.0], [7.0, 0.0]]  # zero, negative, and a good disparity
    X, valid = triangulate_points(P1, P2, x1, x2, method=method, return_valid=True)
    np.testing.assert_array_equal(valid, [False, False, True])
    assert np.all(np.isnan(X[:2])) and X[2, 2] == pytest.approx(700 * 0.1 / 7, rel=1e-9)
    with pytest.raises(ValueError, match=r"not determined .* \(points \[0, 1\] of the"):
        triangulate_points(P1, P2, x1, x2, method=method)
    with pytest.raises(ValueError, match="not determined"):
        triangulate_points(P1, P1, x1, x1, method=method)  # no baseline
    with pytest.raises(Exception, match="not determined"):  # jitted: at run time
        jax.jit(lambda a: triangulate_points(P1, P2, a, x2, method=method))(x1).block_until_ready()
    # Far but determined: a tenth of a pixel at 700 m.
    far = triangulate_points(P1, P2, x1[2:], x1[2:] - [[0.1, 0.0]], method=method)
    assert far[0, 2] == pytest.approx(700.0, rel=1e-4)


def test_triangulate_midpoint_float32():
    # The midpoint's denominator a c - b^2 cancelled in float32 (5 % of the depth at 200 m).
    P1, P2 = projections()
    X = np.array([[10.0, -20.0, 10_000.0], [100.0, 50.0, 50_000.0], [0.0, 0.0, 200_000.0]])
    x1, x2 = project(P1, X), project(P2, X)
    o32 = triangulate_points(*(a.astype(np.float32) for a in (P1, P2, x1, x2)), method="midpoint")
    np.testing.assert_allclose(o32[:, 2], X[:, 2], rtol=2e-3)


@pytest.mark.parametrize("method", ["dlt", "midpoint", "optimal"])
def test_triangulate_gradients(method):
    P1, P2 = projections()
    X = np.array([[10.0, -20.0, 1500.0], [100.0, 50.0, 3000.0]])
    x1 = project(P1, X) + [[0.3, -0.2], [0.1, 0.4]]
    x2 = project(P2, X) + [[-0.2, 0.1], [0.3, -0.1]]
    f = lambda a, b, u, v: triangulate_points(a, b, u, v, method=method)
    check_grads(f, (jnp.asarray(P1), jnp.asarray(P2), jnp.asarray(x1), jnp.asarray(x2)), order=1,
                modes=("rev",), rtol=1e-4, eps=1e-5)


def rectified_rig(params):
    """Rectified projections of a rig with focal length params[0] and baseline params[1]."""
    K = jnp.array([[params[0], 0.0, 320.0], [0.0, params[0], 240.0], [0.0, 0.0, 1.0]])
    P1 = jnp.concatenate([K, jnp.zeros((3, 1))], axis=1)
    P2 = jnp.concatenate([K, (K @ jnp.array([-params[1], 0.0, 0.0]))[:, None]], axis=1)
    return P1, P2


def depth_by_formula(params, d):
    P1, P2 = rectified_rig(params)
    return depth_from_disparity(d, P1[0, 0], -P2[0, 3] / P2[0, 0])


def depth_by_triangulation(params, d):
    P1, P2 = rectified_rig(params)
    x1 = jnp.array([[300.0, 200.0]])
    return triangulate_points(P1, P2, x1, x1 - jnp.array([[d, 0.0]]))[0, 2]


def test_depth_chain_is_differentiable_and_consistent():
    params = jnp.array([520.0, 0.12])
    np.testing.assert_allclose(depth_by_formula(params, 13.0), depth_by_triangulation(params, 13.0),
                               rtol=1e-10)
    # Jitted: one compilation per derivative instead of op-by-op dispatch of the whole rectification.
    check_grads(jax.jit(lambda p: depth_by_formula(p, 13.0)), (params,), order=2)
    check_grads(jax.jit(lambda p: depth_by_triangulation(p, 13.0)), (params,), order=1,
                modes=("rev",), rtol=1e-4)
    check_grads(lambda d: depth_from_disparity(d, 520.0, 0.12), (jnp.array([3.0, 40.0]),), order=2)


@given(z=st.floats(0.1, 100.0), f=st.floats(100.0, 2000.0), B=st.floats(0.01, 1.0))
def test_depth_disparity_round_trip(z, f, B):
    d = disparity_from_depth(z, f, B)
    np.testing.assert_allclose(depth_from_disparity(d, f, B), z, rtol=1e-12)


def test_depth_invalid_and_singular_disparity():
    z = depth_from_disparity(jnp.array([0.0, -1.0, jnp.nan, 2.0]), 500.0, 0.1)
    assert np.all(np.isnan(z[:3])) and np.isclose(z[3], 25.0)
    g = jax.grad(lambda d: jnp.nansum(depth_from_disparity(d, 500.0, 0.1)))(jnp.array([0.0, 2.0]))
    assert np.all(np.isfinite(g)) and g[0] == 0
    # A baseline <= 0 (a vertical rig's -P2[0, 3] / P2[0, 0] is 0; swapped cameras give a negative
    # one) or a focal length that is not a positive number gave depths 0, negative or NaN.
    for f, B, what in ((500.0, 0.0, "baseline"), (500.0, -0.1, "baseline"), (np.nan, 0.1, "focal"),
                       (-500.0, 0.1, "focal")):
        with pytest.raises(ValueError, match=f"{what} must be finite and > 0"):
            depth_from_disparity(jnp.array([10.0]), f, B)
        with pytest.raises(ValueError, match=f"{what} must be finite and > 0"):
            depth_sigma(10.0, f, B, 0.2)
    with pytest.raises(Exception, match="baseline must be finite and > 0"):  # (jitted: run time)
        jax.jit(lambda B: depth_from_disparity(jnp.array([10.0]), 500.0, B))(0.0).block_until_ready()
    with pytest.raises(ValueError, match="positive semi-definite"):
        depth_sigma(10.0, 500.0, 0.1, 0.2, cov_focal_baseline=[[4.0, 1.0], [1.0, 1e-6]])
    # A perfectly correlated (rank-1) covariance rounded to float32 is one.
    g = np.array([1.7, 0.031])
    assert np.isfinite(depth_sigma(10.0, 500.0, 0.1, 0.2,
                                   cov_focal_baseline=np.outer(g, g).astype(np.float32)))


def test_depth_sigma_matches_monte_carlo():
    rng = np.random.default_rng(0)
    f, B, d, sd = 500.0, 0.1, 10.0, 0.2
    C = np.array([[4.0, 0.001], [0.001, 1e-6]])
    sig = float(depth_sigma(d, f, B, sd, cov_focal_baseline=C))
    fb = rng.multivariate_normal([f, B], C, 200_000)
    dd = d + rng.normal(0, sd, 200_000)
    z = fb[:, 0] * fb[:, 1] / dd
    np.testing.assert_allclose(sig, np.std(z), rtol=0.03)
    np.testing.assert_allclose(depth_sigma(d, f, B, sd), f * B / d**2 * sd, rtol=1e-12)


def test_reproject_image_to_3d_matches_opencv():
    K1, d1, K2, d2, R, T = random_rig(11)
    *_, Q = stereo_rectify(K1, d1, K2, d2, SIZE, R, T)
    rng = np.random.default_rng(0)
    disp = rng.uniform(1, 60, (12, 16)).astype(np.float32)
    ref = cv2.reprojectImageTo3D(disp, np.asarray(Q))
    out = reproject_image_to_3d(disp, Q)
    np.testing.assert_allclose(out, ref, rtol=1e-4)
    disp[0, 0] = np.nan
    assert np.all(np.isnan(reproject_image_to_3d(disp, Q)[0, 0]))


def test_bad_input():
    K1, d1, K2, d2, R, T = random_rig(1)
    P1, P2 = projections()
    x = np.zeros((3, 2))
    with pytest.raises(ValueError, match="P1"):
        triangulate_points(np.full((3, 4), np.nan), P2, x, x)
    with pytest.raises(ValueError, match="P2"):
        triangulate_points(P1, np.ones((3, 3)), x, x)
    with pytest.raises(ValueError, match="same shape"):
        triangulate_points(P1, P2, x, np.zeros((4, 2)))
    with pytest.raises(ValueError, match="method"):
        triangulate_points(P1, P2, x, x, method="svd")
    with pytest.raises(ValueError, match="K1"):
        stereo_rectify(np.full((3, 3), np.inf), d1, K2, d2, SIZE, R, T)
    with pytest.raises(ValueError, match="baseline"):
        stereo_rectify(K1, d1, K2, d2, SIZE, R, np.zeros(3))
    with pytest.raises(ValueError, match="d2"):
        stereo_rectify(K1, d1, K2, np.zeros(3), SIZE, R, T)
    with pytest.raises(ValueError, match="cov_focal_baseline"):
        depth_sigma(1.0, 1.0, 1.0, 1.0, cov_focal_baseline=np.eye(3))
    # A reflection or a scaled matrix was read as a half turn or as no rotation.
    for bad in (np.diag([1.0, 1.0, -1.0]), 2 * np.eye(3)):
        with pytest.raises(ValueError, match="R must be a rotation matrix"):
            stereo_rectify(K1, d1, K2, d2, SIZE, bad, T)
    with pytest.raises(ValueError, match="K1 must have positive focal lengths"):
        stereo_rectify(K1 * [[-1.0], [1.0], [1.0]], d1, K2, d2, SIZE, R, T)
    with pytest.raises(ValueError, match="alpha"):
        stereo_rectify(K1, d1, K2, d2, SIZE, R, T, alpha=np.nan)
