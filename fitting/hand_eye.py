"""Hand-eye calibration `AX = XB` of an eye-in-hand camera, closed form then joint least squares.

Inputs follow `cv2.calibrateHandEye`: for each station i the gripper pose in the robot base
`T_base_gripper_i` (`R_gripper2base`, `t_gripper2base`) and the calibration target's pose in the camera
`T_cam_target_i` (`R_target2cam`, `t_target2cam`, e.g. from `cv2.solvePnP`). The unknown is
`X = T_gripper_cam` (OpenCV's `R_cam2gripper`, `t_cam2gripper`): with the target fixed in the base at
`Y = T_base_target`, every station satisfies

    T_base_gripper_i @ X @ T_cam_target_i = Y,

and every pair (i, j) gives `A X = X B` with `A = T_base_gripper_j^-1 T_base_gripper_i` (gripper
motion) and `B = T_cam_target_j T_cam_target_i^-1` (camera motion).

1. Closed form (Park & Martin 1994): the rotation axes satisfy `log R_A = R_X log R_B`, solved for
   `R_X` over all pairs by orthogonal Procrustes (SVD, so `det = +1` always), then the translation from
   the stacked `(R_A - I) t_X = R_X t_B - t_A` by linear least squares.
2. Refinement: joint Levenberg-Marquardt (`fitting.lm.dense_lm`) over `X` and `Y` (12 unknowns, on
   SE(3) through jaxlie's exp) of the per-station residuals between the observed `T_cam_target_i` and
   its prediction `X^-1 T_base_gripper_i^-1 Y`: rotation `log(R_pred^T R_obs)` and translation `t_pred
   - t_obs`, each scaled by its RMS at the closed form (rerun once with the RMS at the first solution),
   which makes radians and metres commensurate. Each measurement enters once, unlike the O(N^2)
   correlated pairs of the closed forms.

References: F. Park, B. Martin, "Robot sensor calibration: solving AX = XB on the Euclidean group",
IEEE T-RA 1994; R. Tsai, R. Lenz, IEEE T-RA 1989; OpenCV `calibrateHandEye` (the oracle in tests).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
from jaxtyping import Array, Bool, Float

from diffcam import _checks

from .lm import dense_lm


class HandEyeResult(eqx.Module):
    """Result of `calibrate_hand_eye`.

    **Fields:**

    - `R_cam2gripper`, `t_cam2gripper`: `(3, 3)`, `(3,)` as `cv2.calibrateHandEye` returns them.
    - `T_gripper_cam`: the same as a `(4, 4)` pose (`X`, the `T_ee_cam` of `diffcam.frames`).
    - `T_base_target`: `(4, 4)` pose of the calibration target in the robot base (`Y`).
    - `rms_rotation` (rad), `rms_translation`: per-station residual RMS at the solution.
    - `converged`: the refinement stopped on a small step or decrease (True for `refine=False`).
    """

    R_cam2gripper: Float[Array, "3 3"]
    t_cam2gripper: Float[Array, " 3"]
    T_gripper_cam: Float[Array, "4 4"]
    T_base_target: Float[Array, "4 4"]
    rms_rotation: Float[Array, ""]
    rms_translation: Float[Array, ""]
    converged: Bool[Array, ""]


def _poses(R, t, name):
    R = _checks.as_float_array(np.asarray(R), f"R_{name}")
    t = _checks.as_float_array(np.asarray(t), f"t_{name}")
    if R.ndim != 3 or R.shape[1:] != (3, 3):
        raise ValueError(f"R_{name} must have shape (N, 3, 3), got {tuple(R.shape)}")
    t = t.reshape(t.shape[0], 3) if t.ndim >= 2 and t.size == 3 * t.shape[0] else t
    if t.shape != (R.shape[0], 3):
        raise ValueError(f"t_{name} must have shape (N, 3) or (N, 3, 1) with N = {R.shape[0]}, "
                         f"got {tuple(t.shape)}")
    _checks.check_finite(R, f"R_{name}")
    _checks.check_finite(t, f"t_{name}")
    orth = np.abs(np.einsum("nji,njk->nik", np.asarray(R), np.asarray(R)) - np.eye(3)).max()
    if orth > 1e-6 or np.any(np.linalg.det(np.asarray(R)) < 0):
        raise ValueError(f"R_{name} must hold rotation matrices (orthonormal, det +1); "
                         f"max |R^T R - I| = {orth:.2e}")
    return jaxlie.SE3.from_rotation_and_translation(jaxlie.SO3.from_matrix(R), t)


def _procrustes(a, b):
    """Rotation R minimising sum |a_k - R b_k|^2 (Kabsch), with det R = +1."""
    H = b.T @ a
    U, _, Vt = jnp.linalg.svd(H)
    d = jnp.sign(jnp.linalg.det(Vt.T @ U.T))
    D = jnp.diag(jnp.array([1.0, 1.0, d], dtype=a.dtype))
    return Vt.T @ D @ U.T


def _pairs(n):
    i, j = np.triu_indices(n, k=1)
    return i, j


def hand_eye_park(T_bg: jaxlie.SE3, T_ct: jaxlie.SE3) -> jaxlie.SE3:
    """Park & Martin's closed form over all station pairs; returns `X = T_gripper_cam`."""
    n = T_bg.parameters().shape[0]
    i, j = _pairs(n)
    get = lambda T, k: jaxlie.SE3(T.parameters()[k])
    A = get(T_bg, j).inverse() @ get(T_bg, i)
    B = get(T_ct, j) @ get(T_ct, i).inverse()
    alpha = A.rotation().log()
    beta = B.rotation().log()
    R = _procrustes(alpha, beta)
    RA = A.rotation().as_matrix()
    lhs = (RA - jnp.eye(3, dtype=RA.dtype)).reshape(-1, 3)
    rhs = (jnp.einsum("ij,nj->ni", R, B.translation()) - A.translation()).reshape(-1)
    t, *_ = jnp.linalg.lstsq(lhs, rhs)
    return jaxlie.SE3.from_rotation_and_translation(jaxlie.SO3.from_matrix(R), t)


