"""Rotations and poses: OpenCV parity, group axioms, exp/log round trips, gradients at 0 and near pi."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from jax.test_util import check_grads

from diffcam import rotation

# Module-level jitted functions: each shape compiles once for the whole file.
_rodrigues = jax.jit(rotation.rodrigues)
_log = jax.jit(rotation.rvec_from_matrix)
_log_at = jax.jit(lambda d, R0: rotation.rvec_from_matrix(R0 @ rotation.rodrigues(d)))
_se3_round_trip = jax.jit(lambda t: rotation.se3_log(rotation.se3_exp(t)))

finite = st.floats(-1.0, 1.0, allow_nan=False)
axis3 = st.tuples(finite, finite, finite).filter(lambda v: np.linalg.norm(v) > 1e-3)
batch_shapes = st.sampled_from([(), (1,), (5,), (2, 3)])


def _rvecs(axis, angle, shape):
    a = np.asarray(axis) / np.linalg.norm(axis)
    return np.broadcast_to(a * angle, shape + (3,)).copy()


@given(axis3, st.floats(0.0, np.pi - 1e-6), batch_shapes)
def test_exp_log_round_trip(axis, angle, shape):
    rv = _rvecs(axis, angle, shape)
    back = _log(_rodrigues(jnp.asarray(rv)))
    np.testing.assert_allclose(np.asarray(back), rv, atol=1e-8)


@given(axis3, st.sampled_from([0.0, 1e-9, 1e-7, 1e-3, 1.0, 3.0, np.pi - 1e-7]))
def test_rodrigues_matches_opencv(axis, angle):
    rv = _rvecs(axis, angle, ())
    R_cv, _ = cv2.Rodrigues(rv)
    np.testing.assert_allclose(np.asarray(_rodrigues(jnp.asarray(rv))), R_cv, atol=1e-12)


@given(axis3, st.floats(1e-3, np.pi - 1e-3))
def test_log_matches_opencv(axis, angle):
    rv = _rvecs(axis, angle, ())
    R, _ = cv2.Rodrigues(rv)
    rv_cv, _ = cv2.Rodrigues(R)
    np.testing.assert_allclose(np.asarray(_log(jnp.asarray(R))), rv_cv[:, 0],
                               atol=1e-9)


def test_log_near_pi_is_a_valid_inverse():
    # Near pi the rotation vector is ill-determined in sign; exp(log(R)) must still give R back.
    for eps in (0.0, 1e-12, 1e-8, 1e-5):
        rv = np.array([0.3, -0.5, 0.81]) / np.linalg.norm([0.3, -0.5, 0.81]) * (np.pi - eps)
        R = rotation.rodrigues(jnp.asarray(rv))
        back = rotation.rodrigues(rotation.rvec_from_matrix(R))
        np.testing.assert_allclose(np.asarray(back), np.asarray(R), atol=1e-9)
        assert np.linalg.norm(np.asarray(rotation.rvec_from_matrix(R))) <= np.pi + 1e-12


@pytest.mark.parametrize("rv", [np.zeros(3), np.array([1e-9, -2e-9, 5e-10]),
                                np.array([0.2, -0.1, 0.4]), np.array([0.0, 0.0, np.pi - 1e-4])])
def test_rodrigues_gradients(rv):
    check_grads(_rodrigues, (jnp.asarray(rv),), order=1, modes=("fwd", "rev"), atol=1e-6,
                rtol=1e-6)
    J = jax.jit(jax.jacfwd(rotation.rodrigues))(jnp.asarray(rv))
    assert np.all(np.isfinite(np.asarray(J)))


@pytest.mark.parametrize("rv0", [np.zeros(3), np.array([0.2, -0.1, 0.4]),
                                 np.array([0.0, 0.6, np.pi - 1e-3])])
def test_log_gradients_on_the_manifold(rv0):
    # Differentiate log(R0 exp(delta)) in the tangent delta: finite at the identity and near pi.
    R0 = rotation.rodrigues(jnp.asarray(rv0))
    f = lambda d: _log_at(d, R0)
    d0 = jnp.zeros(3)
    J = jax.jacfwd(f)(d0)
    assert np.all(np.isfinite(np.asarray(J)))
    check_grads(f, (d0 + 1e-3,), order=1, modes=("fwd", "rev"), atol=1e-5, rtol=1e-5)


def test_float32_no_nan():
    rv = jnp.zeros(3, dtype=jnp.float32)
    R = rotation.rodrigues(rv)
    assert R.dtype == jnp.float32
    g = jax.grad(lambda r: jnp.sum(rotation.rodrigues(r) ** 2 * jnp.arange(9.0).reshape(3, 3)))(rv)
    assert np.all(np.isfinite(np.asarray(g)))
    assert np.all(np.isfinite(np.asarray(rotation.rvec_from_matrix(jnp.eye(3, dtype=jnp.float32)))))


@given(st.lists(st.tuples(axis3, st.floats(0, 3.0), finite, finite, finite), min_size=3,
                max_size=3))
def test_pose_group_axioms(params):
    Ts = [rotation.pose_matrix(jnp.asarray(_rvecs(a, ang, ())), jnp.array([x, y, z]))
          for a, ang, x, y, z in params]
    A, B, C = Ts
    eye = np.eye(4)
    np.testing.assert_allclose(np.asarray(rotation.compose(A, rotation.inverse(A))), eye,
                               atol=1e-12)
    np.testing.assert_allclose(
        np.asarray(rotation.compose(rotation.compose(A, B), C)),
        np.asarray(rotation.compose(A, rotation.compose(B, C))), atol=1e-12)
    X = jnp.array([[0.1, 0.2, 0.3], [-1.0, 2.0, 0.5]])
    np.testing.assert_allclose(
        np.asarray(rotation.transform_points(rotation.compose(A, B), X)),
        np.asarray(rotation.transform_points(A, rotation.transform_points(B, X))), atol=1e-12)
    rv, t = rotation.pose_to_rvec_tvec(A)
    np.testing.assert_allclose(np.asarray(rotation.pose_matrix(rv, t)), np.asarray(A), atol=1e-10)


@given(st.tuples(finite, finite, finite, finite, finite, finite), batch_shapes)
def test_se3_exp_log_round_trip(tw, shape):
    twist = jnp.broadcast_to(jnp.asarray(tw) * jnp.array([1, 1, 1, 2, 2, 2.0]), shape + (6,))
    np.testing.assert_allclose(np.asarray(_se3_round_trip(twist)), np.asarray(twist), atol=1e-9)


def test_pose_batch_broadcast():
    rv = jnp.zeros((4, 3)).at[:, 2].set(jnp.linspace(0, 1, 4))
    T = rotation.pose_matrix(rv, jnp.array([1.0, 2.0, 3.0]))
    assert T.shape == (4, 4, 4)
    np.testing.assert_allclose(np.asarray(T[:, :3, 3]), np.tile([1.0, 2.0, 3.0], (4, 1)))
