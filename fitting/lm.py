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
the model's own `linearize_views` method when it has one (all views at once, a hand-written chain rule,
see `fitting.calibrate.CameraModel`), else from `jax.vmap(jax.jacfwd(...))`;
views are padded to a common point count and padded points carry weight 0, so that views with
different point counts share one compiled program.

The whole iteration, the model, its Jacobian, the normal-equation blocks, the Schur solve and the
stopping tests, is one compiled `while_loop` (`_lm`): nothing returns to the host until it stops. A
host-driven loop around a compiled evaluation, with the small dense algebra in numpy, spent more on
dispatches, transfers and numpy calls than on arithmetic: a 15-view calibration took 15.7 ms that way
and 8.1 ms this way (`benchmarks/bench_calibrate.py`, together with the structure-of-arrays
model). Compile time is part of the first call, so the program is kept small: the model appears once,
and the SPD solves are a short Gauss-Jordan loop rather than LAPACK calls (`_spd_solve`). Its
arguments go in as one float64 vector and its results come back as two (`_pack_args`, `_solution`):
each array passed costs its own transfer and checks (fifteen arguments: 0.2 ms of dispatch at 15
views, hot, against 0.02 ms for one vector; thirteen results: 0.1 ms to numpy against 0.03 ms).

Damping is Marquardt's (`lambda * diag`), with Nielsen's gain-ratio update of lambda (Madsen, Nielsen and
Tingleff, "Methods for non-linear least squares problems", 2004, section 3.2), except that a good step
may divide lambda by up to 10 (Nielsen: 3), as OpenCV's CvLevMarq does, and lambda starts at 1e-6: on
calibration problems, whose normal equations are badly conditioned (k1, k2, k3 and f are strongly
correlated), this cuts the iterations from 12 to 7 (15 views) at the same minimum (measured before the
second ftol test below).

Stopping tests use MINPACK's three tolerances, after each accepted step (and at the start): `xtol` on
the step's relative size, `gtol` on the scaled gradient (MINPACK's), and `ftol` on the relative cost
decrease. Unlike MINPACK, which stops when both the actual and the predicted decrease of the step just
tried are below `ftol`, this stops when either the last step's actual decrease or the next step's
predicted one is (the next step is computed at the end of each pass from the new linearisation, for the
next pass). The second form saves one pass at 15 to 1000 views (7 -> 6 iterations at 15). It bounds the
step not taken, not the distance to the minimum: for the L2 loss and a small damping, as at the end of a
calibration, that step would move each parameter by at most `sqrt(ftol * 2N)` of its reported sigma
(`N` points): 4e-5 at 15 views and `calibrate_camera`'s default `ftol = 1e-12`. A predicted decrease
that is clearly negative (rounding garbage from a nearly singular damped system) never stops it: that
step is tried, as any other.

A fourth test, `sigma_tol`, is scale-free: it stops when the next step's predicted decrease is at most
`sigma_tol^2 sigma^2`, with `sigma^2 = cost / dof` the noise estimate (`dof`: the residual components
with a weight minus the free parameters). For a damped step `h` that prediction is at least `h.A h`, and
`|h_j| <= sqrt(h.A h) sqrt((A^-1)_jj)` for every parameter j, so the step not taken would move no
parameter (nor any linear combination of them) by more than `sigma_tol` of its standard deviation
`sigma sqrt((A^-1)_jj)`. This bounds the damped step only. In a nearly singular problem the damping
holds the weak directions back, and the undamped step, the distance to the minimum, can be far
longer (the review found stops 1e-3 of the cost above the minimum): the test is off by default here,
and `calibrate_camera` and `stereo_calibrate`, which set `sigma_tol = 5e-4`, check at the end that the
damping changed no direction by more than 10 % (`fitting.calibrate.damping_negligible`) and otherwise
go on without it. For a robust loss, `cost / dof` is within a few % of the reported `sigma^2`
(`fitting.calibrate.robust_s2`) without outliers (0.96-1.0 at 13 views and 0.3 px noise), and larger
with them (an outlier adds more to the loss than to the variance: 1.4x for arctan to 9.5x for huber
with 5 % of the corners 20 px off), so the bound is looser by the square root of that ratio.

