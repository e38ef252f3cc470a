"""Undistortion: inverting a distortion model point by point, to convergence.

`D(x) = x_d` is solved for the undistorted normalised point `x` by Newton's method, vectorised over
all points. Two stages:

1. A fast path of `fast_steps` plain Newton steps from `x = x_d`, written on separate x / y arrays and
   packed into one complex output so that XLA fuses the whole thing into a single pass over memory
   (this is what makes it faster than OpenCV's fixed-point iteration while converging to 1e-12 px).
2. For the points the fast path did not bring under `tol`, a damped Newton iteration in a
   `lax.while_loop` (it runs zero times when every point converged): each point keeps its own step
   length, a step that does not reduce the pixel residual is rejected and halved.

A point is *converged* when its re-projection residual, in pixels, is below `tol`, the Jacobian
determinant at the solution is positive, and the solution lies inside the model's invertible region:
closer to the optical axis than the first fold of the radial profile `r -> rho(r)` (where `rho'`
vanishes, or a rational denominator does). Past such a fold a strong barrel lens maps two undistorted
radii to one pixel and the far solution is not the physical one. Unconverged points come back as NaN
with `converged = False`; never as plausible numbers.

Gradients use the implicit function theorem: at the solution, `J_x dx = dx_d - (dD/dtheta) dtheta`,
evaluated once there, instead of differentiating through the iterations.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax

from ._custom_types import Array, Bool, Float
from ._fusion import fenced
from .distortion import AbstractDistortion
from .pinhole import Intrinsics


def _value_and_jacobian(dist: AbstractDistortion, x, y):
    """D(x, y) and its Jacobian entries for every point, by two JVPs (the map is pointwise)."""
    o, z = jnp.ones_like(x), jnp.zeros_like(x)
    (u, v), (a, c) = jax.jvp(dist.distort_xy, (x, y), (o, z))
    _, (b, d) = jax.jvp(dist.distort_xy, (x, y), (z, o))
    return u, v, a, b, c, d  # J = [[a, b], [c, d]]


def _solve2(a, b, c, d, rx, ry):
    det = a * d - b * c
    det_safe = jnp.where(det == 0, 1.0, det)
    return (d * rx - b * ry) / det_safe, (a * ry - c * rx) / det_safe


def default_tol(dtype) -> float:
    """Default pixel tolerance: 1e-9 px in float64, 1e-3 px in float32."""
    return 1e-9 if jnp.finfo(dtype).bits >= 64 else 1e-3


def _px_err2(K: Intrinsics, rx, ry):
    ex = K.fx * rx + K.skew * ry
    ey = K.fy * ry
    return ex * ex + ey * ey


def _accept(dist, K, xd, yd, x, y, tol2, r_fold2):
    """The solution as one complex array, NaN where it is not a converged, physical preimage."""
    u, v, a, b, c, d = _value_and_jacobian(dist, x, y)
    ok = (_px_err2(K, u - xd, v - yd) <= tol2) & (a * d - b * c > 0) & (x * x + y * y < r_fold2)
    ok = ok & jnp.isfinite(x) & jnp.isfinite(y)
    nan = jnp.full_like(x, jnp.nan)
    return lax.complex(jnp.where(ok, x, nan), jnp.where(ok, y, nan))


def _fast_newton(dist, K, xd, yd, steps, tol2, r_fold2):
    x, y = xd, yd
    for _ in range(steps):
        u, v, a, b, c, d = _value_and_jacobian(dist, x, y)
        sx, sy = _solve2(a, b, c, d, u - xd, v - yd)
        x, y = x - sx, y - sy
    # A single complex output keeps XLA from splitting the unrolled steps into many memory passes.
    return _accept(dist, K, xd, yd, x, y, tol2, r_fold2)


def _damped_newton(dist, K, xd, yd, z, tol2, r_fold2, max_iter):
    """Damped Newton for the points the fast path left as NaN, restarted from the distorted point."""
    bad = jnp.isnan(jnp.real(z))
    x, y = jnp.where(bad, xd, jnp.real(z)), jnp.where(bad, yd, jnp.imag(z))
    # Converged points get e2 = 0, which no trial step can beat: they stay as they are.
    e2 = jnp.where(bad, jnp.inf, 0.0)
    state = (0, x, y, e2, jnp.ones_like(x))

    def cond(s):
        return (s[0] < max_iter) & jnp.any(s[3] > tol2)

    def body(s):
        it, x, y, e2, step = s
        u, v, a, b, c, d = _value_and_jacobian(dist, x, y)
        sx, sy = _solve2(a, b, c, d, u - xd, v - yd)
        xt, yt = x - step * sx, y - step * sy
        ut, vt, _, _, _, _ = _value_and_jacobian(dist, xt, yt)
        e2t = _px_err2(K, ut - xd, vt - yd)
        # A restarted point (e2 = inf) first takes the residual at its starting point.
        e2_now = jnp.where(jnp.isinf(e2), _px_err2(K, u - xd, v - yd), e2)
        acc = (e2t < e2_now) & jnp.isfinite(e2t)
        step = jnp.where(acc, jnp.minimum(1.0, 2.0 * step), 0.5 * step)
        return (it + 1, jnp.where(acc, xt, x), jnp.where(acc, yt, y), jnp.where(acc, e2t, e2_now),
                step)

    _, x, y, _, _ = lax.while_loop(cond, body, state)
    return _accept(dist, K, xd, yd, x, y, tol2, r_fold2)


def fold_radius(dist: AbstractDistortion, grid: int = 1024, levels: int = 2):
    """First undistorted radius where the radial profile stops increasing (inf if it never does).

    The search covers every ray in front of the camera: a grid uniform in the field angle
    `theta = atan(r)` up to 89.9 degrees brackets the first fold, and each further level re-grids the
    bracketing cell (`grid` points again), so the fold is located to `89.9 deg / grid**levels` (about
    1e-4 deg by default; the bracket's inner end is kept, so the test errs on the safe side) in a few
    vectorised passes. It depends on the lens only, not on the points.
    """
    def ok(theta):
        r = jnp.tan(theta)
        slope = jax.jvp(dist.radial_profile, (r,), (jnp.ones_like(r),))[1]
        return (slope > 0) & jnp.isfinite(dist.radial_profile(r))

    leaves = jax.tree_util.tree_leaves(dist)
    dtype = leaves[0].dtype if leaves else jnp.result_type(float)
    lo = jnp.zeros((), dtype)
    hi = jnp.asarray(jnp.deg2rad(89.9), dtype)
    any_bad = ~jnp.all(ok(jnp.linspace(lo, hi, grid + 1, dtype=dtype)[1:]))
    for _ in range(levels):
        t = jnp.linspace(lo, hi, grid + 1, dtype=dtype)[1:]
        good = ok(t)
        first_bad = jnp.where(jnp.all(good), grid - 1, jnp.argmin(good))
        hi = t[first_bad]
        lo = jnp.where(first_bad > 0, t[jnp.maximum(first_bad - 1, 0)], lo)
    return jnp.where(any_bad, jnp.tan(lo), jnp.inf)


@eqx.filter_custom_jvp
def _implicit(x_star, dist, xd):
    return x_star


@_implicit.def_jvp
def _implicit_jvp(primals, tangents):
    x_star, dist, xd = primals
    _, t_dist, t_xd = tangents
    # D(x*(theta, x_d); theta) = x_d  =>  J dx* = dx_d - (dD/dtheta) dtheta. Unconverged points (NaN)
    # get a zero tangent, computed at a finite stand-in so that no NaN leaks into reverse mode.
    ok = jnp.isfinite(x_star[..., 0])
    x = jnp.where(ok, x_star[..., 0], xd[..., 0])
    y = jnp.where(ok, x_star[..., 1], xd[..., 1])
    rx = jnp.zeros_like(x) if t_xd is None else t_xd[..., 0]
    ry = jnp.zeros_like(x) if t_xd is None else t_xd[..., 1]
    if t_dist is not None:
        _, (dtx, dty) = eqx.filter_jvp(lambda m: m.distort_xy(x, y), (dist,), (t_dist,))
        if dtx is not None:  # None when no coefficient of the model is being differentiated
            rx, ry = rx - dtx, ry - dty
    _, _, a, b, c, d = _value_and_jacobian(dist, x, y)
    dx, dy = _solve2(a, b, c, d, rx, ry)
    return x_star, jnp.where(ok[..., None], jnp.stack([dx, dy], axis=-1), 0.0)


def undistort_normalized(
    dist: AbstractDistortion,
    K: Intrinsics,
    xd: Float[Array, "*batch 2"],
    *,
    tol: float | None = None,
    max_iter: int = 50,
    fast_steps: int = 4,
) -> tuple[Float[Array, "*batch 2"], Bool[Array, "*batch"]]:
    """Invert `dist` at distorted normalised points `xd`; `tol` is a re-projection error in pixels of
    camera `K`.

    **Returns:** `(x, converged)`; `x` is NaN where `converged` is False.
    """
    if tol is None:
        tol = default_tol(xd.dtype)
    tol2 = tol * tol
    sg = lax.stop_gradient
    # The barrier finishes the parameters before the per-point passes (see `_project`).
    d0, K0 = lax.optimization_barrier((sg(dist), sg(K)))
    xd0 = sg(xd)
    xdx, xdy = xd0[..., 0], xd0[..., 1]
    r_fold = fold_radius(d0)
    r_fold2 = r_fold * r_fold
    sane = jnp.isfinite(K0.fx) & jnp.isfinite(K0.fy)  # a runtime predicate XLA cannot fold away
    z = fenced(sane, lambda: _fast_newton(d0, K0, xdx, xdy, fast_steps, tol2, r_fold2))
    # lax.cond, not just the while_loop's own test: a while_loop copies its whole state even when it
    # runs zero times, which would double the cost of the common all-converged case.
    z = lax.cond(jnp.any(jnp.isnan(jnp.real(z))),
                 lambda z: _damped_newton(d0, K0, xdx, xdy, z, tol2, r_fold2, max_iter),
                 lambda z: z, z)
    x_star = jnp.stack([jnp.real(z), jnp.imag(z)], axis=-1)
    return _implicit(x_star, dist, xd), jnp.isfinite(x_star[..., 0])
