"""fit_depth_curve: stability of high degrees, error bars, the closed forms, bad input."""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from fitting.depth_curve import cross_validate, fit_depth_curve

F, B = 236.44, 6.0  # S1's fx (px) and a 6 cm baseline
N = 153  # every inverse fit uses this length (_s1_like's), so the fit compiles once per model

# Module level, so that the jit assertion and check_grads' evaluations share one compilation.
_call = jax.jit(lambda c, x: c(x))


def _s1_like(seed=0, noise=0.05, step=2.0, reps=3):
    rng = np.random.default_rng(seed)
    z = np.repeat(np.arange(20.0, 121.0, step), reps)
    d = F * B / (z + 1.5) + 0.4 + rng.normal(0, noise, z.size)
    return d, z


def test_poly_degree7_matches_float64_reference():
    d, z = _s1_like()
    curve = fit_depth_curve(d, z, model="poly", degree=7)
    # Reference: float64 least squares in numpy's own scaled basis (Polynomial.fit maps x to
    # [-1, 1]), i.e. a different basis and solver from ours.
    ref = np.polynomial.Polynomial.fit(d, z, 7)
    np.testing.assert_allclose(np.asarray(curve(d)), ref(d), rtol=1e-9)
    # The power-basis coefficients (S1 eq 11's form) reproduce the values too, and span many decades
    # as S1's printed ones do.
    c = curve.coefficients()
    np.testing.assert_allclose(np.polyval(c, d), ref(d), rtol=1e-6)
    assert np.max(np.abs(c)) / np.min(np.abs(c)) > 1e6
    # Fitting the raw Vandermonde matrix by the normal equations, the textbook way, loses it.
    V = np.vander(d, 8)
    naive = np.linalg.solve(V.T @ V, V.T @ z)
    assert np.max(np.abs(V @ naive - ref(d)) / z) > 1e-9
    assert curve.dof == z.size - 8 and bool(curve.converged)