The steps after the next add to the distance: a fraction `r / (1 - r)` of it if the iteration
contracts by `r` per step. On the benchmark's synthetic views the distance to the minimum (in sigmas,
the largest over all parameters) shrinks 8-50x per iteration near the end (15 to 1000 views: `r` at
most 1/8, so at most 14 % more). There `sigma_tol = 5e-4` stops one pass earlier than the `ftol`
tests alone at 15, 50 and 1000 views (6 -> 5 iterations at 15, 5 -> 4 at 50 and 1000, 4 at 200),
with every intrinsic parameter within about 1e-4 of its sigma of the minimum that the iteration
reaches with every test off, and the rms within 1e-12 px of it (up to 1e-10 px with 3-4 views, in
the review's runs).

Robust losses act on each point's squared residual norm `s` (a point is one 2-vector): the cost is
`sum w * rho(s)` and each iteration solves the reweighted normal equations with weights `rho'(s)`
(iteratively reweighted least squares, whose fixed points are the stationary points of the robust cost).

Shared parameters can be held fixed with a 0/1 mask: fixed parameters get a zero step (their rows and
columns of the normal equations are replaced by the identity), so one compiled program serves every mask.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re
import threading
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from diffcam._custom_types import Array, Float
from diffcam._fusion import fenced

from ._args import is_count, is_real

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
SIGMA_TOL = 8

STOP_MESSAGES = {
    RUNNING: "running",
    XTOL: "converged: relative parameter step below xtol",
    FTOL: "converged: relative cost decrease (of the last step, or predicted for the next) below ftol",
    GTOL: "converged: scaled gradient below gtol",
    ZERO_COST: "converged: the residuals are zero",
    STALLED: "converged: no step decreases the cost at floating-point precision",
    MAX_ITER: "not converged: reached max_iter iterations",
    NONFINITE: "not converged: non-finite residuals or Jacobian at the initial point",
    SIGMA_TOL: "converged: the next step would move no parameter by more than sigma_tol of its "
               "standard deviation",
}
CONVERGED_CODES = (XTOL, FTOL, GTOL, ZERO_COST, STALLED, SIGMA_TOL)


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


def _generic_linearize(fn, shared, views, data):
    """Residuals `(V, P, k)` and columns `(V, n + p, k * P)` of any per-view `fn` by `jax.jacfwd`,
    vmapped over the views."""
    n = shared.shape[0]

    def lin(b, d):
        e = fn(shared, b, d)  # (P, k): one k-vector residual per point
        # One Jacobian over the concatenated [shared, view] vector: a single batch of tangents,
        # which compiles to a smaller program than jacfwd with argnums=(0, 1).
        return e, jax.jacfwd(lambda z: fn(z[:n], z[n:], d))(jnp.concatenate([shared, b]))

    # Materialised behind a fence, so that XLA does not fuse the model into the product that
    # follows and compute it again there.
    E, J = fenced(jnp.all(jnp.isfinite(shared)), jax.vmap(lin), views, data)  # (V,P,k), (V,P,k,n+p)
    nv, P, k = E.shape
    return E, jnp.transpose(J, (0, 3, 2, 1)).reshape(nv, J.shape[-1], k * P), None


def _blocks(fn, loss, shared, views, data, weights, scale):
    """Robust cost, the normal equations `N = (U, B)` and the residuals at (shared, views).

    `U (n, n)` is the shared block summed over views, `B (V, p + 1, n + p + 1)` each view's pose rows
    and residual row of `[J, r]^T [J, r]` (weighted): `[W_i^T, V_i, gb_i]` and `[ga_i, gb_i^T, r.r]`
    (`_split` gives the blocks). Both are cut from one batched product of every row with every
    column. Keeping only these rows per view (the loop carries them, and `_step` eliminates the
    poses on them alone) made the solver 4-17 / 11-24 / 13-17 % faster at 50 / 200 / 1000 views
    than carrying each view's full `(n + p + 1)`-square block, and changed nothing at 15 (in one
    process, alternating). Forming `U` instead by one product over all views' points was slower at
    every size: XLA's batched product costs about as much per view for 7 rows as for 17.

    The model gives, per view, its residuals and its Jacobian as columns over the view's points
    (`(V, n + p, k * P)`, points last: the layout in which the products below run fastest),
    from `fn.linearize_views(shared, views, data)` when it has one (a hand-written chain rule, see
    `fitting.calibrate.CameraModel`), else from `jax.vmap(jax.jacfwd(fn))`. The model may return
    its view columns with respect to a local parametrisation together with the per-view factor
    `T (V, p, p)` that maps them to `views`' own (columns times T): it is applied to the small
    blocks, not to every point.
    """
    n, p = shared.shape[0], views.shape[-1]
    linearize = getattr(fn, "linearize_views", None)
    if linearize is None:
        linearize = functools.partial(_generic_linearize, fn)
    E, J, T = linearize(shared, views, data)
    nv, P, k = E.shape
    ok = weights > 0
    E = jnp.where(ok[..., None], E, 0.0)  # a user's fn may be NaN on padding
    s = jnp.sum(E * E, axis=-1)
    rho, drho = robust_rho(s, loss, scale)
    cost = jnp.sum(jnp.where(ok, weights * rho, 0.0))
    sw = jnp.tile(jnp.where(ok, jnp.sqrt(weights * drho), 0.0), (1, k))[:, None, :]  # (V, 1, kP)
    Er = jnp.swapaxes(E, 1, 2).reshape(nv, 1, k * P)
    # Padded points repeat a real one, so their Jacobian is finite and the weight 0 removes them;
    # the where keeps a user's NaN there out of the product.
    Jr = jnp.concatenate([jnp.where(sw > 0, J, 0.0), Er], axis=1) * sw
    G = jnp.einsum("vkq,vlq->vkl", Jr, Jr)
    U, B = jnp.sum(G[:, :n, :n], 0), G[:, n:]
    if T is not None:  # pose rows and columns to the views' own parameters: T^T V T, T^T W^T, ...
        Bp = jnp.sum(T[:, :, :, None] * B[:, :p, None, :], axis=1)  # (V, p, K)
        B = jnp.concatenate([Bp, B[:, p:]], axis=1)
        Bc = jnp.sum(B[:, :, n:n + p, None] * T[:, None], axis=2)  # (V, p + 1, p)
        B = jnp.concatenate([B[:, :, :n], Bc, B[:, :, n + p:]], axis=2)
    return cost, (U, B), E


def _split(N, n):
    """The normal-equation blocks `U, V, W, g_shared, g_views` of `_blocks`' `N = (U, B)`."""
    U, B = N
    p = B.shape[1] - 1
    return (U, B[:, :p, n:n + p], jnp.swapaxes(B[:, :p, :n], 1, 2), jnp.sum(B[:, p, :n], 0),
            B[:, :p, -1])


def _diagonal(M):
    """The diagonal of `(..., m, m)` matrices as a masked sum: `jnp.diagonal` is a gather whose
    indices XLA computes at run time, three more kernels to compile."""
    return jnp.sum(M * jnp.eye(M.shape[-1], dtype=M.dtype), axis=-1)


def _diag_matrix(d):
    return d[..., None] * jnp.eye(d.shape[-1], dtype=d.dtype)


def _eliminate(M, start, stop):
    """Gauss-Jordan elimination without pivoting on the pivots `start .. stop - 1` of the augmented
    matrices `M (..., m, c)`, one pivot per pass of a `fori_loop`: each pivot row is divided by its
    pivot and its column cleared from every other row. Returns `M` and whether every pivot was
    positive (else the matrix was not positive definite). Needs `start < stop`.
    """

    def pivot(k, carry):
        M, ok = carry
        row = lax.dynamic_index_in_dim(M, k, axis=-2, keepdims=False)  # (..., c)
        piv = lax.dynamic_index_in_dim(row, k, axis=-1, keepdims=False)
        ok = ok & (piv > 0)
        row = row / piv[..., None]
        col = lax.dynamic_index_in_dim(M, k, axis=-1, keepdims=False)  # (..., m)
        M = M - col[..., :, None] * row[..., None, :]
        return lax.dynamic_update_index_in_dim(M, row, k, axis=-2), ok

    # One pivot per pass. Two per pass (`unroll=2`) made no difference to the calibration's run time
    # (15 to 200 views, in one process, alternating) and cost about 0.1 s more compilation (of a
    # 1.3-2.7 s first call at 15 views, on fast and slow days of the development machine).
    # `ok` starts from the first pivot's test (which the first pass repeats), not from a constant:
    # a constant is one more kernel with no inputs, ready at the start of the solver's loop body,
    # and one too many there for XLA to run the body on one thread (see
    # `fitting.calibrate.CameraModel.linearize_views`).
    return lax.fori_loop(start, stop, pivot, (M, M[..., start, start] > 0))


def _spd_solve(A, B):
    """`A^-1 B` for symmetric positive definite `A (..., m, m)`, `B (..., m, r)`, by Gauss-Jordan
    elimination without pivoting (stable for SPD matrices); NaN where `A` is not positive definite.

    Written out rather than LAPACK's Cholesky and triangular solves: those cost about 0.3 s of
    lowering on their first use in a process and 0.1-0.2 s of compilation each, all of it part of
    the first calibration; this loop compiles to three small kernels and is as fast on these sizes.
    """
    m = A.shape[-1]
    M, ok = _eliminate(jnp.concatenate([A, B], axis=-1), 0, m)
    return jnp.where(ok[..., None, None], M[..., m:], jnp.nan)


def _step(N, n, mask, lam):
    """The damped step `(A + lam diag(A)) h = -g` and its predicted decrease `-2 h.g - h.A h`, from
    the normal equations `N = (U, B)` of `_blocks`, by the Schur complement on the pose blocks.

    Each view's pose pivots are eliminated from its pose rows `[V_i | W_i^T | -gb_i]` (one batched
    Gauss-Jordan pass, giving `V_i^-1 W_i^T` and `-V_i^-1 gb_i`); then the Schur complement
    `S = U - sum_i W_i V_i^-1 W_i^T` (damped on its own diagonal) is solved for the shared step,
    and each pose step follows from it. Fixed shared parameters have their rows and columns cleared
    and a unit diagonal in `S`, so their step is 0. A damped system that is not positive definite
    gives a non-finite step, which the caller rejects, raising the damping.
    """
    U, Vb, W, ga, gb = _split(N, n)
    p = Vb.shape[-1]
    Wt = jnp.swapaxes(W, 1, 2) * mask  # (V, p, n)
    ga = ga * mask
    Um = U * mask[:, None] * mask[None, :]
    # Each pose block is eliminated Jacobi-scaled (`Vb = D^-1 Vs D^-1`, unit diagonal): a view's
    # rotation and translation columns can differ in scale by any factor (its target's units), and
    # both the elimination without pivoting and the damping's floor would otherwise depend on it.
    # (Unscaled, one view's target coordinates multiplied by 1e-20 froze that view's rotation, and
    # the solver stopped "converged" at rms 0.32 px instead of 0.27 on 15 synthetic views.) The
    # floor on the scaled damping diagonal keeps a parameter with a zero column (unobservable)
    # finite; Marquardt's damping is otherwise the same, `lam diag(V_i)`.
    dV = _diagonal(Vb)
    sv = lax.rsqrt(jnp.where(dV > 0, dV, 1.0))  # D
    Vs = Vb * sv[:, :, None] * sv[:, None, :]
    dampV = lam * jnp.maximum(_diagonal(Vs), 1e-12)
    rhs = jnp.concatenate([Wt, -gb[..., None]], axis=-1) * sv[:, :, None]
    M, ok = _eliminate(jnp.concatenate([Vs + _diag_matrix(dampV), rhs], axis=-1), 0, p)
    M = M[:, :, p:] * sv[:, :, None]
    X, y = M[:, :, :n], M[:, :, -1]  # V_i^-1 W_i^T, -V_i^-1 gb_i
    dU = _diagonal(Um)
    # The small products below are sums of products, not dots (`einsum`, `@`): XLA's CPU backend
    # compiles each dot to a kernel of its own (20-40 ms of compilation each, six of them here and
    # one in the model), while a sum of products fuses with its neighbours. 0.12-0.18 s less
    # compilation of a 2.1-2.3 s first call, and the same run time (15 to 1000 views).
    S = Um - jnp.sum(Wt[..., :, None] * X[..., None, :], (0, 1)) + _diag_matrix(
        lam * jnp.maximum(dU, 1e-12 * jnp.max(dU)) + (1.0 - mask))
    b = -ga - jnp.sum(Wt * y[..., None], (0, 1))
    # Jacobi scaling: the shared block mixes pixels and dimensionless distortion coefficients.
    d = jnp.sqrt(jnp.maximum(_diagonal(S), jnp.finfo(S.dtype).tiny))
    ha = _spd_solve(S / d[:, None] / d[None, :], (b / d)[:, None])[:, 0] / d
    hb = y - jnp.sum(X * ha, -1)
    hb = jnp.where(ok[:, None], hb, jnp.nan)
    # h.A h with the arrow-shaped A: ha U ha + 2 sum_i ha W_i hb_i + sum_i hb_i V_i hb_i.
    Wh = jnp.sum(Wt * hb[..., None], (0, 1))
    hAh = (jnp.sum(ha * jnp.sum(Um * ha, -1)) + 2.0 * jnp.sum(ha * Wh)
           + jnp.sum(hb * jnp.sum(Vb * hb[:, None, :], -1)))
    pred = -(2.0 * (jnp.sum(ha * ga) + jnp.sum(hb * gb)) + hAh)
    return ha, hb, pred


def _gscaled(N, n, cost, mask):
    """MINPACK's gradient test: the largest cosine between the residual vector and a Jacobian
    column, `|g_j| / (sqrt(A_jj) sqrt(cost))`, from the normal equations `N` of `_blocks`."""
    U, Vb, _, ga, gb = _split(N, n)
    dA = jnp.concatenate([_diagonal(U) * mask, _diagonal(Vb).reshape(-1)])
    gg = jnp.concatenate([ga * mask, gb.reshape(-1)])
    return jnp.max(jnp.abs(gg) / jnp.sqrt(jnp.maximum(dA, 1e-300) * jnp.maximum(cost, 1e-300)))


# Compile time is part of the first call. On the CPU backend, dropping LLVM's expensive passes and
# XLA's newer (MLIR) fusion emitters cuts the compile time about 2.5x and changes the run time by
# under 10 % (measured on the calibration problem, 15 and 1000 views). XLA's YNNPACK fusions (its
# default for the dots and reductions here) run the calibration problem 8-15 % slower than XLA's own
# kernels (15 to 1000 views, same process, alternating) and add 0.1-0.4 s of compilation: an empty
# list turns them off.
COMPILER_OPTIONS = {"xla_llvm_disable_expensive_passes": True, "xla_cpu_use_fusion_emitters": False,
                    "xla_cpu_experimental_ynn_fusion_type": ""}
_STATIC = ("fn", "loss")
_UNSUPPORTED: set[str] = set()  # options this jaxlib rejected
_REBUILD = threading.Lock()


def _options() -> dict:
    return {k: v for k, v in COMPILER_OPTIONS.items() if k not in _UNSUPPORTED}


def _rejected_option(error: Exception, options: dict) -> str | None:
    """The option of `options` that a compilation error says this jaxlib does not know, if any."""
    m = re.search(r"[Nn]o such compile option: '(\w+)'", str(error))
    return m.group(1) if m is not None and m.group(1) in options else None


def compiler_options() -> dict:
    """The options of `COMPILER_OPTIONS` that this jaxlib accepts (XLA's flags come and go between
    releases): those it rejects when compiling a trivial function are dropped, for good.

    The solver itself does not pay for this probe: it drops a rejected option when its own
    compilation fails (`_solve`)."""
    while True:
        options = _options()
        try:
            jax.jit(lambda x: x + 1, compiler_options=options).lower(0.0).compile()
            return options
        except Exception as e:  # jax's runtime error type has changed name between releases
            key = _rejected_option(e, options)
            if key is None:
                raise
            _UNSUPPORTED.add(key)


def _lm_impl(fn, loss, shared0, views0, data, weights, mask, scale, max_iter, xtol, ftol, gtol,
             lam0, sigma_tol, n_used):
    """The whole Levenberg-Marquardt iteration as one compiled `while_loop`.

    The model is evaluated at one place only, the trial point of each pass (the first pass
    evaluates the initial point with a zero step and always accepts it), so that the program holds
    one copy of the model and its Jacobian: compile time is part of the first calibration. One pass
    per iteration, with no transfer to the host (see the module docstring for what that saved).
    """
    n, (nv, p) = shared0.shape[0], views0.shape
    f = shared0.dtype
    zeros = lambda *s: jnp.zeros(s, f)
    # The residuals' shape from one view's residual function: far cheaper to trace than the blocks.
    P, k = jax.eval_shape(fn, shared0, views0[0], jax.tree.map(lambda x: x[0], data)).shape
    # Degrees of freedom of the noise estimate sigma^2 = cost / dof (`n_used` points with a weight).
    dof = k * n_used - jnp.sum(mask) - nv * p

    def body(st):
        # (ha, hb, pred): the step from the kept point and its predicted decrease, computed at the
        # end of the previous pass (zero before the first pass, which evaluates the start).
        a, b, cost, N, E, lam, nu, it, stop, cost0, ha, hb, pred = st
        # The first pass is the one that starts from an infinite cost: after it the kept cost is
        # finite, or the loop has stopped (NONFINITE). (A flag in the loop's state was two more
        # copies at the start of each pass, and one kernel too many ready at once there for XLA to
        # run the pass on one thread: see `fitting.calibrate.CameraModel.linearize_views`.)
        first = jnp.isinf(cost)
        # One reduction per test: a NaN or an infinity anywhere makes the sum non-finite.
        step_ok = jnp.isfinite(pred + jnp.sum(ha) + jnp.sum(hb))
        a1, b1 = a + ha, b + hb
        cost1, N1, E1 = _blocks(fn, loss, a1, b1, data, weights, scale)
        finite = jnp.isfinite(cost1 + jnp.sum(N1[0]) + jnp.sum(N1[1]))
        accept = first | (step_ok & finite & (cost1 < cost))
        gain = jnp.where(pred > 0, (cost - cost1) / pred, -1.0)
        small = (jnp.sqrt(jnp.sum(ha**2) + jnp.sum(hb**2))
                 <= xtol * (jnp.sqrt(jnp.sum(a**2) + jnp.sum(b**2)) + xtol))
        gs = _gscaled(N1, n, cost1, mask)
        # Nielsen's update, except that a good step may divide lambda by up to 10 (see above).
        lam = jnp.where(first, lam, jnp.where(accept, lam * jnp.maximum(
            0.1, 1.0 - (2.0 * gain - 1.0) ** 3), lam * nu))
        nu = jnp.where(accept, 2.0, 2.0 * nu)
        it = it + jnp.where(first, 0, 1)
        keep = lambda new, old: jax.tree.map(lambda x, y: jnp.where(accept, x, y), new, old)
        a, b, cost_new, N, E = keep(a1, a), keep(b1, b), keep(cost1, cost), keep(N1, N), keep(E1, E)
        # The next step, from the kept point with the updated damping. Its predicted decrease is
        # the second FTOL test: when the model promises less than ftol * cost, that step is not
        # taken (it would cost one more evaluation of the model and its Jacobian for nothing).
        ha, hb, pred = _step(N, n, mask, lam)
        # |pred|: a damped step predicts a decrease >= 0; a clearly negative one is rounding garbage
        # from a nearly singular system (it must be tried, not trusted), a tiny one is a minimum.
        step_next_ok = jnp.isfinite(pred + jnp.sum(ha) + jnp.sum(hb))
        flat = step_next_ok & (jnp.abs(pred) <= ftol * cost1)
        # The sigma_tol test (see above): |pred| <= sigma_tol^2 sigma^2 with sigma^2 = cost / dof.
        # (A factor (1 - r)^2 for the steps after the next, r^2 = pred / the last step's, made the
        # loop body 3 % slower at 15 views: more small kernels. Not kept; see above.)
        near = ((sigma_tol > 0) & step_next_ok & (dof > 0)
                & (jnp.abs(pred) * dof <= sigma_tol**2 * cost1))
        stop_accepted = jnp.select(
            [cost1 == 0, small, near, (cost - cost1 <= ftol * cost) | flat, gs <= gtol],
            [ZERO_COST, XTOL, SIGMA_TOL, FTOL, GTOL], RUNNING)
        stop_first = jnp.select([~finite, cost1 == 0, gs <= gtol, flat],
                                [NONFINITE, ZERO_COST, GTOL, FTOL], RUNNING)
        stop = jnp.where(first, stop_first, jnp.where(accept, stop_accepted, RUNNING))
        stop = jnp.where((stop == RUNNING) & (lam > 1e16), STALLED, stop)
        stop = jnp.where((stop == RUNNING) & (it >= max_iter), MAX_ITER, stop)
        return (a, b, cost_new, N, E, lam, nu, it, stop, jnp.where(first, cost1, cost0), ha, hb,
                pred)

    inf = jnp.asarray(jnp.inf, f)
    N0 = (zeros(n, n), jnp.broadcast_to(jnp.pad(jnp.eye(p, dtype=f), ((0, 1), (n, 1))),
                                        (nv, p + 1, n + p + 1)))
    st = (shared0, views0, inf, N0, zeros(nv, P, k), jnp.asarray(lam0, f), jnp.asarray(2.0, f),
          jnp.asarray(0), jnp.asarray(RUNNING), inf, zeros(n), zeros(nv, p),
          jnp.asarray(0.0, f))
    a, b, cost, N, E, lam, _, it, stop, cost0, _, _, _ = lax.while_loop(
        lambda st: st[8] == RUNNING, body, st)
    U, V, W, ga, gb = _split(N, n)
    return LMSolution(shared=a, views=b, cost=cost, initial_cost=cost0, iterations=it, stop=stop,
                      lam=lam, U=U, V=V, W=W, g_shared=ga, g_views=gb, residuals=E)


def _unpack(shapes, flat):
    """The arrays of `shapes` laid end to end in the vector `flat` (numpy or jax)."""
    out, i = [], 0
    for shape in shapes:
        size = math.prod(shape)
        out.append(flat[i:i + size].reshape(shape))
        i += size
    return out


def _pack_args(shared0, views0, data, weights, mask, scale, max_iter, xtol, ftol, gtol, lam0,
               sigma_tol, n_used):
    """The solver's arguments as one float64 vector and its static layout `(treedef, shapes)`.

    One argument instead of fifteen: each argument of a compiled call costs its own transfer and
    checks, 0.18 ms of a 0.2 ms dispatch for these fifteen (hot, at 15 views) against 0.02 ms for
    one vector (with its concatenation here)."""
    leaves, treedef = jax.tree.flatten((shared0, views0, data, weights, mask, scale, max_iter, xtol,
                                        ftol, gtol, lam0, sigma_tol, n_used))
    leaves = [np.asarray(x, np.float64) for x in leaves]
    flat = np.concatenate([x.reshape(-1) for x in leaves])
    return (treedef, tuple(x.shape for x in leaves)), flat


def _lm_packed(fn, loss, layout, flat):
    """`_lm_impl` on `_pack_args`' vector; the solution as one float64 vector (in `LMSolution`'s field
    order, without the residuals) and the residuals, so that it comes back in two transfers."""
    treedef, shapes = layout
    (shared0, views0, data, weights, mask, scale, max_iter, xtol, ftol, gtol, lam0, sigma_tol,
     n_used) = jax.tree.unflatten(treedef, _unpack(shapes, flat))
    sol = _lm_impl(fn, loss, shared0, views0, data, weights, mask, scale,
                   max_iter.astype(jnp.int64), xtol, ftol, gtol, lam0, sigma_tol, n_used)
    fields = [getattr(sol, name) for name in _SOLUTION_FIELDS]
    return jnp.concatenate([jnp.ravel(x).astype(flat.dtype) for x in fields]), sol.residuals


_SOLUTION_FIELDS = ("shared", "views", "cost", "initial_cost", "iterations", "stop", "lam", "U", "V",
                    "W", "g_shared", "g_views")
# `_solution` rebuilds an LMSolution from leaves in this order, then the residuals.
assert _SOLUTION_FIELDS + ("residuals",) == tuple(f.name for f in dataclasses.fields(LMSolution))


# LMSolution's pytree structure (its fields in order), to rebuild it from leaves: its `__init__` costs
# 0.2 ms, ten times the rest of `_solution`.
_SOLUTION_DEF = jax.tree.structure(LMSolution(*range(len(_SOLUTION_FIELDS) + 1)))


def _solution(flat, residuals, n, nv, p) -> LMSolution:
    """`_lm_packed`'s outputs as an `LMSolution` of numpy arrays."""
    shapes = ((n,), (nv, p), (), (), (), (), (), (n, n), (nv, p, p), (nv, n, p), (n,), (nv, p))
    leaves = _unpack(shapes, np.asarray(flat))
    leaves[4], leaves[5] = np.asarray(int(leaves[4])), np.asarray(int(leaves[5]))  # iterations, stop
    return jax.tree.unflatten(_SOLUTION_DEF, [*leaves, np.asarray(residuals)])


def _build(options: dict):
    return jax.jit(_lm_packed, static_argnames=_STATIC + ("layout",), compiler_options=options)


_lm_options = _options()  # those `_lm` compiles with
_lm = _build(_lm_options)


def _solve(*args):
    """`_lm(*args)`; a compiler option that this jaxlib does not know is dropped, and the program
    compiled again without it."""
    global _lm, _lm_options
    while True:
        with _REBUILD:
            solver, options = _lm, _lm_options
        try:
            return solver(*args)
        except Exception as e:  # jax's runtime error type has changed name between releases
            key = _rejected_option(e, options)
            if key is None:
                raise
            with _REBUILD:
                _UNSUPPORTED.add(key)
                if _lm is solver:  # else another thread has rebuilt it already
                    _lm_options = _options()
                    _lm = _build(_lm_options)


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
    lam0: float = 1e-6,
    sigma_tol: float = 0.0,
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
    - `max_iter`, `xtol`, `ftol`, `gtol`, `sigma_tol`: stopping criteria (see the module docstring;
      `sigma_tol = 0` turns its test off); `lam0`: initial damping relative to the diagonal.
      `max_iter=0` evaluates the start only (stop `MAX_ITER` unless the start already satisfies a
      test).

    **Returns:** an `LMSolution`; `stop` holds the reason (see `STOP_MESSAGES`).
    """
    if loss not in LOSSES:
        raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")
    if not is_count(max_iter):
        raise ValueError(f"max_iter must be an integer >= 0, got {max_iter!r}")
    for name, tol in (("xtol", xtol), ("ftol", ftol), ("gtol", gtol), ("sigma_tol", sigma_tol)):
        if not (is_real(tol) and math.isfinite(float(tol)) and tol >= 0):
            raise ValueError(f"{name} must be a finite number >= 0, got {tol!r}")
    shared0 = np.asarray(shared0, np.float64)
    # The points that count (sigma_tol's degrees of freedom); a float, so that a new count does
    # not compile the solver again.
    n_used = float(np.count_nonzero(np.asarray(weights) > 0))
    if mask is None:
        mask = np.ones_like(shared0)
    views0 = np.asarray(views0, np.float64)
    layout, flat = _pack_args(shared0, views0, data, weights, mask, float(loss_scale), int(max_iter),
                              float(xtol), float(ftol), float(gtol), float(lam0), float(sigma_tol),
                              n_used)
    with jax.enable_x64(True):  # the solver works in float64 whatever the caller's setting
        out, residuals = _solve(fn, loss, layout, flat)
        return _solution(out, residuals, shared0.shape[0], *views0.shape)


def stop_message(stop) -> str:
    return STOP_MESSAGES[int(stop)]


class DenseLMResult(eqx.Module):
    """Result of `dense_lm` (numpy): the solution `x`, its residuals `r` and Jacobian `J`, the cost
    `r @ r`, the iterations used, whether it stopped on a small step or decrease (`converged`) and
    the stop reason in words."""

    x: np.ndarray
    r: np.ndarray
    J: np.ndarray
    cost: float
    iterations: int
    converged: bool
    reason: str


def dense_lm(residual_jacobian: Callable[[np.ndarray], tuple[Any, Any]], x0, *, max_iter: int = 100,
             xtol: float = 1e-12, ftol: float = 1e-14, mu0: float = 1e-3) -> DenseLMResult:
    """Levenberg-Marquardt for a small dense problem (tens of unknowns), iterated in numpy.

    `residual_jacobian(x) -> (r (m,), J (m, n))` is the caller's compiled function (typically
    `jax.jit` of the residual and its `jax.jacfwd`). Marquardt's diagonal damping, divided by 3 after
    an accepted step and multiplied by 4 after a rejected one; the step is rejected when the cost is
    not lower or not finite. Stops on a relative step below `xtol`, a relative cost decrease below
    `ftol`, damping above 1e12 (a local minimum) or `max_iter`.

    Why not `optimistix.LevenbergMarquardt`: for these problems its compilation (20 s for the
    12-unknown hand-eye refinement on a 2-core CPU) dwarfs the solve; here only the residual and
    Jacobian are compiled (about 1 s) and the n x n algebra runs in numpy.
    """
    x = np.asarray(x0, np.float64)
    r, J = (np.asarray(a, np.float64) for a in residual_jacobian(x))
    cost, mu, reason, it, converged = float(r @ r), mu0, "max_iter", 0, False
    if not np.isfinite(cost):
        return DenseLMResult(x, r, J, cost, 0, False, "non-finite residuals at the start")
    for it in range(1, max_iter + 1):  # noqa: B007 (`it` is reported)
        A, g = J.T @ J, J.T @ r
        d = np.maximum(np.diag(A), 1e-300)
        try:
            step = -np.linalg.solve(A + mu * np.diag(d), g)
        except np.linalg.LinAlgError:
            step = np.full_like(x, np.nan)
        if not np.all(np.isfinite(step)):
            mu *= 10.0
            continue
        r_new, J_new = (np.asarray(a, np.float64) for a in residual_jacobian(x + step))
        cost_new = float(r_new @ r_new)
        if np.isfinite(cost_new) and cost_new < cost:
            small = np.linalg.norm(step) <= xtol * (np.linalg.norm(x) + xtol)
            flat = cost - cost_new <= ftol * cost
            x, r, J, cost = x + step, r_new, J_new, cost_new
            mu = max(mu / 3.0, 1e-12)
            if small or flat or cost == 0.0:
                reason = "small step" if small else "small decrease" if flat else "zero cost"
                converged = True
                break
        elif np.linalg.norm(step) <= xtol * (np.linalg.norm(x) + xtol):
            # Even a tiny step does not lower the cost: x is a minimum to rounding.
            reason, converged = "small step", True
            break
        else:
            mu *= 4.0
            if mu > 1e12:
                reason = "damping at its ceiling (local minimum)"
                break
    return DenseLMResult(x, r, J, cost, it, converged, reason)
