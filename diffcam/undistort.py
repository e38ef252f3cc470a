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


def _fast_newton(dist, K, xd, yd, steps):
    x, y = xd, yd
    for _ in range(steps):
        u, v, a, b, c, d = _value_and_jacobian(dist, x, y)
        sx, sy = _solve2(a, b, c, d, u - xd, v - yd)
        x, y = x - sx, y - sy
    # One complex output keeps XLA from splitting the unrolled steps into many passes over memory.
    return lax.complex(x, y)


def _residual_and_det(dist, K, xd, yd, x, y):
    u, v, a, b, c, d = _value_and_jacobian(dist, x, y)
    return lax.complex(_px_err2(K, u - xd, v - yd), a * d - b * c)


def _damped_newton(dist, K, xd, yd, x, y, e2, det, tol2, max_iter):
    """Damped Newton for the points with `e2 > tol2`; a no-op (zero iterations) when there are none."""
    # Points the fast path left unconverged (perhaps diverged) restart from the distorted point.
    bad = ~(e2 <= tol2)
    x, y = jnp.where(bad, xd, x), jnp.where(bad, yd, y)
    e2 = jnp.where(bad, jnp.inf, e2)
    state = (0, x, y, e2, det, jnp.ones_like(x))

    def cond(s):
        return (s[0] < max_iter) & jnp.any(s[3] > tol2)

    def body(s):
        it, x, y, e2, det, step = s
        u, v, a, b, c, d = _value_and_jacobian(dist, x, y)
        sx, sy = _solve2(a, b, c, d, u - xd, v - yd)
        xt, yt = x - step * sx, y - step * sy
        ut, vt, at, bt, ct, dt = _value_and_jacobian(dist, xt, yt)
        e2t = _px_err2(K, ut - xd, vt - yd)
        # The first evaluation of a restarted point (e2 = inf) must be taken to get a finite e2.
        e2_now = jnp.where(jnp.isinf(e2), _px_err2(K, u - xd, v - yd), e2)
        acc = (e2t < e2_now) & jnp.isfinite(e2t)
        w = lambda new, old: jnp.where(acc, new, old)
        step = jnp.where(acc, jnp.minimum(1.0, 2.0 * step), 0.5 * step)
        return (it + 1, w(xt, x), w(yt, y), w(e2t, e2_now), w(at * dt - bt * ct, a * d - b * c),
                step)

    s = lax.while_loop(cond, body, state)
    return s[1], s[2], s[3], s[4]


def fold_radius(dist: AbstractDistortion, grid: int = 2048, bisections: int = 50):
    """First undistorted radius where the radial profile stops increasing (inf if it never does).

    The search covers every ray in front of the camera: a grid uniform in the field angle
    `theta = atan(r)` up to 89.9 degrees brackets the first fold, then bisection on the sign of the
    profile's slope locates it. It depends on the lens only, not on the points.
    """
    def ok(r):
        slope = jax.jvp(dist.radial_profile, (r,), (jnp.ones_like(r),))[1]
        return (slope > 0) & jnp.isfinite(dist.radial_profile(r))

    dtype = jax.tree_util.tree_leaves(dist)[0].dtype if jax.tree_util.tree_leaves(dist) else float
    r = jnp.tan(jnp.linspace(0.0, jnp.deg2rad(89.9), grid + 1, dtype=dtype)[1:])
    good = ok(r)
    first_bad = jnp.argmin(good)  # the first False; 0 when all are True (handled by any_bad)
    any_bad = ~jnp.all(good)
    hi = r[first_bad]
    lo = jnp.where(first_bad > 0, r[jnp.maximum(first_bad - 1, 0)], 0.0)

    def bisect(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        g = ok(mid)
        return jnp.where(g, mid, lo), jnp.where(g, hi, mid)

    lo, _ = lax.fori_loop(0, bisections, bisect, (lo, hi))
    return jnp.where(any_bad, lo, jnp.inf)


@eqx.filter_custom_jvp
def _implicit(x_star, dist, xd):
    return x_star


@_implicit.def_jvp
def _implicit_jvp(primals, tangents):
    x_star, dist, xd = primals
    _, t_dist, t_xd = tangents
    # D(x*(theta, x_d); theta) = x_d  =>  J dx* = dx_d - (dD/dtheta) dtheta
    rx = jnp.zeros_like(x_star[..., 0]) if t_xd is None else t_xd[..., 0]
    ry = jnp.zeros_like(x_star[..., 1]) if t_xd is None else t_xd[..., 1]
    x, y = x_star[..., 0], x_star[..., 1]
    if t_dist is not None:
        _, (dtx, dty) = eqx.filter_jvp(lambda m: m.distort_xy(x, y), (dist,), (t_dist,))
        if dtx is not None:  # None when no coefficient of the model is being differentiated
            rx, ry = rx - dtx, ry - dty
    _, _, a, b, c, d = _value_and_jacobian(dist, x, y)
    dx, dy = _solve2(a, b, c, d, rx, ry)
    return x_star, jnp.stack([dx, dy], axis=-1)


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
    d0, K0, xd0 = sg(dist), sg(K), sg(xd)
    xdx, xdy = xd0[..., 0], xd0[..., 1]
    z = _fast_newton(d0, K0, xdx, xdy, fast_steps)
    x, y = jnp.real(z), jnp.imag(z)
    w = _residual_and_det(d0, K0, xdx, xdy, x, y)
    e2, det = jnp.real(w), jnp.imag(w)
    # lax.cond, not just the while_loop's own test: a while_loop copies its whole state even when it
    # runs zero times, which would double the cost of the common all-converged case.
    x, y, e2, det = lax.cond(
        jnp.all(e2 <= tol2),
        lambda: (x, y, e2, det),
        lambda: _damped_newton(d0, K0, xdx, xdy, x, y, e2, det, tol2, max_iter),
    )
    r_fold = fold_radius(d0)
    ok = (e2 <= tol2) & (det > 0) & (x * x + y * y < r_fold * r_fold)
    ok = ok & jnp.isfinite(x) & jnp.isfinite(y)
    x_safe = jnp.where(ok[..., None], jnp.stack([x, y], axis=-1), xd0)
    x_out = _implicit(x_safe, dist, xd)
    return jnp.where(ok[..., None], x_out, jnp.nan), ok
