"""structured_lm against optimistix on a small arrow-structured problem, robust losses, masks."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

from fitting import lm


@dataclasses.dataclass(frozen=True)
class Circles:
    """Points on V circles sharing a centre (shared: cx, cy, s) with per-view radius and phase."""

    def __call__(self, a, b, d):
        t = d[:, 0]
        r = b[0] * (1 + a[2] * jnp.cos(2 * t))  # an ellipse-ish shared shape parameter
        pred = jnp.stack([a[0] + r * jnp.cos(t + b[1]), a[1] + r * jnp.sin(t + b[1])], -1)
        return pred - d[:, 1:]


def _problem(seed=0, V=6, P=20):
    rng = np.random.default_rng(seed)
    a = np.array([1.0, -2.0, 0.1])
    b = np.c_[rng.uniform(1, 3, V), rng.uniform(-0.3, 0.3, V)]
    t = np.tile(np.linspace(0, 2 * np.pi, P, endpoint=False), (V, 1))
    d = np.zeros((V, P, 3))
    d[..., 0] = t
    d[..., 1:] = np.asarray(jax.vmap(Circles(), (None, 0, 0))(a, b, jnp.asarray(d)))
    d[..., 1:] += rng.normal(size=(V, P, 2)) * 0.01
    return a, b, d


def test_matches_optimistix_levenberg_marquardt():
    a, b, d = _problem()
    a0, b0 = a + np.array([0.2, -0.1, 0.05]), b * 1.1
    w = np.ones(d.shape[:2])
    sol = lm.structured_lm(Circles(), a0, b0, jnp.asarray(d), w, xtol=1e-14, ftol=1e-16)
    assert int(sol.stop) in lm.CONVERGED_CODES

    def resid(z, _):
        return jax.vmap(Circles(), (None, 0, 0))(z[:3], z[3:].reshape(b.shape), jnp.asarray(d))

    ref = optx.least_squares(resid, optx.LevenbergMarquardt(rtol=1e-12, atol=1e-12),
                             jnp.concatenate([a0, b0.ravel()]), max_steps=500)
    np.testing.assert_allclose(sol.shared, ref.value[:3], atol=1e-8)
    np.testing.assert_allclose(sol.views.ravel(), ref.value[3:], atol=1e-8)
    cost_ref = float(jnp.sum(resid(ref.value, None) ** 2))
    assert float(sol.cost) <= cost_ref * (1 + 1e-9)


def test_mask_and_padding_weights():
    a, b, d = _problem(1)
    w = np.ones(d.shape[:2])
    w[2, 10:] = 0.0
    d_bad = d.copy()
    d_bad[2, 10:, 1:] = 1e6  # padded points must not matter
    mask = np.array([1.0, 1.0, 0.0])
    a0 = a + np.array([0.2, -0.1, 0.05])
    s1 = lm.structured_lm(Circles(), a0, b, jnp.asarray(d_bad), w, mask=mask)
    assert s1.shared[2] == a0[2]
    assert np.all(np.isfinite(np.asarray(s1.shared)))
    assert np.all(np.asarray(s1.residuals)[2, 10:] == 0)


@pytest.mark.parametrize("loss", ["huber", "cauchy", "soft_l1", "arctan"])
def test_robust_rho_is_l2_near_zero_and_derivative(loss):
    s = jnp.linspace(0.0, 9.0, 50)
    rho, drho = lm.robust_rho(s, loss, 1.0)
    r0, d0 = lm.robust_rho(jnp.asarray([1e-8]), loss, 1.0)
    assert abs(float(r0[0]) - 1e-8) < 1e-14 and abs(float(d0[0]) - 1) < 1e-6
    num = jax.vmap(jax.grad(lambda x: lm.robust_rho(x, loss, 1.0)[0]))(s + 1e-3)
    np.testing.assert_allclose(lm.robust_rho(s + 1e-3, loss, 1.0)[1], num, rtol=1e-6)
    assert np.all(np.diff(np.asarray(rho)) > 0) and np.all(np.asarray(drho) <= 1 + 1e-12)


def test_nonfinite_start_is_reported():
    a, b, d = _problem()
    sol = lm.structured_lm(Circles(), a * np.nan, b, jnp.asarray(d), np.ones(d.shape[:2]))
    assert int(sol.stop) == lm.NONFINITE
    with pytest.raises(ValueError, match="loss"):
        lm.structured_lm(Circles(), a, b, jnp.asarray(d), np.ones(d.shape[:2]), loss="tukey")


def test_spd_solve_matches_numpy_and_flags_indefinite():
    # The solver's SPD solve (Gauss-Jordan without pivoting) against numpy, batched, and its NaN for a
    # matrix that is not positive definite (a rejected step, not a wrong one).
    rng = np.random.default_rng(0)
    M = rng.normal(size=(4, 7, 7))
    A = M @ np.swapaxes(M, 1, 2) + 1e-3 * np.eye(7)
    d = np.logspace(-3, 3, 7)  # badly scaled, as the pose blocks are (radians against millimetres)
    A[1] = d[:, None] * A[1] * d[None, :]
    B = rng.normal(size=(4, 7, 3))
    X = np.asarray(jax.jit(lm._spd_solve)(A, B))
    ref = np.linalg.solve(A, B)
    for x, r, a in zip(X, ref, A):  # backward error: the residual is at rounding level
        np.testing.assert_allclose(a @ x, a @ r, atol=1e-12 * np.abs(a).max() * np.abs(r).max())
    np.testing.assert_allclose(X[[0, 2, 3]], ref[[0, 2, 3]], rtol=1e-8)
    bad = A.copy()
    bad[2] -= 2 * np.linalg.eigvalsh(bad[2])[-1] * np.eye(7)  # negative definite
    X = np.asarray(jax.jit(lm._spd_solve)(bad, B))
    assert np.all(np.isnan(X[2])) and np.all(np.isfinite(X[[0, 1, 3]]))


def test_unknown_compiler_option_is_dropped(monkeypatch):
    # The XLA flags in COMPILER_OPTIONS come and go between jaxlib releases: one this jaxlib does not
    # know must cost a recompilation, not the solver.
    bogus = "xla_diffcam_test_no_such_option"
    a, b, d = _problem(2)
    w = np.ones(d.shape[:2])
    ref = lm.structured_lm(Circles(), a, b, jnp.asarray(d), w)
    dropped = set(lm._UNSUPPORTED)  # what this jaxlib has rejected already
    monkeypatch.setitem(lm.COMPILER_OPTIONS, bogus, True)
    monkeypatch.setattr(lm, "_UNSUPPORTED", set(dropped))
    opts = lm._options()
    assert bogus in opts
    monkeypatch.setattr(lm, "_lm_options", opts)
    monkeypatch.setattr(lm, "_lm", lm._build(opts))
    layout, flat = lm._pack_args(a, b, jnp.asarray(d), w, np.ones(3), 1.0, 5, 1e-12, 1e-14, 1e-12,
                                 1e-6, 0.0, float(w.size))
    with pytest.raises(Exception, match=bogus):  # the premise: this jaxlib rejects it
        lm._lm.lower(Circles(), "l2", layout, flat).compile()
    sol = lm.structured_lm(Circles(), a, b, jnp.asarray(d), w)
    assert lm._UNSUPPORTED == dropped | {bogus} and bogus not in lm._lm_options
    np.testing.assert_allclose(sol.shared, ref.shared, rtol=1e-12)
    # The probe finds it too, without a solve.
    monkeypatch.setattr(lm, "_UNSUPPORTED", set(dropped))
    assert lm.compiler_options() == {k: v for k, v in opts.items() if k != bogus}
    assert lm._UNSUPPORTED == dropped | {bogus}


@dataclasses.dataclass(frozen=True)
class NearlyCollinear:
    """Circles with a 4th shared parameter nearly collinear with the centre's x: the damped normal
    equations are close to singular (condition about 1e16 after Jacobi scaling)."""

    eps: float

    def __call__(self, a, b, d):
        t = d[:, 0]
        cx = a[0] + a[3] * (1 + self.eps * jnp.cos(3 * t))
        r = b[0] * (1 + a[2] * jnp.cos(2 * t))
        return jnp.stack([cx + r * jnp.cos(t + b[1]), a[1] + r * jnp.sin(t + b[1])], -1) - d[:, 1:]


def _nearly_singular_series(count=26):
    """A series of random nearly singular problems: `(eps, a0, b0, d)` per trial."""
    rng = np.random.default_rng(3)
    for trial in range(count):
        eps = 10.0 ** -rng.uniform(4, 13)
        a, b, d = _problem(trial % 5)
        a = np.r_[a, 0.0]
        a0 = a + rng.normal(size=4) * [0.3, 0.3, 0.1, 0.3]
        b0 = b * (1 + rng.normal(size=b.shape) * 0.2)
        yield eps, a0, b0, d


def test_nearly_singular_problem_does_not_stop_on_a_garbage_prediction():
    # Found in review: the next step's predicted decrease came out negative (-5e-4 of the cost,
    # rounding garbage at lambda ~ 1e-16) and the solver reported convergence 1e-3 above the minimum.
    *_, (eps, a0, b0, d) = _nearly_singular_series()  # the 26th of the series: it exposed it
    w = np.ones(d.shape[:2])
    run = lambda a, b, **k: lm.structured_lm(NearlyCollinear(eps), a, b, jnp.asarray(d), w, **k)
    sol = run(a0, b0)
    assert int(sol.stop) in lm.CONVERGED_CODES, lm.stop_message(sol.stop)
    # A minimum: iterating on from it, with fresh damping and no tolerances, finds nothing lower.
    more = run(sol.shared, sol.views, xtol=0.0, ftol=0.0, gtol=0.0, max_iter=400)
    assert float(more.cost) >= float(sol.cost) * (1 - 1e-10)


def test_sigma_tol_stops_within_that_fraction_of_each_sigma():
    # The sigma_tol test on the generic solver: it is what stops the iteration, and the distance that
    # is left to the minimum is below sigma_tol of each parameter's sigma, sigma^2 (J^T J)^-1 with
    # sigma^2 = cost / dof (the points of weight 0 do not count).
    a, b, d = _problem(2)
    w = np.ones(d.shape[:2])
    w[3, 12:] = 0.0
    a0, b0 = a + np.array([0.2, -0.1, 0.05]), b * 1.1
    run = lambda **k: lm.structured_lm(Circles(), a0, b0, jnp.asarray(d), w, xtol=0.0, ftol=0.0,
                                       gtol=0.0, **k)
    full = run(max_iter=100)
    assert int(full.stop) != lm.SIGMA_TOL  # off by default
    tol = 1e-2
    sol = run(sigma_tol=tol)
    assert int(sol.stop) == lm.SIGMA_TOL, lm.stop_message(sol.stop)
    assert sol.iterations < full.iterations
    n, (nv, p) = a.size, b.shape
    A = np.zeros((n + nv * p, n + nv * p))
    A[:n, :n] = full.U
    for i in range(nv):
        s = slice(n + p * i, n + p * (i + 1))
        A[s, s], A[:n, s], A[s, :n] = full.V[i], full.W[i], full.W[i].T
    sd = np.sqrt(np.diag(np.linalg.inv(A)) * float(full.cost) / (2 * w.sum() - n - nv * p))
    left = np.r_[sol.shared - full.shared, (sol.views - full.views).ravel()] / sd
    assert 0 < np.max(np.abs(left)) < tol


def test_calibrate_guard_catches_sigma_tol_stops_held_back_by_the_damping():
    # In a nearly singular problem the damping holds the weak direction back, and the damped step
    # that sigma_tol bounds can be far shorter than the distance to the minimum (found in review:
    # 1e-3 of the cost above it). calibrate_camera and stereo_calibrate then go on without the test:
    # damping_negligible must say so for every such stop in this series.
    from fitting.calibrate import _schur_parts, damping_negligible

    far = 0
    for trial, (eps, a0, b0, d) in enumerate(_nearly_singular_series()):
        w = np.ones(d.shape[:2])
        run = lambda a, b, **k: lm.structured_lm(NearlyCollinear(eps), a, b, jnp.asarray(d), w, **k)
        sol = run(a0, b0, sigma_tol=5e-4)
        if int(sol.stop) != lm.SIGMA_TOL:
            continue
        more = run(sol.shared, sol.views, xtol=0.0, ftol=0.0, gtol=0.0, max_iter=400)
        if float(sol.cost) - float(more.cost) > 1e-10 * float(more.cost):
            far += 1
            mask = np.ones(4)
            assert not damping_negligible(sol.lam, sol.U, sol.V,
                                          _schur_parts(sol.U, sol.V, sol.W, mask)), trial
    assert far >= 3  # the premise: the series has such stops
