"""Joint camera / hand-eye / arm calibration of an eye-in-hand camera on a constant-curvature arm.

A fixed chessboard is imaged by the camera on the tip of a CC segment at M commanded configurations
`q_i = (alpha_i, beta_i, l_i)`. One least-squares problem fits everything that maps a board corner to
its pixel,

    uv_ij = project(K, k1, k2; T_cam_base(q_i) @ T_base_board @ X_j),
    T_cam_base(q) = (cc_forward(g_a alpha, beta, g_l l + l_0) @ T_ee_cam)^-1,

with 21 parameters in this order (`PARAM_NAMES`): the intrinsics `fx, fy, cx, cy, k1, k2` (OpenCV
model, `p1 = p2 = k3 = 0`), the hand-eye transform `T_ee_cam` as `(rvec, t)`, the board pose in the base
`T_base_board` as `(rvec, t)`, and the arm's model corrections: a length gain `g_l` and offset `l_0`
(actuated length vs commanded) and a bending gain `g_a`. `beta` is taken as commanded (the bending
plane is set by the actuator geometry, a gain on it is not observable from a single board).

Solver: Levenberg-Marquardt (`fitting.lm.dense_lm`, Marquardt's diagonal scaling) on the stacked pixel
residuals with the Jacobian by `jax.jacfwd` (21 forward tangents, the cheap direction here), jitted once
per data shape.
Covariance: `sigma^2 (J^T J)^-1` at the solution with `sigma^2 = |r|^2 / (m - n)`.

`sequential_calibration` is the usual three-stage pipeline the joint fit is compared with: camera
first (`fitting.calibrate_camera` from the same views), then hand-eye (`fitting.hand_eye`) with the
nominal (uncorrected) arm poses, then the arm corrections by fitting the CC tip positions to the tip
positions those two stages imply. Each stage inherits the errors of the one before: the hand-eye
stage absorbs the arm's miscalibration, which the last stage can no longer separate out.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from diffcam.camera import Camera
from diffcam.distortion import OpenCVDistortion
from diffcam.kinematics.constant_curvature import cc_rotation_position
from diffcam.pinhole import Intrinsics
from diffcam.rotation import inverse, pose_matrix, rvec_from_matrix

from .lm import dense_lm

PARAM_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2",
               "he_rx", "he_ry", "he_rz", "he_tx", "he_ty", "he_tz",
               "bd_rx", "bd_ry", "bd_rz", "bd_tx", "bd_ty", "bd_tz",
               "length_gain", "length_offset", "bending_gain")
N_PARAMS = len(PARAM_NAMES)


def pack(camera_matrix, k1k2, T_ee_cam, T_base_board, corrections) -> np.ndarray:
    """The 21-vector of `PARAM_NAMES` from its parts (`corrections = (g_l, l_0, g_a)`)."""
    K = np.asarray(camera_matrix, float)
    he = np.asarray(T_ee_cam, float)
    bd = np.asarray(T_base_board, float)
    return np.concatenate([[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], np.asarray(k1k2, float)[:2],
                           np.asarray(rvec_from_matrix(jnp.asarray(he[:3, :3]))), he[:3, 3],
                           np.asarray(rvec_from_matrix(jnp.asarray(bd[:3, :3]))), bd[:3, 3],
                           np.asarray(corrections, float)])


def _K(theta):
    z, o = jnp.zeros((), theta.dtype), jnp.ones((), theta.dtype)
    return jnp.stack([jnp.stack([theta[0], z, theta[2]]), jnp.stack([z, theta[1], theta[3]]),
                      jnp.stack([z, z, o])])


def corrected_configuration(q_cmd, corrections):
    """Actuated `(alpha, beta, l)` `(..., 3)` of commanded ones: `(g_a alpha, beta, g_l l + l_0)`."""
    q = jnp.asarray(q_cmd)
    g_l, l_0, g_a = corrections[0], corrections[1], corrections[2]
    return jnp.stack([g_a * q[..., 0], q[..., 1], g_l * q[..., 2] + l_0], axis=-1)


def arm_pose(q_cmd, corrections):
    """`T_base_ee` `(..., 4, 4)` of commanded configurations under the arm corrections."""
    q = corrected_configuration(q_cmd, corrections)
    R, p = cc_rotation_position(q[..., 0], q[..., 1], q[..., 2])
    top = jnp.concatenate([R, p[..., None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], R.dtype), R.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def tip_position(q_cmd, corrections):
    """Tip positions `(..., 3)` predicted for commanded configurations."""
    return arm_pose(q_cmd, corrections)[..., :3, 3]


def _view_poses(theta, q_cmd):
    """`T_cam_board` `(M, 4, 4)` for each commanded configuration."""
    T_ee_cam = pose_matrix(theta[6:9], theta[9:12])
    T_base_board = pose_matrix(theta[12:15], theta[15:18])
    T_base_cam = arm_pose(q_cmd, theta[18:21]) @ T_ee_cam
    return inverse(T_base_cam) @ T_base_board


def predict_pixels(theta, q_cmd, board_points):
    """Pixels `(M, N, 2)` of the `(N, 3)` board corners at the `(M, 3)` commanded configurations
    (NaN for a corner behind the camera).

    The camera model itself (`diffcam.Camera`) rather than the validating front door
    `project_points`: inside the solver's `jacfwd` over 21 parameters the front door's checks and
    fences only add compile time (they made the fit's first call ~2x slower).
    """
    theta = jnp.asarray(theta)
    T = _view_poses(theta, jnp.asarray(q_cmd))
    z = jnp.zeros((), theta.dtype)
    cam = Camera(Intrinsics(fx=theta[0], fy=theta[1], cx=theta[2], cy=theta[3], skew=z),
                 OpenCVDistortion.from_coeffs(jnp.concatenate([theta[4:6], jnp.zeros(3, theta.dtype)])))
    X = jnp.asarray(board_points, theta.dtype)
    P = jnp.einsum("mij,nj->mni", T[:, :3, :3], X) + T[:, None, :3, 3]
    return cam.project(P)[0]


@jax.jit
def _residual_jacobian(theta, q_cmd, board_points, image_points):
    def r(t):
        return (predict_pixels(t, q_cmd, board_points) - image_points).reshape(-1)

    return r(theta), jax.jacfwd(r)(theta)


@dataclasses.dataclass(frozen=True)
class JointCalibrationResult:
    """What `joint_calibration` returns (numpy).

    - `params` `(21,)` in `PARAM_NAMES` order; `covariance` `(21, 21)` `sigma^2 (J^T J)^-1`;
      `std` its diagonal's square root; `sigma` the estimated pixel noise; `rms` the RMS residual.
    - `camera_matrix`, `dist_coeffs` (OpenCV 5-vector), `T_ee_cam`, `T_base_board`, `corrections`
      `(g_l, l_0, g_a)`: the parts of `params`.
    - `converged`, `reason`, `iterations`: the solver's verdict.
    """

    params: np.ndarray
    covariance: np.ndarray
    std: np.ndarray
    sigma: float
    rms: float
    converged: bool
    reason: str
    iterations: int

    @property
    def camera_matrix(self):
        return np.asarray(_K(jnp.asarray(self.params)))

    @property
    def dist_coeffs(self):
        return np.concatenate([self.params[4:6], np.zeros(3)])

    @property
    def T_ee_cam(self):
        return np.asarray(pose_matrix(jnp.asarray(self.params[6:9]), jnp.asarray(self.params[9:12])))

    @property
    def T_base_board(self):
        return np.asarray(pose_matrix(jnp.asarray(self.params[12:15]),
                                      jnp.asarray(self.params[15:18])))

    @property
    def corrections(self):
        return self.params[18:21].copy()

    def as_dict(self):
        return {n: (float(v), float(s)) for n, v, s in zip(PARAM_NAMES, self.params, self.std)}


def _check_data(q_cmd, board_points, image_points):
    q = np.asarray(q_cmd, float)
    X = np.asarray(board_points, float)
    uv = np.asarray(image_points, float)
    if q.ndim != 2 or q.shape[1] != 3:
        raise ValueError(f"q_cmd must be (M, 3) commanded (alpha, beta, l), got {q.shape}")
    if X.ndim != 2 or X.shape[1] != 3:
        raise ValueError(f"board_points must be (N, 3), got {X.shape}")
    if uv.shape != (q.shape[0], X.shape[0], 2):
        raise ValueError(f"image_points must be (M, N, 2) = {(q.shape[0], X.shape[0], 2)}, "
                         f"got {uv.shape}")
    for a, name in ((q, "q_cmd"), (X, "board_points"), (uv, "image_points")):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} contains NaN or infinite values")
    if 2 * uv.shape[0] * uv.shape[1] <= N_PARAMS:
        raise ValueError(f"{2 * uv.size // 2} pixel coordinates cannot determine {N_PARAMS} "
                         "parameters")
    return q, X, uv


def joint_calibration(q_cmd, board_points, image_points, initial, *, max_iter: int = 100,
                      xtol: float = 1e-12, ftol: float = 1e-14) -> JointCalibrationResult:
    """Fit all 21 parameters jointly by Levenberg-Marquardt (see the module docstring).

    **Arguments:**

    - `q_cmd`: `(M, 3)` commanded CC configurations `(alpha, beta, l)`.
    - `board_points`: `(N, 3)` board corners in the board frame.
    - `image_points`: `(M, N, 2)` detected corners (every corner seen in every view).
    - `initial`: `(21,)` start in `PARAM_NAMES` order (e.g. nominal values, or `pack` of a
      sequential calibration).
    - `max_iter`, `xtol`, `ftol`: stop after this many iterations, a relative step below `xtol` or a
      relative cost decrease below `ftol`.

    **Returns:** a `JointCalibrationResult`. Raises `ValueError` for bad shapes or non-finite input;
    a rank-deficient problem (too few or degenerate configurations) is returned with
    `converged=False` and the reason, and an infinite `std` on the undetermined parameters.
    """
    q, X, uv = _check_data(q_cmd, board_points, image_points)
    theta = np.asarray(initial, float)
    if theta.shape != (N_PARAMS,) or not np.all(np.isfinite(theta)):
        raise ValueError(f"initial must be a finite ({N_PARAMS},) vector, got shape {theta.shape}")
    qj, Xj, uvj = jnp.asarray(q), jnp.asarray(X), jnp.asarray(uv)
    sol = dense_lm(lambda t: _residual_jacobian(jnp.asarray(t), qj, Xj, uvj), theta,
                   max_iter=max_iter, xtol=xtol, ftol=ftol)
    theta, r, J, cost, reason, it = sol.x, sol.r, sol.J, sol.cost, sol.reason, sol.iterations
    converged = sol.converged
    m = r.size
    s2 = cost / (m - N_PARAMS)
    A = J.T @ J
    dsc = np.sqrt(np.diag(A))
    dsc = np.where(dsc > 0, dsc, 1.0)
    An = A / dsc[:, None] / dsc[None, :]
    ev = np.linalg.eigvalsh(An)
    if ev[0] <= 1e-14 * ev[-1]:
        cov = np.full((N_PARAMS, N_PARAMS), np.inf)
        converged, reason = False, "rank-deficient Jacobian: the configurations do not determine " \
                                   "every parameter"
    else:
        cov = s2 * np.linalg.inv(An) / dsc[:, None] / dsc[None, :]
    return JointCalibrationResult(params=theta, covariance=cov, std=np.sqrt(np.diag(cov)),
                                  sigma=float(np.sqrt(s2)), rms=float(np.sqrt(cost / (m / 2))),
                                  converged=bool(converged), reason=reason, iterations=it)


# --------------------------------------------------------------------------------------------------
# Sequential calibration (the baseline)


@jax.jit
def _tip_residual(corr, q_cmd, p_obs):
    return (tip_position(q_cmd, corr) - p_obs).reshape(-1)


def _fit_corrections(q_cmd, p_obs, x0=(1.0, 0.0, 1.0), iters=30):
    x = jnp.asarray(x0, float)
    q, p = jnp.asarray(q_cmd), jnp.asarray(p_obs)
    jac = jax.jit(jax.jacfwd(_tip_residual))
    for _ in range(iters):
        r, J = _tip_residual(x, q, p), jac(x, q, p)
        step = jnp.linalg.lstsq(J, -r)[0]
        x = x + step
        if float(jnp.linalg.norm(step)) < 1e-13:
            break
    return np.asarray(x)


def sequential_calibration(q_cmd, board_points, image_points, image_size):
    """Camera, then hand-eye with the nominal arm, then arm corrections; returns `pack`'s vector.

    **Returns:** `(params, stages)`: the 21-vector in `PARAM_NAMES` order and a dict with each
    stage's result (`camera`: `CalibrationResult`, `hand_eye`: `HandEyeResult`).
    """
    from .calibrate import calibrate_camera
    from .hand_eye import calibrate_hand_eye

    q, X, uv = _check_data(q_cmd, board_points, image_points)
    cam = calibrate_camera([X] * len(q), list(uv), image_size, distortion="opencv4",
                           fix=("tangential",))
    T_cam_board = np.asarray(pose_matrix(jnp.asarray(cam.rvecs), jnp.asarray(cam.tvecs)))
    T_base_ee = np.asarray(arm_pose(jnp.asarray(q), jnp.array([1.0, 0.0, 1.0])))
    he = calibrate_hand_eye(T_base_ee[:, :3, :3], T_base_ee[:, :3, 3], T_cam_board[:, :3, :3],
                            T_cam_board[:, :3, 3])
    X_he, Y = np.asarray(he.T_gripper_cam), np.asarray(he.T_base_target)
    # Tip poses implied by the camera and the hand-eye stages: T_base_ee = Y T_board_cam X^-1.
    T_tip = Y @ np.linalg.inv(T_cam_board) @ np.linalg.inv(X_he)
    corr = _fit_corrections(q, T_tip[:, :3, 3])
    params = pack(cam.camera_matrix, cam.dist_coeffs[:2], X_he, Y, corr)
    return params, {"camera": cam, "hand_eye": he}


_predict_pixels = jax.jit(predict_pixels)


def simulate_views(params, q_cmd, board_points, noise_px, rng):
    """Noisy pixels `(M, N, 2)` of the board under `params` (for tests and examples)."""
    uv = np.asarray(_predict_pixels(jnp.asarray(params), jnp.asarray(q_cmd),
                                   jnp.asarray(board_points)))
    return uv + rng.normal(0.0, noise_px, uv.shape)


__all__ = ["JointCalibrationResult", "PARAM_NAMES", "arm_pose", "corrected_configuration",
           "joint_calibration", "pack", "predict_pixels", "sequential_calibration",
           "simulate_views", "tip_position"]