def _mean_pose(T: jaxlie.SE3) -> jaxlie.SE3:
    Rm = jnp.mean(T.rotation().as_matrix(), axis=0)
    U, _, Vt = jnp.linalg.svd(Rm)
    d = jnp.sign(jnp.linalg.det(U @ Vt))
    R = U @ jnp.diag(jnp.array([1.0, 1.0, d], dtype=Rm.dtype)) @ Vt
    return jaxlie.SE3.from_rotation_and_translation(jaxlie.SO3.from_matrix(R),
                                                    jnp.mean(T.translation(), axis=0))


def _station_residuals(X, Y, T_bg, T_ct):
    pred = X.inverse() @ T_bg.inverse() @ Y  # predicted T_cam_target, batched over stations
    rot = (pred.rotation().inverse() @ T_ct.rotation()).log()
    return rot, pred.translation() - T_ct.translation()


def _refine_residuals(delta, X0, Y0, T_bg, T_ct, w_r, w_t):
    X = X0 @ jaxlie.SE3.exp(delta[:6])
    Y = Y0 @ jaxlie.SE3.exp(delta[6:])
    rot, tr = _station_residuals(X, Y, T_bg, T_ct)
    return jnp.concatenate([(rot / w_r).ravel(), (tr / w_t).ravel()])


@jax.jit
def _refine_linearize(delta, X0, Y0, T_bg, T_ct, w_r, w_t):
    args = (X0, Y0, T_bg, T_ct, w_r, w_t)
    return _refine_residuals(delta, *args), jax.jacfwd(_refine_residuals)(delta, *args)


