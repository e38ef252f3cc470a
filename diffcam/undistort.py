"""Undistortion: inverting a distortion model point by point, to convergence.

`D(x) = x_d` is solved for the undistorted normalised point `x` by a damped Newton iteration, vectorised
over all points at once (a single `lax.while_loop` whose body works on the whole batch). Each point keeps
its own step length: a step that does not reduce the pixel residual is rejected and halved, an accepted
one lets the step grow back to a full Newton step. The Jacobian comes from two forward-mode passes.

A point is *converged* when its residual, measured in pixels, is below `tol`, and the model is locally
invertible along the ray from the optical axis to the solution (the Jacobian determinant stays positive
at sampled points on it). This is what makes a fold of the model visible: past the fold a strong barrel
lens maps two undistorted radii to the same pixel, and the far solution is not the physical one.
Unconverged points come back as NaN with `converged = False`; they are never returned as plausible
numbers.

Gradients use the implicit function theorem: at the solution, `dx = J_x^{-1} (dx_d - dD/dtheta dtheta)`,
evaluated once at the solution instead of differentiating through the iterations.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax

from ._custom_types import Array, Bool, Float
from .distortion import AbstractDistortion
from .pinhole import Intrinsics


def _value_and_jacobian(dist: AbstractDistortion, x):
    """D(x) and its 2x2 Jacobian for every point, by two JVPs (the map is pointwise)."""
    ex = jnp.zeros_like(x).at[..., 0].set(1.0)
    ey = jnp.zeros_like(x).at[..., 1].set(1.0)
    d, jx = jax.jvp(dist.distort, (x,), (ex,))
    _, jy = jax.jvp(dist.distort, (x,), (ey,))
    return d, jx, jy  # jx = dD/dx (column 0), jy = dD/dy (column 1)


def _solve2(jx, jy, r):
    """Solve [jx jy] s = r for each point (explicit 2x2 inverse)."""
    a, c = jx[..., 0], jx[..., 1]
    b, d = jy[..., 0], jy[..., 1]
    det = a * d - b * c
    det_safe = jnp.where(det == 0, 1.0, det)
    s0 = (d * r[..., 0] - b * r[..., 1]) / det_safe
    s1 = (-c * r[..., 0] + a * r[..., 1]) / det_safe
    return jnp.stack([s0, s1], axis=-1), det


def default_tol(dtype) -> float:
    """Default pixel tolerance: 1e-9 px in float64, 1e-3 px in float32."""
    return 1e-9 if jnp.finfo(dtype).bits >= 64 else 1e-3


def _newton(dist, K: Intrinsics, xd, tol, max_iter):
    def px_err2(res):
        e = K.scale_to_pixels(res)
        return e[..., 0] ** 2 + e[..., 1] ** 2

    x0 = xd
    d0, jx0, jy0 = _value_and_jacobian(dist, x0)
    r0 = d0 - xd
    state0 = (0, x0, r0, jx0, jy0, px_err2(r0), jnp.ones(xd.shape[:-1], xd.dtype))
    tol2 = tol * tol

    def cond(state):
        it, _, _, _, _, e2, _ = state
        return (it < max_iter) & jnp.any(e2 > tol2)

    def body(state):
        it, x, r, jx, jy, e2, step = state
        s, _ = _solve2(jx, jy, r)
        x_try = x - step[..., None] * s
        d, jx_t, jy_t = _value_and_jacobian(dist, x_try)
        r_t = d - xd
        e2_t = px_err2(r_t)
        accept = (e2_t < e2) & jnp.isfinite(e2_t)
        a = accept[..., None]
        x = jnp.where(a, x_try, x)
        r = jnp.where(a, r_t, r)
        jx = jnp.where(a, jx_t, jx)
        jy = jnp.where(a, jy_t, jy)
        e2 = jnp.where(accept, e2_t, e2)
        step = jnp.where(accept, jnp.minimum(1.0, 2.0 * step), 0.5 * step)
        return it + 1, x, r, jx, jy, e2, step

    it, x, _, _, _, e2, _ = lax.while_loop(cond, body, state0)
    return x, e2 <= tol2, it


def _locally_invertible(dist, x, samples: int = 8) -> Bool[Array, "*batch"]:
    ok = jnp.ones(x.shape[:-1], bool)
    for t in jnp.linspace(1.0 / samples, 1.0, samples):
        _, jx, jy = _value_and_jacobian(dist, t * x)
        det = jx[..., 0] * jy[..., 1] - jy[..., 0] * jx[..., 1]
        ok = ok & (det > 0)
    return ok


@eqx.filter_custom_jvp
def _implicit(x_star, dist, xd):
    return x_star


@_implicit.def_jvp
def _implicit_jvp(primals, tangents):
    x_star, dist, xd = primals
    _, t_dist, t_xd = tangents
    # D(x*(theta, xd), theta) = xd  =>  J dx* = dxd - (dD/dtheta) dtheta
    rhs = jnp.zeros_like(x_star) if t_xd is None else t_xd
    if t_dist is not None:
        _, d_theta = eqx.filter_jvp(lambda m: m.distort(x_star), (dist,), (t_dist,))
        rhs = rhs - d_theta
    _, jx, jy = _value_and_jacobian(dist, x_star)
    dx, _ = _solve2(jx, jy, rhs)
    return x_star, dx


def undistort_normalized(
    dist: AbstractDistortion,
    K: Intrinsics,
    xd: Float[Array, "*batch 2"],
    *,
    tol: float | None = None,
    max_iter: int = 50,
) -> tuple[Float[Array, "*batch 2"], Bool[Array, "*batch"]]:
    """Invert `dist` at distorted normalised points `xd`; `tol` is in pixels of camera `K`.

    **Returns:** `(x, converged)`; `x` is NaN where `converged` is False.
    """
    if tol is None:
        tol = default_tol(xd.dtype)
    x, ok, _ = _newton(
        jax.lax.stop_gradient(dist), jax.lax.stop_gradient(K), jax.lax.stop_gradient(xd), tol,
        max_iter,
    )
    ok = ok & _locally_invertible(jax.lax.stop_gradient(dist), x) & jnp.all(jnp.isfinite(x), -1)
    x_safe = jnp.where(ok[..., None], x, xd)
    x_out = _implicit(x_safe, dist, xd)
    return jnp.where(ok[..., None], x_out, jnp.nan), ok
