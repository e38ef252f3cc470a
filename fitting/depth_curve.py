"""Fitting measurement -> metric distance curves, with residual statistics and error bars.

`fit_depth_curve(x, distance, model=...)` returns a `DepthCurve`, an `eqx.Module` that is callable
(jit-, vmap- and grad-able in `x` and in its parameters) and carries the parameter covariance, the
residual statistics and a prediction sigma. Models:

- `"poly"`: a polynomial of any degree (S1 eq 11 fits disparity -> distance with degree 7). Fitted
  in the Chebyshev basis of `x` mapped onto [-1, 1], where the least-squares problem is well
  conditioned; S1's printed power-basis coefficients span 1e-12 to 1e3, whose normal equations are
  hopeless in float64. `DepthCurve.coefficients()` reports the power-basis coefficients in the
  user's units (np.polyfit order) for display; evaluation always goes through the stable basis.
- `"inverse"`: the stereo model `distance = a / (d - d0) + c` (`a = f B`, `d0` a disparity offset,
  `c` a depth offset); variable projection over `d0` to start, then Levenberg-Marquardt
  (optimistix).
- `"relative-quadratic"`: S2 eq 3, `Y = (c0 + c1 X + c2 X^2) h`, with `h` the camera height
  (`height=`), from relative depth `X`.
- `"scale-shift"`: the MiDaS/DPT alignment of Ranftl et al. (2020) in inverse depth,
  `1 / z = s p + t`, least squares in closed form (their eq 4), or robust with `loss="huber"`.

`loss="huber"` is iteratively reweighted least squares with the threshold `huber_delta` times a
robust (MAD) scale of the residuals; its covariance is the usual weighted-least-squares
approximation. The covariance of `"l2"` is `sigma^2 (J^T J)^-1` with `sigma^2 = RSS / (n - p)`.
Residual statistics (`rmse`, `mae`, `max_abs_error`) are always in distance units.

Model comparison: `cross_validate` (k-fold, optionally grouped by calibration distance so that the
10 repeated samples of one distance never straddle a fold).

References: S1 eq 11; S2 eq 3; R. Ranftl et al., "Towards robust monocular depth estimation:
mixing datasets for zero-shot cross-dataset transfer", TPAMI 2020, eq 4.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from diffcam import _checks
from diffcam._custom_types import Array, Float

__all__ = ["MODELS", "DepthCurve", "cross_validate", "fit_depth_curve"]

MODELS = ("poly", "inverse", "relative-quadratic", "scale-shift")
LOSSES = ("l2", "huber")


def _chebvander(t, degree: int):
    cols = [jnp.ones_like(t)]
    if degree >= 1:
        cols.append(t)
    for _ in range(2, degree + 1):
        cols.append(2.0 * t * cols[-1] - cols[-2])
    return jnp.stack(cols, axis=-1)


class DepthCurve(eqx.Module):
    """A fitted measurement -> distance curve. Call it on measurements to get distances."""

    model: str = eqx.field(static=True)
    loss: str = eqx.field(static=True)
    degree: int = eqx.field(static=True)
    params: Float[Array, " p"]
    covariance: Float[Array, "p p"]
    sigma: Float[Array, ""]
    x_center: Float[Array, ""]
    x_scale: Float[Array, ""]
    height: Float[Array, ""]
    residuals: Float[Array, " n"]
    rmse: Float[Array, ""]
    mae: Float[Array, ""]
    max_abs_error: Float[Array, ""]
    dof: Array
    converged: Array

    # The model in its fitting space: distance for all but "scale-shift", whose fit space is
    # inverse depth.
    def _g(self, params, x):
        if self.model == "poly":
            return _chebvander((x - self.x_center) / self.x_scale, self.degree) @ params
        if self.model == "relative-quadratic":
            return self.height * (params[0] + params[1] * x + params[2] * x * x)
        if self.model == "scale-shift":
            return params[0] * x + params[1]
        return params[0] / (x - params[1]) + params[2]

    def __call__(self, x: Float[Array, "*batch"]) -> Float[Array, "*batch"]:
        """Distances at measurements `x` (elementwise)."""
        return _evaluate(self, jnp.asarray(x))

    def predict_sigma(self, x: Float[Array, "*batch"], *, kind: str = "prediction"):
        """Standard deviation of the predicted distance at `x` (delta method).

        `kind="mean"`: of the fitted curve (parameter uncertainty only); `"prediction"`: of a new
        measurement's distance (adds the residual scatter).
        """
        if kind not in ("mean", "prediction"):
            raise ValueError(f"kind must be 'mean' or 'prediction', got {kind!r}")
        return _predict_sigma(self, jnp.asarray(x), kind)

    def coefficients(self) -> np.ndarray:
        """Parameters in the user's units, as float64 numpy.

        `"poly"`: power-basis coefficients, highest degree first (np.polyfit order, S1 eq 11's
        p1..p8); `"inverse"`: `(a, d0, c)`; `"relative-quadratic"`: `(c0, c1, c2)`;
        `"scale-shift"`: `(s, t)`.
        """
        p = np.asarray(self.params, np.float64)
        if self.model != "poly":
            return p
        cheb = np.polynomial.Chebyshev(p, domain=[float(self.x_center - self.x_scale),
                                                  float(self.x_center + self.x_scale)])
        return cheb.convert(kind=np.polynomial.Polynomial, domain=[-1, 1], window=[-1, 1]).coef[::-1]


# Evaluation is jitted at module level with the curve as an argument (a pytree: model, loss and
# degree are static fields), so each (model, degree, shape of x) compiles once; calling the curve
# eagerly would dispatch and compile every primitive of the vectorised model one by one.
@eqx.filter_jit
def _evaluate(curve: DepthCurve, x):
    g = jnp.vectorize(lambda xi: curve._g(curve.params, xi))(x)
    return 1.0 / g if curve.model == "scale-shift" else g


@eqx.filter_jit
def _predict_sigma(curve: DepthCurve, x, kind: str):
    def one(xi):
        j = jax.grad(curve._g)(curve.params, xi)
        var = j @ curve.covariance @ j
        if kind == "prediction":
            var = var + curve.sigma**2
        s = jnp.sqrt(var)
        if curve.model == "scale-shift":
            s = s / curve._g(curve.params, xi) ** 2  # d(1/g) = -dg / g^2
        return s

    return jnp.vectorize(one)(x)


def _vec(x, name):
    a = _checks.check_finite(_checks.as_float_array(x, name), name)
    if a.ndim != 1:
        raise ValueError(f"{name} must be a 1-D array, got shape {tuple(a.shape)}")
    return a


def _validate(x, distance, weights=None):
    x, d = _vec(x, "x"), _vec(distance, "distance")
    if x.shape != d.shape:
        raise ValueError(f"x and distance must have the same length, got {x.shape[0]} and "
                         f"{d.shape[0]}")
    # The checks run in numpy: the inputs are concrete here, and eager jnp ops would compile one
    # small program per primitive and array length.
    if not np.all(np.asarray(d) > 0):
        raise ValueError(f"distances must be positive, got min {float(np.min(np.asarray(d)))}")
    if weights is not None:
        w = _vec(weights, "weights")
        if w.shape != x.shape:
            raise ValueError(f"weights must have the length of x ({x.shape[0]}), got {w.shape[0]}")
        if not np.all(np.asarray(w) >= 0):
            raise ValueError("weights must be non-negative (zero excludes a point)")
    else:
        w = jnp.asarray(np.ones(x.shape, x.dtype))
    return x, d, w


def _wls(A, y, w):
    sw = jnp.sqrt(w)
    beta, *_ = jnp.linalg.lstsq(A * sw[:, None], y * sw)
    return beta


def fit_depth_curve(x, distance, *, model: str = "poly", degree: int | None = None,
                    loss: str = "l2", huber_delta: float = 1.345, height=None, weights=None,
                    max_iter: int = 50) -> DepthCurve:
    """Fit a measurement -> distance curve.

    **Arguments:**

    - `x`: `(n,)` measurements: disparity (`"poly"`, `"inverse"`), relative depth (`"relative-
      quadratic"`) or relative inverse depth, e.g. a MiDaS output (`"scale-shift"`).
    - `distance`: `(n,)` true distances, `> 0`.
    - `model`: one of `"poly"`, `"inverse"`, `"relative-quadratic"`, `"scale-shift"`.
    - `degree`: the polynomial degree (`"poly"` only; required there).
    - `loss`: `"l2"` or `"huber"` (IRLS).
    - `huber_delta`: the Huber threshold in units of the robust residual scale.
    - `height`: S2's camera height `h` (`"relative-quadratic"` only; default 1).
    - `weights`: optional `(n,)` positive weights (inverse variances).
    - `max_iter`: iterations of IRLS (`"huber"`).

    **Returns:** a `DepthCurve`. Raises `ValueError` on mismatched lengths, non-positive distances,
    or fewer points than parameters plus one (the residual sigma needs one degree of freedom).
    """
    if model not in MODELS:
        raise ValueError(f"model must be one of {MODELS}, got {model!r}")
    if loss not in LOSSES:
        raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")
    x, d, w0 = _validate(x, distance, weights)
    used = np.asarray(w0) > 0
    n = int(used.sum())
    if model == "poly":
        if degree is None or not isinstance(degree, (int, np.integer)) or degree < 0:
            raise ValueError(f"model='poly' needs a non-negative integer degree, got {degree!r}")
        degree = int(degree)
        if degree >= n:
            raise ValueError(f"degree {degree} needs more than {degree + 1} points, got {n}: "
                             "degree must be below the number of points")
        if np.unique(np.asarray(x)[used]).size <= degree:
            raise ValueError(f"degree {degree} needs at least {degree + 1} distinct x values, got "
                             f"{np.unique(np.asarray(x)[used]).size}")
    elif degree is not None:
        raise ValueError(f"degree is only used by model='poly', got degree={degree} for {model!r}")
    if height is not None and model != "relative-quadratic":
        raise ValueError("height is only used by model='relative-quadratic'")
    p = {"poly": (degree or 0) + 1, "inverse": 3, "relative-quadratic": 3, "scale-shift": 2}[model]
    if n <= p:
        raise ValueError(f"model {model!r} has {p} parameters and needs at least {p + 1} points "
                         f"(one degree of freedom for the residual sigma), got {n}")

    dtype = x.dtype
    xu = np.asarray(x)[used]
    lo, hi = xu.min(), xu.max()
    center = (lo + hi) / 2 if model == "poly" else 0.0
    scale = ((hi - lo) / 2 if hi > lo else 1.0) if model == "poly" else 1.0
    center, scale = jnp.asarray(center, dtype), jnp.asarray(scale, dtype)
    h = jnp.asarray(1.0 if height is None else height, dtype)
    if model == "relative-quadratic" and not float(h) > 0:
        raise ValueError(f"height must be positive, got {height}")

    return _fit(model, loss, degree or 0, int(max_iter), x, d, w0, center, scale, h,
                jnp.asarray(huber_delta, dtype))


@eqx.filter_jit
def _fit(model, loss, degree, max_iter, x, d, w0, center, scale, h, huber_delta):
    # One jitted body per (model, loss, degree, n): zero weights exclude points (cross_validate
    # uses that to keep every fold at the same shape, hence one compilation).
    dtype = x.dtype
    p = {"poly": degree + 1, "inverse": 3, "relative-quadratic": 3, "scale-shift": 2}[model]
    n_eff = jnp.sum(w0 > 0)
    lo = jnp.min(jnp.where(w0 > 0, x, jnp.inf))
    hi = jnp.max(jnp.where(w0 > 0, x, -jnp.inf))
    proto = DepthCurve(model=model, loss=loss, degree=degree, params=jnp.zeros(p, dtype),
                       covariance=jnp.zeros((p, p), dtype), sigma=jnp.zeros((), dtype),
                       x_center=center, x_scale=scale, height=h, residuals=jnp.zeros_like(x),
                       rmse=jnp.zeros((), dtype), mae=jnp.zeros((), dtype),
                       max_abs_error=jnp.zeros((), dtype), dof=n_eff - p,
                       converged=jnp.ones((), bool))
    y = 1.0 / d if model == "scale-shift" else d  # fit-space targets
    g_all = jax.vmap(proto._g, in_axes=(None, 0))

    if model == "inverse":
        def solve(w, beta0):
            return _fit_inverse(x, y, w, beta0)

        beta, ok = solve(w0, _init_inverse(x, y, w0))
    else:
        A = jax.jacfwd(g_all)(jnp.zeros(p, dtype), x)  # linear models: the design matrix

        def solve(w, beta0):
            return _wls(A, y, w), jnp.ones((), bool)

        beta, ok = solve(w0, None)

    def robust_scale(r):
        # 1.4826 * median |r| over the points in use (zero-weight points sorted to the end).
        a = jnp.sort(jnp.where(w0 > 0, jnp.abs(r), jnp.inf))
        k = n_eff - 1
        med = jnp.where(k % 2 == 0, a[k // 2], 0.5 * (a[k // 2] + a[(k + 1) // 2]))
        return 1.4826 * med

    w = w0
    if loss == "huber":
        def cond(c):
            i, _, _, _, step = c
            return (i < max_iter) & (step > 1e-12)

        def body(c):
            i, beta, w, ok, _ = c
            r = y - g_all(beta, x)
            s = robust_scale(r)
            s = jnp.where(s > 0, s, jnp.finfo(dtype).eps * (1 + jnp.max(jnp.abs(y))))
            w_new = w0 * jnp.minimum(1.0, huber_delta * s / jnp.maximum(jnp.abs(r), 1e-300))
            beta_new, ok = solve(w_new, beta)
            step = jnp.max(jnp.abs(beta_new - beta) / (1 + jnp.abs(beta)))
            return i + 1, beta_new, w_new, ok, step

        _, beta, w, ok, _ = jax.lax.while_loop(
            cond, body, (0, beta, w0, ok, jnp.asarray(jnp.inf, dtype)))

    r = y - g_all(beta, x)
    J = jax.jacfwd(g_all)(beta, x)
    if loss == "l2":
        sigma2 = jnp.sum(w * r * r) / (n_eff - p)
    else:
        sigma2 = robust_scale(r) ** 2
    cov = sigma2 * jnp.linalg.pinv(J.T @ (J * w[:, None]))
    curve = eqx.tree_at(lambda c: (c.params, c.covariance, c.sigma), proto,
                        (beta, cov, jnp.sqrt(sigma2)))
    res = jnp.where(w0 > 0, d - curve(x), 0.0)
    ok = ok & jnp.all(jnp.isfinite(res))
    if model == "inverse":  # the pole must lie outside the data
        ok = ok & ((beta[1] < lo) | (beta[1] > hi))
    used = w0 > 0
    rmse = jnp.sqrt(jnp.sum(res**2) / n_eff)
    return eqx.tree_at(
        lambda c: (c.residuals, c.rmse, c.mae, c.max_abs_error, c.converged), curve,
        (res, rmse, jnp.sum(jnp.abs(res)) / n_eff, jnp.max(jnp.where(used, jnp.abs(res), 0.0)),
         ok))


def _inverse_linear(x, y, w, d0):
    A = jnp.stack([1.0 / (x - d0), jnp.ones_like(x)], axis=-1)
    ac = _wls(A, y, w)
    r = y - A @ ac
    return ac, jnp.sum(w * r * r)


def _init_inverse(x, y, w):
    # Variable projection: for a fixed pole d0 the model is linear in (a, c). Scan poles on both
    # sides of the data (a > 0 curves have the pole below it) on a log grid of gaps.
    lo = jnp.min(jnp.where(w > 0, x, jnp.inf))
    hi = jnp.max(jnp.where(w > 0, x, -jnp.inf))
    span = jnp.where(hi > lo, hi - lo, 1.0)
    gaps = span * jnp.logspace(-3, 3, 121, dtype=x.dtype)
    d0s = jnp.concatenate([lo - gaps, hi + gaps])
    acs, rss = jax.vmap(lambda d0: _inverse_linear(x, y, w, d0))(d0s)
    i = jnp.argmin(jnp.where(jnp.isfinite(rss), rss, jnp.inf))
    return jnp.stack([acs[i, 0], d0s[i], acs[i, 1]])


_LM = optx.LevenbergMarquardt(rtol=1e-12, atol=1e-12)


def _inverse_resid(u, args):
    x, y, sw, scale = args
    a, d0, c = u * scale
    return sw * (y - (a / (x - d0) + c))


def _fit_inverse(x, y, w, beta0):
    # Solve in units where all three parameters are O(1), so LM's damping is well scaled.
    scale = jnp.maximum(jnp.abs(beta0), jnp.array([1e-12, 1.0, 1.0]) * jnp.max(jnp.abs(beta0)))
    sol = optx.least_squares(_inverse_resid, _LM, beta0 / scale, args=(x, y, jnp.sqrt(w), scale),
                             max_steps=500, throw=False)
    return sol.value * scale, sol.result == optx.RESULTS.successful


def cross_validate(x, distance, specs: dict, *, folds: int = 5, groups=None, seed: int = 0) -> dict:
    """k-fold cross-validated error of several model specifications on the same folds.

    **Arguments:**

    - `x`, `distance`: the calibration data.
    - `specs`: `{name: kwargs for fit_depth_curve}`, e.g.
      `{"linear": dict(model="poly", degree=1), "inverse": dict(model="inverse")}`.
    - `folds`: number of folds.
    - `groups`: optional `(n,)` labels (e.g. the true distance); all samples of a label fall in the
      same fold, so repeated samples of one set-up never sit on both sides.
    - `seed`: the fold shuffle.

    **Returns:** `{name: {"rmse": held-out RMSE, "mae": ..., "fold_rmse": [...]}}` in distance units.
    """
    x, d, _ = _validate(x, distance)
    n = x.shape[0]
    labels = np.arange(n) if groups is None else np.asarray(groups)
    if labels.shape != (n,):
        raise ValueError(f"groups must have the length of x ({n}), got shape {labels.shape}")
    uniq = np.unique(labels)
    if folds < 2 or folds > uniq.size:
        raise ValueError(f"folds must be in [2, {uniq.size}] (the number of groups), got {folds}")
    rng = np.random.default_rng(seed)
    fold_of_group = dict(zip(uniq.tolist(), rng.permutation(np.arange(uniq.size) % folds).tolist()))
    fold = np.array([fold_of_group[g] for g in labels.tolist()])
    out = {}
    xn, dn = np.asarray(x), np.asarray(d)
    for name, kw in specs.items():
        errs, fold_rmse = [], []
        for k in range(folds):
            tr, te = fold != k, fold == k
            # Held-out points get zero weight: every fold keeps the full shape, one compilation.
            curve = fit_depth_curve(xn, dn, weights=tr.astype(np.float64), **kw)
            e = dn[te] - np.asarray(curve(xn[te]))
            errs.append(e)
            fold_rmse.append(float(np.sqrt(np.mean(e**2))))
        e = np.concatenate(errs)
        out[name] = {"rmse": float(np.sqrt(np.mean(e**2))), "mae": float(np.mean(np.abs(e))),
                     "fold_rmse": fold_rmse}
    return out