def _refine(X0, Y0, T_bg, T_ct, w_r, w_t, xtol, max_steps):
    """Joint LM over the tangent updates of X and Y (12 unknowns), from X0, Y0."""
    dtype = X0.parameters().dtype
    sol = dense_lm(lambda d: _refine_linearize(jnp.asarray(d, dtype), X0, Y0, T_bg, T_ct, w_r, w_t),
                   np.zeros(12), max_iter=max_steps, xtol=xtol, ftol=0.0)
    d = jnp.asarray(sol.x, dtype)
    return X0 @ jaxlie.SE3.exp(d[:6]), Y0 @ jaxlie.SE3.exp(d[6:]), sol.converged


@jax.jit
def _closed_form(T_bg, T_ct):
    X = hand_eye_park(T_bg, T_ct)
    return X, _mean_pose(T_bg @ X @ T_ct)


@jax.jit
def _weights(X, Y, T_bg, T_ct):
    rot, tr = _station_residuals(X, Y, T_bg, T_ct)
    return _rms(rot, tr)


def _rms(rot, tr):
    return (jnp.sqrt(jnp.mean(jnp.sum(rot * rot, axis=-1))),
            jnp.sqrt(jnp.mean(jnp.sum(tr * tr, axis=-1))))


def calibrate_hand_eye(
    R_gripper2base,
    t_gripper2base,
    R_target2cam,
    t_target2cam,
    *,
    refine: bool = True,
    max_steps: int = 100,
) -> HandEyeResult:
    """Eye-in-hand calibration: `X = T_gripper_cam` from N >= 3 stations (`cv2.calibrateHandEye`).

    **Arguments:**

    - `R_gripper2base`, `t_gripper2base`: `(N, 3, 3)`, `(N, 3)` (or `(N, 3, 1)`) gripper poses in the
      robot base, from the arm's forward kinematics.
    - `R_target2cam`, `t_target2cam`: the calibration target's poses in the camera.
    - `refine`: run the joint least-squares refinement after Park & Martin's closed form.
    - `max_steps`: iterations of the refinement.

    **Returns:** a `HandEyeResult`. Raises `ValueError` for fewer than 3 stations, shapes that do not
    match, non-rotation matrices or non-finite input. The rotation is only determined when the
    gripper motions rotate about at least two non-parallel axes; with degenerate motions the result is
    arbitrary along the missing direction (as for OpenCV).
    """
    T_bg = _poses(R_gripper2base, t_gripper2base, "gripper2base")
    T_ct = _poses(R_target2cam, t_target2cam, "target2cam")
    n = T_bg.parameters().shape[0]
    if T_ct.parameters().shape[0] != n:
        raise ValueError(f"got {n} gripper poses but {T_ct.parameters().shape[0]} target poses")
    if n < 3:
        raise ValueError(f"hand-eye calibration needs at least 3 stations (2 motions), got {n}")
    X, Y = _closed_form(T_bg, T_ct)
    converged = True
    if refine:
        dtype = T_bg.parameters().dtype
        eps = jnp.finfo(dtype).eps
        xtol = float(np.sqrt(eps)) * (1e-3 if dtype == jnp.float64 else 1.0)
        for _ in range(2):
            w_r, w_t = _weights(X, Y, T_bg, T_ct)
            # Noise-free data: any positive weights give the same solution.
            w_r = jnp.maximum(w_r, 1e3 * eps)
            w_t = jnp.maximum(w_t, 1e3 * eps * (1.0 + jnp.max(jnp.abs(T_ct.translation()))))
            X, Y, converged = _refine(X, Y, T_bg, T_ct, w_r, w_t, xtol, int(max_steps))
    rms_r, rms_t = _weights(X, Y, T_bg, T_ct)
    Xm = X.as_matrix()
    return HandEyeResult(R_cam2gripper=Xm[:3, :3], t_cam2gripper=Xm[:3, 3], T_gripper_cam=Xm,
                         T_base_target=Y.as_matrix(), rms_rotation=rms_r, rms_translation=rms_t,
                         converged=jnp.asarray(converged))


__all__ = ["HandEyeResult", "calibrate_hand_eye", "hand_eye_park"]