def test_inverse_recovers_parameters_within_sigma():
    rng = np.random.default_rng(3)
    a, d0, c = F * B, -1.2, 2.0
    d = np.repeat(np.linspace(12.0, 70.0, N // 3), 3)
    z = a / (d - d0) + c + rng.normal(0, 0.1, d.size)
    curve = fit_depth_curve(d, z, model="inverse")
    p, s = curve.coefficients(), np.sqrt(np.diag(np.asarray(curve.covariance)))
    assert bool(curve.converged)
    assert np.all(np.abs(p - [a, d0, c]) < 3 * s), (p, s)
    assert np.all(s < 0.1 * np.abs([a, 1.0, c]))  # the error bars are informative
    assert abs(float(curve.sigma) - 0.1) < 0.03
    # Prediction sigma: mean part below the scatter, prediction part above it.
    sm = curve.predict_sigma(jnp.array([15.0, 60.0]), kind="mean")
    sp = curve.predict_sigma(jnp.array([15.0, 60.0]))
    assert bool(jnp.all(sm < curve.sigma)) and bool(jnp.all(sp > curve.sigma))


def test_inverse_sigma_is_calibrated_over_repeats():
    # Over independent noise draws the spread of the fitted a matches its reported sigma.
    a, d0, c = F * B, -1.2, 2.0
    d = np.linspace(12.0, 70.0, N)
    est, sig = [], []
    for seed in range(12):
        z = a / (d - d0) + c + np.random.default_rng(seed).normal(0, 0.2, d.size)
        cv = fit_depth_curve(d, z, model="inverse")
        est.append(cv.coefficients()[0])
        sig.append(float(np.sqrt(cv.covariance[0, 0])))
    ratio = np.std(est, ddof=1) / np.mean(sig)
    assert 0.5 < ratio < 1.6, ratio


def test_scale_shift_equals_ranftl_closed_form():
    rng = np.random.default_rng(4)
    z = rng.uniform(5.0, 15.0, 50)
    p = (1.0 / z - 0.02) / 0.7 + rng.normal(0, 0.002, z.size)  # relative inverse depth
    curve = fit_depth_curve(p, z, model="scale-shift")
    # Ranftl et al. eq 4: (s, t) = (sum_i m_i m_i^T)^-1 (sum_i m_i d_i), m_i = (p_i, 1), d = 1/z.
    M = np.stack([p, np.ones_like(p)], 1)
    st = np.linalg.solve(M.T @ M, M.T @ (1.0 / z))
    np.testing.assert_allclose(curve.coefficients(), st, rtol=1e-10)
    np.testing.assert_allclose(curve(p), 1.0 / (M @ st), rtol=1e-10)
    # Robust variant: outliers (4 of 50 depths wrong by a factor of 2) move the L2 fit, much less
    # the Huber one.
    z_out = z.copy()
    z_out[:4] *= 2.0
    l2 = fit_depth_curve(p, z_out, model="scale-shift").coefficients()
    hub = fit_depth_curve(p, z_out, model="scale-shift", loss="huber").coefficients()
    assert np.max(np.abs(hub - st) / np.abs(st)) < 0.2 * np.max(np.abs(l2 - st) / np.abs(st))


def test_relative_quadratic_is_s2_eq3():
    # S2 eq 3, Y = (c0 + c1 X + c2 X^2) h, on S2's own calibration numbers (Algorithm 1, lines 25-26;
    # S2 calls np.polyfit(x, y, 2), i.e. h = 1, with 4 points): we need one more point for sigma.
    x = np.array([11.8, 10.843, 10.411, 10.2, 10.05])
    y = np.array([21.0, 23.0, 26.0, 31.0, 35.0])
    curve = fit_depth_curve(x, y, model="relative-quadratic", height=35.0)
    ref = np.polyfit(x, y, 2)[::-1] / 35.0
    np.testing.assert_allclose(curve.coefficients(), ref, rtol=1e-9)
    np.testing.assert_allclose(curve(x), np.polyval(np.polyfit(x, y, 2), x), rtol=1e-10)


def test_curve_is_jittable_vmappable_differentiable():
    d, z = _s1_like()
    for kw in (dict(model="poly", degree=5), dict(model="inverse")):
        curve = fit_depth_curve(d, z, **kw)
        xs = jnp.array([15.0, 20.0, 40.0])
        # The curve is a pytree: pass it through jit as an argument.
        np.testing.assert_allclose(_call(curve, xs), jax.vmap(curve)(xs), rtol=1e-12)
        check_grads(functools.partial(_call, curve), (xs,), order=1)
        # Differentiable in its parameters too (e.g. for propagating calibration uncertainty).
        g = eqx.filter_grad(lambda c: c(30.0))(curve)
        assert bool(jnp.all(jnp.isfinite(g.params)))


def test_cross_validation_prefers_the_physical_model():
    d, z = _s1_like(noise=0.05)
    cv = cross_validate(d, z, {"linear": dict(model="poly", degree=1),
                               "poly7": dict(model="poly", degree=7),
                               "inverse": dict(model="inverse")}, folds=5, groups=z)
    assert cv["inverse"]["rmse"] < cv["poly7"]["rmse"] < cv["linear"]["rmse"]
    assert cv["linear"]["rmse"] > 5 * cv["inverse"]["rmse"]


def test_bad_input():
    d, z = _s1_like()
    with pytest.raises(ValueError, match="positive"):
        fit_depth_curve(d, -z, model="poly", degree=2)
    with pytest.raises(ValueError, match="same length"):
        fit_depth_curve(d[:-1], z, model="poly", degree=2)
    with pytest.raises(ValueError, match="degree must be below the number of points"):
        fit_depth_curve(d[:5], z[:5], model="poly", degree=5)
    with pytest.raises(ValueError, match="needs at least"):
        fit_depth_curve(d[:5], z[:5], model="poly", degree=4)
    with pytest.raises(ValueError, match="degree"):
        fit_depth_curve(d, z, model="poly")
    with pytest.raises(ValueError, match="model"):
        fit_depth_curve(d, z, model="spline")
    with pytest.raises(ValueError, match="loss"):
        fit_depth_curve(d, z, model="inverse", loss="l1")
    with pytest.raises(ValueError, match="non-finite"):
        fit_depth_curve(np.r_[d[:-1], np.nan], z, model="inverse")
    with pytest.raises(ValueError, match="distinct"):
        fit_depth_curve(np.r_[np.full(9, 3.0), 4.0], np.arange(1.0, 11.0), model="poly", degree=2)
