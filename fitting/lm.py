"""A structured Levenberg-Marquardt for problems with shared parameters and per-view blocks.

Calibration-like problems have a few shared parameters `a` (intrinsics, distortion, a stereo rig) and
many per-view parameters `b_i` (one pose per view) where view i's residuals depend only on `a` and `b_i`.
The Gauss-Newton matrix then has the arrow shape

    [ U     W_1 ... W_V ]      U   = sum_i Ja_i^T Ja_i        (n x n)
    [ W_1^T V_1         ]      V_i = Jb_i^T Jb_i              (p x p)
    [ ...       ...     ]      W_i = Ja_i^T Jb_i              (n x p)
    [ W_V^T         V_V ]

and the per-view blocks are eliminated by the Schur complement `S = U - sum_i W_i V_i^-1 W_i^T`: one
n x n solve and V batched p x p solves per iteration instead of one (n + pV)-square solve (Triggs et al.,
"Bundle adjustment - a modern synthesis", 2000, section 6.1). Per-view residuals and Jacobians come from
`jax.vmap(jax.jacfwd(...))`; views are padded to a common point count and padded points carry weight 0,
so that views with different point counts share one compiled program. The whole loop is one
`lax.while_loop` inside one `jax.jit`.

Damping is Marquardt's (`lambda * diag`), with Nielsen's gain-ratio update of lambda (Madsen, Nielsen and
Tingleff, "Methods for non-linear least squares problems", 2004, section 3.2). Robust losses act on each
point's squared residual norm `s` (a point is one 2-vector): the cost is `sum w * rho(s)` and each
iteration solves the reweighted normal equations with weights `rho'(s)` (iteratively reweighted least
squares, whose fixed points are the stationary points of the robust cost).

Shared parameters can be held fixed with a 0/1 mask: fixed parameters get a zero step (their rows and
columns of the normal equations are replaced by the identity), so one compiled program serves every mask.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax

from diffcam._custom_types import Array, Float

LOSSES = ("l2", "huber", "cauchy", "soft_l1", "arctan")

# Stop reasons (the `stop` field of `LMSolution`); `STOP_MESSAGES` has their text.
RUNNING = 0
XTOL = 1
FTOL = 2
GTOL = 3
ZERO_COST = 4
STALLED = 5
MAX_ITER = 6
NONFINITE = 7

STOP_MESSAGES = {
    RUNNING: "running",
    XTOL: "converged: relative parameter step below xtol",
    FTOL: "converged: relative cost decrease below ftol",
    GTOL: "converged: scaled gradient below gtol",
    ZERO_COST: "converged: the residuals are zero",
    STALLED: "converged: no step decreases the cost at floating-point precision",
    MAX_ITER: "not converged: reached max_iter iterations",
    NONFINITE: "not converged: non-finite residuals or Jacobian at the initial point",
}
CONVERGED_CODES = (XTOL, FTOL, GTOL, ZERO_COST, STALLED)


def robust_rho(s: Float[Array, "*b"], loss: str, scale) -> tuple[Array, Array]:
    """`rho(s)` and `rho'(s)` of a robust loss of the squared residual norm `s`.

    All losses satisfy `rho(s) ~ s` for `s << scale^2` (so `scale` is in residual units, pixels here):
    `l2`: `s`; `huber`: `s` up to `scale^2`, then `2 c sqrt(s) - c^2`; `cauchy`: `c^2 log(1 + s/c^2)`;
    `soft_l1`: `2 c^2 (sqrt(1 + s/c^2) - 1)`; `arctan`: `c^2 atan(s/c^2)` (scipy's definitions).
    """
    c2 = jnp.asarray(scale, s.dtype) ** 2
    if loss == "l2":
        return s, jnp.ones_like(s)
    if loss == "huber":
        inside = s <= c2
        s_safe = jnp.where(inside, c2, s)  # double-where: sqrt stays away from 0 in the dead branch
        r = jnp.sqrt(s_safe)
        return (jnp.where(inside, s, 2 * jnp.sqrt(c2) * r - c2),
                jnp.where(inside, 1.0, jnp.sqrt(c2) / r))
    if loss == "cauchy":
        z = s / c2
        return c2 * jnp.log1p(z), 1.0 / (1.0 + z)
    if loss == "soft_l1":
        z = jnp.sqrt(1.0 + s / c2)
        return 2 * c2 * (z - 1.0), 1.0 / z
    if loss == "arctan":
        z = s / c2
        return c2 * jnp.arctan(z), 1.0 / (1.0 + z * z)
    raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")


class LMSolution(eqx.Module):
    """Result of `structured_lm`.

    `U`, `V`, `W`, `g_shared`, `g_views` are the (undamped, robust-reweighted) normal equations at the
    solution, with the fixed shared parameters' rows and columns left as they are: they are what the
    covariance needs. `residuals` are the per-view residuals `fn(...)` at the solution (0 where the
    weight is 0).
    """

    shared: Float[Array, " n"]
    views: Float[Array, "V p"]
    cost: Float[Array, ""]
    initial_cost: Float[Array, ""]
    iterations: Array
    stop: Array
    lam: Float[Array, ""]
    U: Float[Array, "n n"]
    V: Float[Array, "V p p"]
    W: Float[Array, "V n p"]
    g_shared: Float[Array, " n"]
    g_views: Float[Array, "V p"]
    residuals: Float[Array, "V P k"]


def _blocks(fn, loss, shared, views, data, weights, scale):
    """Robust cost and normal-equation blocks at (shared, views)."""

    n = shared.shape[0]

    def per_view(b, d, w):
        e = fn(shared, b, d)  # (P, k): one k-vector residual per point
        # One Jacobian over the concatenated [shared, view] vector: a single batch of tangents,
        # which compiles to a smaller program than jacfwd with argnums=(0, 1).
        J = jax.jacfwd(lambda z: fn(z[:n], z[n:], d))(jnp.concatenate([shared, b]))  # (P, k, n+p)
        ok = w > 0
        e = jnp.where(ok[:, None], e, 0.0)
        s = jnp.sum(e * e, axis=-1)
        rho, drho = robust_rho(s, loss, scale)
        cost = jnp.sum(jnp.where(ok, w * rho, 0.0))
        sw = jnp.where(ok, jnp.sqrt(w * drho), 0.0)[:, None]
        # One product J^T [J, r] gives every block of this view (U_i, V_i, W_i, g_i) at once.
        Jr = jnp.concatenate([jnp.where(ok[:, None, None], J, 0.0), e[..., None]], axis=-1)
        Jr = (Jr * sw[..., None]).reshape(-1, Jr.shape[-1])
        G = Jr[:, :-1].T @ Jr
        return (cost, G[:n, :n], G[n:, n:-1], G[:n, n:-1], G[:n, -1], G[n:, -1], e)

    cost, U, V, W, ga, gb, e = jax.vmap(per_view)(views, data, weights)
    return jnp.sum(cost), jnp.sum(U, 0), V, W, jnp.sum(ga, 0), gb, e


def _masked(U, W, ga, mask):
    U = U * mask[:, None] * mask[None, :] + jnp.diag(1.0 - mask)
    return U, W * mask[None, :, None], ga * mask


def _chol_solve(A, B):
    """Solve SPD `A X = B` (batched) by Cholesky: no pivoting, a smaller compiled graph than LU."""
    L = jnp.linalg.cholesky(A)
    return jax.scipy.linalg.cho_solve((L, True), B)


def _solve_damped(U, V, W, ga, gb, lam):
    """Step of `(A + lam diag(A)) h = -g` by the Schur complement on the per-view blocks."""
    # A floor on the damping diagonal keeps a parameter with a zero column (unobservable) finite.
    dU = jnp.diag(U)
    dV = jnp.diagonal(V, axis1=-2, axis2=-1)
    Ud = U + jnp.diag(lam * jnp.maximum(dU, 1e-12 * jnp.max(dU)))
    p = V.shape[-1]
    Vd = V + (lam * jnp.maximum(dV, 1e-12 * jnp.max(dV, axis=-1, keepdims=True)))[..., None] * (
        jnp.eye(p, dtype=V.dtype))
    # One batched solve gives V_i^-1 W_i^T and V_i^-1 gb_i together.
    Z = _chol_solve(Vd, jnp.concatenate([jnp.swapaxes(W, -1, -2), gb[..., None]], axis=-1))
    YT, Vg = Z[..., :-1], Z[..., -1]  # (V, p, n), (V, p)
    S = Ud - jnp.einsum("vip,vpj->ij", W, YT)
    b = -ga + jnp.einsum("vip,vp->i", W, Vg)
    # Jacobi scaling: the shared block mixes pixels and dimensionless distortion coefficients.
    d = jnp.sqrt(jnp.maximum(jnp.diag(S), jnp.finfo(S.dtype).tiny))
    ha = _chol_solve(S / d[:, None] / d[None, :], b / d) / d
    hb = -Vg - jnp.einsum("vpi,i->vp", YT, ha)
    return ha, hb


def _predicted(U, V, W, ga, gb, ha, hb):
    """Decrease of the Gauss-Newton model of the cost: `-2 h.g - h.A h`."""
    Aha = U @ ha + jnp.einsum("vip,vp->i", W, hb)
    Ahb = jnp.einsum("vip,i->vp", W, ha) + jnp.einsum("vpq,vq->vp", V, hb)
    hg = ha @ ga + jnp.sum(hb * gb)
    hAh = ha @ Aha + jnp.sum(hb * Ahb)
    return -2.0 * hg - hAh


# Dropping LLVM's expensive passes halves the compile time of the solver and does not change its
# run time measurably (measured on the CPU backend); compile time is part of the first call.
@functools.partial(jax.jit, static_argnames=("fn", "loss"),
                   compiler_options={"xla_llvm_disable_expensive_passes": True})
def _lm(fn, loss, shared0, views0, data, weights, mask, scale, max_iter, xtol, ftol, gtol, lam0):
    dtype = shared0.dtype
    mask = mask.astype(dtype)
    n, (nv, p) = shared0.shape[0], views0.shape
    P = weights.shape[1]
    e_shape = jax.eval_shape(fn, shared0, views0[0], jax.tree.map(lambda x: x[0], data)).shape

    def cond(st):
        return st["stop"] == RUNNING

    def body(st):
        # Iteration 0 only evaluates the initial point: one copy of the Jacobian code in the graph.
        first = st["it"] == 0
        Um, Wm, gam = _masked(st["U"], st["W"], st["ga"], mask)
        ha, hb = _solve_damped(Um, st["V"], Wm, gam, st["gb"], st["lam"])
        ha = jnp.where(first, 0.0, ha)
        hb = jnp.where(first, 0.0, hb)
        pred = jnp.where(first, 1.0, _predicted(Um, st["V"], Wm, gam, st["gb"], ha, hb))
        a1 = st["a"] + ha
        b1 = st["b"] + hb
        cost1, U1, V1, W1, ga1, gb1, e1 = _blocks(fn, loss, a1, b1, data, weights, scale)
        ok = (jnp.isfinite(cost1) & jnp.all(jnp.isfinite(U1)) & jnp.all(jnp.isfinite(W1))
              & jnp.all(jnp.isfinite(V1)) & jnp.isfinite(pred))
        gain = jnp.where(ok & (pred > 0), (st["cost"] - cost1) / jnp.where(pred > 0, pred, 1.0), -1.0)
        accept = ok & (first | (cost1 < st["cost"]))
        lam = jnp.where(first, st["lam"], jnp.where(
            accept, st["lam"] * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * gain - 1.0) ** 3),
            st["lam"] * st["nu"]))
        nu = jnp.where(accept, 2.0, 2.0 * st["nu"])
        sel = lambda new, old: jnp.where(accept, new, old)
        x_norm = jnp.sqrt(jnp.sum(st["a"] ** 2) + jnp.sum(st["b"] ** 2))
        h_norm = jnp.sqrt(jnp.sum(ha**2) + jnp.sum(hb**2))
        new = dict(a=sel(a1, st["a"]), b=sel(b1, st["b"]), cost=sel(cost1, st["cost"]),
                   U=sel(U1, st["U"]), V=sel(V1, st["V"]), W=sel(W1, st["W"]),
                   ga=sel(ga1, st["ga"]), gb=sel(gb1, st["gb"]), e=sel(e1, st["e"]), lam=lam,
                   nu=nu, it=st["it"] + 1, cost0=jnp.where(first, cost1, st["cost0"]))
        # MINPACK's gradient test: the largest cosine between the residual vector and a Jacobian
        # column, |g_j| / (sqrt(A_jj) sqrt(cost)).
        Un, _, gan = _masked(new["U"], new["W"], new["ga"], mask)
        dA = jnp.concatenate([jnp.diag(Un), jnp.diagonal(new["V"], axis1=-2, axis2=-1).reshape(-1)])
        g = jnp.concatenate([gan, new["gb"].reshape(-1)])
        gscaled = jnp.max(jnp.abs(g) / jnp.sqrt(jnp.maximum(dA, 1e-300)
                                                * jnp.maximum(new["cost"], 1e-300)))
        step = accept & ~first
        stop = jnp.where(first & ~ok, NONFINITE, RUNNING)
        stop = jnp.where((stop == RUNNING) & step & (h_norm <= xtol * (x_norm + xtol)), XTOL, stop)
        stop = jnp.where((stop == RUNNING) & step & (st["cost"] - cost1 <= ftol * st["cost"]),
                         FTOL, stop)
        stop = jnp.where((stop == RUNNING) & accept & (gscaled <= gtol), GTOL, stop)
        stop = jnp.where((stop == RUNNING) & accept & (new["cost"] == 0), ZERO_COST, stop)
        stop = jnp.where((stop == RUNNING) & (lam > 1e16), STALLED, stop)
        stop = jnp.where((stop == RUNNING) & (new["it"] > max_iter), MAX_ITER, stop)
        new["stop"] = stop
        return new

    z = lambda *shape: jnp.zeros(shape, dtype)
    st0 = dict(a=shared0, b=views0, cost=jnp.asarray(jnp.inf, dtype), U=z(n, n), V=z(nv, p, p),
               W=z(nv, n, p), ga=z(n), gb=z(nv, p), e=z(nv, P, *e_shape[1:]),
               lam=jnp.asarray(lam0, dtype), nu=jnp.asarray(2.0, dtype), it=jnp.asarray(0),
               cost0=jnp.asarray(jnp.inf, dtype), stop=jnp.asarray(RUNNING))
    st = lax.while_loop(cond, body, st0)
    return LMSolution(shared=st["a"], views=st["b"], cost=st["cost"], initial_cost=st["cost0"],
                      iterations=st["it"] - 1, stop=st["stop"], lam=st["lam"], U=st["U"],
                      V=st["V"], W=st["W"], g_shared=st["ga"], g_views=st["gb"],
                      residuals=st["e"])


def structured_lm(
    fn: Callable[[Array, Array, Any], Array],
    shared0: Float[Array, " n"],
    views0: Float[Array, "V p"],
    data: Any,
    weights: Float[Array, "V P"],
    *,
    mask: Float[Array, " n"] | None = None,
    loss: str = "l2",
    loss_scale: float = 1.0,
    max_iter: int = 200,
    xtol: float = 1e-12,
    ftol: float = 1e-14,
    gtol: float = 1e-12,
    lam0: float = 1e-3,
) -> LMSolution:
    """Minimise `sum_i sum_j w_ij rho(|fn(shared, views[i], data[i])[j]|^2)` by Schur-complement LM.

    **Arguments:**

    - `fn`: per-view residual `fn(shared, view_params, view_data) -> (P, k)` (P points, k-vector
      residual each). It must be hashable and stable across calls (a module-level function or a frozen
      dataclass) since it is a static argument of the compiled solver.
    - `shared0`, `views0`: the initial shared `(n,)` and per-view `(V, p)` parameters.
    - `data`: a pytree whose leaves have a leading axis of size V (the per-view data).
    - `weights`: `(V, P)` per-point weights; 0 marks padding or rejected points.
    - `mask`: `(n,)` 1 for a free shared parameter, 0 for a fixed one (default: all free).
    - `loss`, `loss_scale`: robust loss (see `robust_rho`) and its scale in residual units.
    - `max_iter`, `xtol`, `ftol`, `gtol`: stopping criteria (MINPACK's meaning); `lam0`: initial
      damping relative to the diagonal.

    **Returns:** an `LMSolution`; `stop` holds the reason (see `STOP_MESSAGES`).
    """
    if loss not in LOSSES:
        raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")
    shared0 = jnp.asarray(shared0)
    if mask is None:
        mask = jnp.ones_like(shared0)
    return _lm(fn, loss, shared0, jnp.asarray(views0), data, jnp.asarray(weights),
               jnp.asarray(mask), loss_scale, max_iter, xtol, ftol, gtol, lam0)


def stop_message(stop) -> str:
    return STOP_MESSAGES[int(stop)]
