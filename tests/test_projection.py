"""project_points and init_undistort_rectify_map: OpenCV parity, batching, gradients, bad input."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import diffcam
from diffcam.undistort import fold_radius

N = 64


def random_setup(seed, n_coef, model="opencv"):
    rng = np.random.default_rng(seed)
    X = rng.uniform([-1, -1, 3], [1, 1, 6], size=(N, 3))
    rvec = rng.normal(size=3) * 0.3
    tvec = rng.normal(size=3) * 0.2
    K = np.array([[rng.uniform(400, 1200), 0, rng.uniform(300, 700)],
                  [0, rng.uniform(400, 1200), rng.uniform(200, 500)], [0, 0, 1]])
    if model == "fisheye":
        D = rng.normal(size=4) * np.array([0.05, 0.02, 0.01, 0.005])
    else:
        scale = np.array([0.2, 0.05, 1e-3, 1e-3, 0.01, 0.1, 0.02, 0.005, 1e-3, 1e-4, 1e-3, 1e-4,
                          0.02, 0.02])
        D = rng.normal(size=14) * scale
        D[5:8] = np.abs(D[5:8])  # keep the rational denominator away from zero
        D = D[:n_coef]
    return X, rvec, tvec, K, D


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("n_coef", [0, 4, 5, 8, 12, 14])
def test_project_points_matches_opencv(seed, n_coef):
    X, rvec, tvec, K, D = random_setup(seed, n_coef)
    ref, _ = cv2.projectPoints(X, rvec, tvec, K, D if n_coef else None)
    out = diffcam.project_points(X, rvec, tvec, K, D if n_coef else None)
    assert out.dtype == jnp.float64
    np.testing.assert_allclose(np.asarray(out), ref[:, 0], rtol=0, atol=1e-7)


@pytest.mark.parametrize("seed", range(4))
def test_fisheye_matches_opencv(seed):
    X, rvec, tvec, K, D = random_setup(seed, 4, "fisheye")
    ref, _ = cv2.fisheye.projectPoints(X[:, None], rvec, tvec, K, D)
    out = diffcam.project_points(X, rvec, tvec, K, D, model="fisheye")
    np.testing.assert_allclose(np.asarray(out), ref[:, 0], rtol=0, atol=1e-7)
    # cv2.fisheye's skew `alpha` multiplies fx; diffcam reads it from K[0, 1] = alpha * fx.
    alpha = 0.01
    ref, _ = cv2.fisheye.projectPoints(X[:, None], rvec, tvec, K, D, alpha=alpha)
    Ks = K.copy()
    Ks[0, 1] = alpha * K[0, 0]
    out = diffcam.project_points(X, rvec, tvec, Ks, D, model="fisheye")
    np.testing.assert_allclose(np.asarray(out), ref[:, 0], rtol=0, atol=1e-7)


def test_rotation_matrix_accepted_and_skew_honoured():
    X, rvec, tvec, K, D = random_setup(7, 5)
    R, _ = cv2.Rodrigues(rvec)
    a = diffcam.project_points(X, rvec, tvec, K, D)
    b = diffcam.project_points(X, R, tvec, K, D)
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-9)
    Ks = K.copy()
    Ks[0, 1] = 2.5
    c = diffcam.project_points(X, rvec, tvec, Ks, D)
    # u gains skew * y_distorted = skew * (v - cy) / fy; v is unchanged.
    expected_u = np.asarray(a)[:, 0] + 2.5 * (np.asarray(a)[:, 1] - K[1, 2]) / K[1, 1]
    np.testing.assert_allclose(np.asarray(c)[:, 0], expected_u, atol=1e-9)
    np.testing.assert_allclose(np.asarray(c)[:, 1], np.asarray(a)[:, 1], atol=1e-12)


@pytest.mark.parametrize("shape", [(N, 1), (4, N // 4), (2, 2, N // 4)])
def test_batch_shapes(shape):
    X, rvec, tvec, K, D = random_setup(1, 5)
    flat = diffcam.project_points(X, rvec, tvec, K, D)
    out = diffcam.project_points(X.reshape(shape + (3,)), rvec, tvec, K, D)
    assert out.shape == shape + (2,)
    np.testing.assert_allclose(np.asarray(out).reshape(N, 2), np.asarray(flat), atol=1e-12)


def test_opencv_vector_layouts():
    X, rvec, tvec, K, D = random_setup(2, 5)
    a = diffcam.project_points(X, rvec, tvec, K, D)
    b = diffcam.project_points(X, rvec.reshape(3, 1), tvec.reshape(1, 3), K, D.reshape(1, 5))
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=0)


# One jitted function per model with the points as an argument: every gradient check of a model
# (random and singular points, several coefficient counts of the same length) reuses its
# compilations, which are what these tests' time is made of.
_project = {m: jax.jit(lambda X, rv, tv, K_, D_, m=m: diffcam.project_points(X, rv, tv, K_, D_, model=m))
            for m in ("opencv", "fisheye")}


def _check_project_grads(model, X, rvec, tvec, K, D):
    f = _project[model]
    args = tuple(jnp.asarray(a) for a in (X, rvec, tvec, K, D))
    check_grads(f, args, order=1, modes=("fwd", "rev"), atol=1e-4, rtol=1e-5, eps=1e-6)
    jac = jax.jacrev(f, argnums=(0, 1, 2, 3, 4))(*args)
    assert all(np.all(np.isfinite(np.asarray(j))) for j in jac)


@pytest.mark.parametrize("model,n", [("opencv", 5), ("opencv", 14), ("fisheye", 4)])
def test_project_points_gradients(model, n):
    # With respect to the points, pose, camera matrix and coefficients, at a random camera and at
    # the singular points: rvec = 0 (the rotation's exp at zero) and zero distortion.
    X, rvec, tvec, K, D = random_setup(3, n, model)
    X = X[:8]
    _check_project_grads(model, X, rvec, tvec, K, D)
    _check_project_grads(model, X, np.zeros(3), tvec, K, D)
    _check_project_grads(model, X, np.zeros(3), tvec, K, np.zeros(n))


def test_gradient_wrt_points_at_the_optical_axis():
    # The fisheye model has a removable singularity at r = 0 (atan(r) / r): gradients must be finite
    # and right there (padded to the 8 points of the test above: the same compilation).
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    D = np.array([0.1, -0.02, 0.01, -0.003])
    X = np.concatenate([[[0.0, 0.0, 2.0], [1e-9, 0.0, 2.0], [0.0, -1e-12, 3.0]],
                        random_setup(5, 4, "fisheye")[0][:5]])
    _check_project_grads("fisheye", X, np.zeros(3), np.zeros(3), K, D)


def test_float32_inputs_work_without_nan():
    X, rvec, tvec, K, D = random_setup(4, 5)
    args32 = [a.astype(np.float32) for a in (X, rvec, tvec, K, D)]
    out = diffcam.project_points(*args32)
    assert out.dtype == jnp.float32
    assert np.all(np.isfinite(np.asarray(out)))
    ref = diffcam.project_points(X, rvec, tvec, K, D)
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref), atol=1e-2)
    g = jax.grad(lambda k: jnp.sum(diffcam.project_points(args32[0], args32[1], args32[2],
                                                          args32[3], k)))(jnp.asarray(args32[4]))
    assert g.dtype == jnp.float32 and np.all(np.isfinite(np.asarray(g)))


def test_points_behind_the_camera():
    X, rvec, tvec, K, D = random_setup(5, 5)
    X = X.copy()
    X[3] = [0.1, 0.2, -4.0]
    X[5] = [0.0, 0.0, 0.0]
    with pytest.raises(Exception, match="behind the camera"):
        jax.block_until_ready(diffcam.project_points(X, np.zeros(3), np.zeros(3), K, D))
    uv, valid = diffcam.project_points(X, np.zeros(3), np.zeros(3), K, D, return_valid=True)
    assert not valid[3] and not valid[5] and bool(valid[0])
    assert np.all(np.isnan(np.asarray(uv)[[3, 5]]))
    assert np.all(np.isfinite(np.asarray(uv)[np.asarray(valid)]))
    g = jax.grad(lambda P: jnp.nansum(diffcam.project_points(P, np.zeros(3), np.zeros(3), K, D,
                                                             return_valid=True)[0]))(jnp.asarray(X))
    assert np.all(np.isfinite(np.asarray(g)))


def test_points_past_the_lens_fold():
    # A strong barrel lens (k1 = -0.4): the distorted radius r (1 - 0.4 r^2) peaks at r = 0.913
    # (42.4 degrees off axis) and turns back. OpenCV projects a ray at 47.7 degrees to u = 603.8,
    # inside the 640 x 480 image, on the pixel of a ray at about 35 degrees: a plausible wrong pixel.
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    D = np.array([-0.4, 0, 0, 0, 0])
    rf = float(fold_radius(diffcam.camera_from_opencv(K, D).distortion))
    assert abs(rf - np.sqrt(1 / 1.2)) < 1e-5
    P = np.c_[[0.5, 0.9, 1.1, 1.3], np.zeros(4), np.ones(4)]
    ref = cv2.projectPoints(P, np.zeros(3), np.zeros(3), K, D)[0][:, 0]
    with pytest.raises(Exception, match="beyond the lens model's fold"):
        jax.block_until_ready(diffcam.project_points(P, np.zeros(3), np.zeros(3), K, D))
    uv, valid = diffcam.project_points(P, np.zeros(3), np.zeros(3), K, D, return_valid=True)
    np.testing.assert_array_equal(np.asarray(valid), [True, True, False, False])
    np.testing.assert_allclose(np.asarray(uv)[:2], ref[:2], atol=1e-9)
    assert np.all(np.isnan(np.asarray(uv)[2:]))
    # OpenCV's pixel for the ray past the fold is that of a ray inside it.
    rd = 1.1 * (1 - 0.4 * 1.1**2)
    r_in = min(np.roots([-0.4, 0, 1, -rd]).real, key=lambda r: abs(r - 0.7))
    assert 0 < r_in < rf and 0 <= ref[2, 0] < 640
    np.testing.assert_allclose(diffcam.project_points([r_in, 0, 1.0], np.zeros(3), np.zeros(3), K, D),
                               ref[2], atol=1e-6)
    # The undistortion map of a wider rectified view: the pixels whose rays lie past the fold map
    # nowhere (-1, the border); OpenCV maps them into the image.
    newK = np.array([[250.0, 0, 320], [0, 250, 240], [0, 0, 1]])
    mx, my = (np.asarray(m) for m in diffcam.init_undistort_rectify_map(K, D, None, newK, (640, 480)))
    rx, ry = cv2.initUndistortRectifyMap(K, D, None, newK, (640, 480), cv2.CV_32FC1)
    v, u = np.mgrid[0:480, 0:640]
    past = np.hypot((u - 320) / 250, (v - 240) / 250) >= rf
    assert 0 < past.mean() < 0.5
    assert np.all(mx[past] == -1) and np.all(my[past] == -1)
    inside = ~past & (np.hypot((u - 320) / 250, (v - 240) / 250) < rf - 1e-3)
    assert np.max(np.abs(mx[inside] - rx[inside])) < 1e-2
    assert np.mean((rx[past] >= 0) & (rx[past] < 640) & (ry[past] >= 0) & (ry[past] < 480)) > 0.5


def test_bad_input_raises_clear_errors():
    X, rvec, tvec, K, D = random_setup(6, 5)
    with pytest.raises(ValueError, match="object_points"):
        diffcam.project_points(X[:, :2], rvec, tvec, K, D)
    with pytest.raises(ValueError, match="rvec"):
        diffcam.project_points(X, np.zeros(4), tvec, K, D)
    with pytest.raises(ValueError, match="camera_matrix"):
        diffcam.project_points(X, rvec, tvec, K[:2], D)
    with pytest.raises(ValueError, match="4, 5, 8, 12 or 14"):
        diffcam.project_points(X, rvec, tvec, K, np.zeros(6))
    with pytest.raises(ValueError, match="fisheye.*4"):
        diffcam.project_points(X, rvec, tvec, K, np.zeros(5), model="fisheye")
    with pytest.raises(ValueError, match="model"):
        diffcam.project_points(X, rvec, tvec, K, D, model="kannala")
    Kn = K.copy()
    Kn[0, 0] = np.nan
    with pytest.raises(ValueError, match="camera_matrix.*non-finite"):
        diffcam.project_points(X, rvec, tvec, Kn, D)
    Dn = D.copy()
    Dn[1] = np.inf
    with pytest.raises(ValueError, match="dist_coeffs.*non-finite"):
        diffcam.project_points(X, rvec, tvec, K, Dn)
    with pytest.raises(ValueError, match="tvec.*non-finite"):
        diffcam.project_points(X, rvec, np.array([0, np.nan, 1.0]), K, D)
    with pytest.raises(ValueError, match="focal"):
        diffcam.project_points(X, rvec, tvec, np.diag([-1.0, 1.0, 1.0]), D)
    with pytest.raises(TypeError, match="object_points"):
        diffcam.project_points("points", rvec, tvec, K, D)
    # A rotation given as a matrix must be one (2 I projected plausible pixels).
    with pytest.raises(ValueError, match="rvec must be a rotation matrix"):
        diffcam.project_points(X, 2 * np.eye(3), tvec, K, D)
    with pytest.raises(ValueError, match="R must be a rotation matrix"):
        diffcam.rotation.rvec_from_matrix(np.diag([1.0, 1.0, -1.0]))


def test_traced_non_finite_parameters_raise_at_run_time():
    X, rvec, tvec, K, D = random_setup(6, 5)
    f = jax.jit(lambda D_: diffcam.project_points(X, rvec, tvec, K, D_))
    f(jnp.asarray(D))
    with pytest.raises(Exception, match="dist_coeffs contains non-finite"):
        jax.block_until_ready(f(jnp.asarray(D).at[0].set(jnp.nan)))
    # A traced camera matrix gets the host's checks too: a negative focal length, or a last row
    # other than [0, 0, 1], was used silently under jit (plausible pixels).
    g = jax.jit(lambda K_: diffcam.project_points(X, rvec, tvec, K_, D))
    u = jax.jit(lambda K_: diffcam.undistort_points(np.array([[300.0, 200.0]]), K_, D))
    for bad in (jnp.asarray(K).at[0, 0].multiply(-1.0), jnp.asarray(K).at[2, 0].set(0.1)):
        for fn in (g, u):
            with pytest.raises(Exception, match=r"camera_matrix must be finite, \[\[fx"):
                jax.block_until_ready(fn(bad))
    np.testing.assert_allclose(g(jnp.asarray(K)), diffcam.project_points(X, rvec, tvec, K, D))


MAP_SIZE = (160, 120)


@pytest.mark.parametrize("n_coef", [5, 8, 14])
def test_rectify_map_matches_opencv(n_coef):
    _, rvec, _, K, D = random_setup(8, n_coef)
    K = K * np.array([[0.25], [0.25], [1.0]])  # a 160x120 image
    R, _ = cv2.Rodrigues(rvec * 0.1)
    newK = K.copy()
    newK[0, 0] *= 0.9
    newK[1, 2] += 3.0
    mx, my = cv2.initUndistortRectifyMap(K, D, R, newK, MAP_SIZE, cv2.CV_32FC1)
    ox, oy = diffcam.init_undistort_rectify_map(K, D, R, newK, MAP_SIZE)
    assert ox.dtype == jnp.float32 and ox.shape == (MAP_SIZE[1], MAP_SIZE[0])
    scale = max(np.abs(mx).max(), np.abs(my).max())
    np.testing.assert_allclose(np.asarray(ox), mx, atol=2e-7 * scale)
    np.testing.assert_allclose(np.asarray(oy), my, atol=2e-7 * scale)


def test_fisheye_rectify_map_matches_opencv():
    _, rvec, _, K, D = random_setup(9, 4, "fisheye")
    K = K * np.array([[0.25], [0.25], [1.0]])
    R, _ = cv2.Rodrigues(rvec * 0.1)
    newK = K * np.array([[0.8], [0.8], [1.0]])
    mx, my = cv2.fisheye.initUndistortRectifyMap(K, D, R, newK, MAP_SIZE, cv2.CV_32FC1)
    ox, oy = diffcam.init_undistort_rectify_map(K, D, R, newK, MAP_SIZE, model="fisheye")
    scale = max(np.abs(mx).max(), np.abs(my).max())
    np.testing.assert_allclose(np.asarray(ox), mx, atol=2e-7 * scale)
    np.testing.assert_allclose(np.asarray(oy), my, atol=2e-7 * scale)


def test_rectify_map_defaults_and_remap():
    _, _, _, K, D = random_setup(10, 5)
    K = K * np.array([[0.25], [0.25], [1.0]])
    mx, my = diffcam.init_undistort_rectify_map(K, D, None, None, MAP_SIZE)
    ref_x, ref_y = cv2.initUndistortRectifyMap(K, D, np.eye(3), K, MAP_SIZE, cv2.CV_32FC1)
    np.testing.assert_allclose(np.asarray(mx), ref_x, atol=1e-3)
    img = (np.arange(MAP_SIZE[0] * MAP_SIZE[1]) % 251).astype(np.uint8).reshape(MAP_SIZE[::-1])
    out = cv2.remap(img, np.asarray(mx), np.asarray(my), cv2.INTER_LINEAR)
    assert out.shape == img.shape
    with pytest.raises(ValueError, match="image_size"):
        diffcam.init_undistort_rectify_map(K, D, None, None, (0, 10))
