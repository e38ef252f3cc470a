"""Stereo calibration: joint refinement of two cameras and their rig, mirroring `cv2.stereoCalibrate`.

Convention (OpenCV's and Bouguet's): the rig `(R, T)` maps left-camera coordinates to right-camera
coordinates, `X_right = R X_left + T`; `E = [T]_x R` and `F = K_r^-T E K_l^-1` (scaled to `F[2, 2] = 1`)
so that `x_r^T F x_l = 0` for pixels. Each view's left pose is the board -> left-camera pose.

The shared block of the Schur-complement LM is `[left intrinsics, right intrinsics, rig rvec, rig T]`
(each camera in the layout of `fitting.calibrate`); the per-view blocks are the left poses. The
initialisation calibrates each camera alone (unless its intrinsics are given and fixed) and takes the
rig as the per-view median of `R_r R_l^T`, `t_r - R t_l` (as OpenCV does).

`rms` is OpenCV's: `sqrt(sum over both cameras' points of |e|^2 / (number of points of both))`.
"""

from __future__ import annotations

import dataclasses
import functools

import jax.numpy as jnp
import numpy as np

from . import lm, zhang
from .calibrate import (
    CameraModel,
    _camera_matrix_from,
    _image_size,
    _layout,
    _schur_cov,
    all_residuals,
    calibrate_camera,
    centre_poses,
    check_in_image,
    check_reject,
    check_views,
    focal_verdict,
    names_tuple,
    pad_views,
    pose_sigmas,
    reject_loop,
    rotate,
    settle_sigma_tol,
    std_opencv_order,
    target_centres,
    uncentre_poses,
    verdict,
    view_counts,
)

# A baseline below this fraction of the target's distance is zero (the same images given twice).
BASELINE_MIN = 1e-6


@dataclasses.dataclass(frozen=True)
class StereoModel:
    """Residuals of one view for both cameras: `(2P, 2)`, left points first."""

    cam: CameraModel

    def __call__(self, a, pose, data):
        X, uvl, uvr, tie = data
        n = self.cam.n
        al, ar, rig = a[:n], a[n:2 * n], a[2 * n:]
        Xl = rotate(pose[:3], X) + pose[3:]
        Xr = rotate(rig[:3], Xl) + rig[3:]
        el = self.cam.camera(al, tie).project(Xl)[0] - uvl
        er = self.cam.camera(ar, tie).project(Xr)[0] - uvr
        return jnp.concatenate([el, er], axis=0)


@dataclasses.dataclass(frozen=True, eq=False)
class StereoCalibrationResult:
    """What `stereo_calibrate` returns (numpy arrays, OpenCV layouts).

    `rms`; `camera_matrix_left/right`, `dist_coeffs_left/right`; `R`, `T` (right <- left), `om`
    (`rvec` of R); `E`, `F`; `rvecs`, `tvecs` (board -> left camera per view); `per_view_errors`
    (V x 2: left, right RMS per view, as `cv2.stereoCalibrate`'s perViewErrors); 1-sigma values
    `std_intrinsics_left/right` (OpenCV's 18-entry order), `std_om`, `std_T`, `std_extrinsics`,
    `std_skew_left/right` (0 when the skew is fixed, as by default); `covariance` of the shared
    block (`param_names` order); `converged`, `reason`, `iterations`; `residuals_left/right` (rejected
    corners' too, at the solution that left them out) and `inliers_left/right` per view;
    `rejected`: `(view, corner, "left" | "right")` removed by outlier rejection. `T` is `(3,)`:
    `T.reshape(3, 1)` for OpenCV functions that take a column (`cv2.stereoRectify`).
    """

    rms: float
    camera_matrix_left: np.ndarray
    dist_coeffs_left: np.ndarray
    camera_matrix_right: np.ndarray
    dist_coeffs_right: np.ndarray
    R: np.ndarray
    T: np.ndarray
    om: np.ndarray
    E: np.ndarray
    F: np.ndarray
    rvecs: np.ndarray
    tvecs: np.ndarray
    per_view_errors: np.ndarray
    std_intrinsics_left: np.ndarray
    std_intrinsics_right: np.ndarray
    std_om: np.ndarray
    std_T: np.ndarray
    covariance: np.ndarray
    param_names: tuple
    sigma: float
    converged: bool
    reason: str
    iterations: int
    image_size: tuple
    distortion: str
    residuals_left: list
    residuals_right: list
    std_skew_left: float = 0.0
    std_skew_right: float = 0.0
    rejected: list = dataclasses.field(default_factory=list)
    inliers_left: list = dataclasses.field(default_factory=list)
    inliers_right: list = dataclasses.field(default_factory=list)
    _poses: tuple = dataclasses.field(repr=False, default=())  # V^-1, W, mask, s2, cov, centres

    @functools.cached_property
    def std_extrinsics(self) -> np.ndarray:
        """(V x 6): 1-sigma of `[rvec, tvec]` per view (computed on first use)."""
        Vinv, W, mask, s2, cov, c = self._poses
        return pose_sigmas(Vinv, W, mask, cov, s2, self.rvecs, c)

    @property
    def model(self) -> str:
        return "fisheye" if self.distortion == "fisheye" else "opencv"

    @property
    def camera_left(self):
        from diffcam.projection import camera_from_opencv

        return camera_from_opencv(self.camera_matrix_left, self.dist_coeffs_left, model=self.model)

    @property
    def camera_right(self):
        from diffcam.projection import camera_from_opencv

        return camera_from_opencv(self.camera_matrix_right, self.dist_coeffs_right, model=self.model)


def _skew(t):
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0.0]])


def essential_fundamental(R, T, K_left, K_right):
    """`E = [T]_x R` and `F = K_r^-T E K_l^-1` scaled to `F[2, 2] = 1` (OpenCV's normalisation)."""
    E = _skew(T) @ R
    F = np.linalg.inv(K_right).T @ E @ np.linalg.inv(K_left)
    if abs(F[2, 2]) > 1e-300:
        F = F / F[2, 2]
    return E, F


def _shared_from(K, D, model: CameraModel, tie: bool):
    a = np.zeros(model.n)
    a[0] = K[0, 0]
    a[1] = K[1, 1] / K[0, 0] if tie else K[1, 1]
    a[2], a[3], a[4] = K[0, 2], K[1, 2], K[0, 1]
    D = np.asarray(D, float).reshape(-1)
    k = min(len(D), model.nd)
    a[5:5 + k] = D[:k]
    return a


def stereo_calibrate(
    object_points,
    image_points_left,
    image_points_right,
    image_size,
    *,
    distortion: str = "opencv5",
    fix=(),
    free=(),
    fix_intrinsic: bool = False,
    camera_matrix_left=None,
    dist_coeffs_left=None,
    camera_matrix_right=None,
    dist_coeffs_right=None,
    loss: str = "l2",
    loss_scale: float = 1.0,
    reject_outliers: float | None = None,
    max_iter: int = 200,
    xtol: float = 1e-10,
    ftol: float = 1e-12,
    gtol: float = 1e-10,
    sigma_tol: float = 5e-4,
) -> StereoCalibrationResult:
    """Calibrate a stereo rig from synchronised views of a planar target, like `cv2.stereoCalibrate`.

    **Arguments:**

    - `object_points`: per view, `(N_i, 3)` target points; `image_points_left/right`: per view,
      `(N_i, 2)` pixels of the same points in each camera.
    - `image_size`: `(width, height)` (both cameras).
    - `distortion`, `fix`, `free`, `loss`, `loss_scale`: as in `calibrate_camera`, for both cameras.
    - `reject_outliers`: `k`: as in `calibrate_camera` (each camera's start, then the joint
      refinement): corners beyond `k` robust sigmas are removed, in the camera where they are off,
      and the rig re-solved until the set is stable (at most 5 rounds); `rejected` lists them.
    - `fix_intrinsic`: hold both cameras' intrinsics and distortion at the given
      `camera_matrix_left/right`, `dist_coeffs_left/right` (OpenCV's CALIB_FIX_INTRINSIC) and estimate
      the rig only. Otherwise given matrices are initial guesses and everything is refined jointly.
    - `max_iter`, `xtol`, `ftol`, `gtol`, `sigma_tol`: the Levenberg-Marquardt stopping criteria, as
      in `calibrate_camera` (for each camera's start and for the joint refinement).

    **Returns:** a `StereoCalibrationResult`.
    """
    size = _image_size(image_size)
    obj, imgl = check_views(object_points, image_points_left, "image_points_left")
    _, imgr = check_views(object_points, image_points_right, "image_points_right")
    fix = names_tuple(fix)  # (read once: it is passed on below)
    model, names, mask, fixed, tie = _layout(distortion, fix, free)
    if fix_intrinsic and (camera_matrix_left is None or camera_matrix_right is None):
        raise ValueError("fix_intrinsic=True needs camera_matrix_left and camera_matrix_right")
    check_reject(reject_outliers)
    kw = dict(distortion=distortion, fix=fix, free=free, loss=loss, loss_scale=loss_scale,
              reject_outliers=reject_outliers, max_iter=max_iter, xtol=xtol, ftol=ftol, gtol=gtol,
              sigma_tol=sigma_tol)
    all_fixed = tuple(names)
    check_in_image(imgl, size, "image_points_left")
    check_in_image(imgr, size, "image_points_right")

    def mono(side, img, K, D, **kw):
        try:
            return calibrate_camera(obj, img, size, camera_matrix=K, dist_coeffs=D, **kw)
        except ValueError as e:  # (DegenerateViewsError too) named for the camera it is about
            raise type(e)(f"{side} camera: {e}") from e

    if fix_intrinsic:
        kw_fixed = dict(kw, fix=fix + all_fixed, free=())
        mono_l = mono("left", imgl, camera_matrix_left, dist_coeffs_left, **kw_fixed)
        mono_r = mono("right", imgr, camera_matrix_right, dist_coeffs_right, **kw_fixed)
        Kl, Dl = np.asarray(camera_matrix_left, float), np.asarray(
            dist_coeffs_left if dist_coeffs_left is not None else np.zeros(model.nd), float)
        Kr, Dr = np.asarray(camera_matrix_right, float), np.asarray(
            dist_coeffs_right if dist_coeffs_right is not None else np.zeros(model.nd), float)
        mask_cam = np.zeros_like(mask)
    else:
        mono_l = mono("left", imgl, camera_matrix_left, dist_coeffs_left, **kw)
        mono_r = mono("right", imgr, camera_matrix_right, dist_coeffs_right, **kw)
        Kl, Dl = mono_l.camera_matrix, mono_l.dist_coeffs
        Kr, Dr = mono_r.camera_matrix, mono_r.dist_coeffs
        mask_cam = mask
    # Rig from the per-view relative poses: the median is robust to a view with a poor pose. That of
    # the rotation matrices' entries, projected onto SO(3): near a half turn (a camera mounted
    # upside down), rotation vectors of the same rotation point both ways, and their median (over
    # an even number of views, the mean of the middle two) was a start 180 degrees off, which the
    # refinement absorbed into negative focal lengths.
    Rl = zhang.rotation_np(mono_l.rvecs)
    Rr = zhang.rotation_np(mono_r.rvecs)
    Rrel = Rr @ np.swapaxes(Rl, -1, -2)
    Rmed = np.median(Rrel, axis=0)
    # (A camera whose own calibration is not finite gives a start that is not either: the solver
    # then stops on it, and the result names that camera.)
    om = zhang.nearest_rotation_vectors(Rmed[None])[0] if np.isfinite(Rmed).all() else np.full(
        3, np.nan)
    T = np.median(mono_r.tvecs - np.einsum("ij,vj->vi", zhang.rotation_np(om), mono_l.tvecs), 0)
    a0 = np.concatenate([_shared_from(Kl, Dl, model, tie), _shared_from(Kr, Dr, model, tie), om, T])
    full_mask = np.concatenate([mask_cam, mask_cam, np.ones(6)])
    poses0 = np.concatenate([mono_l.rvecs, mono_l.tvecs], axis=1)
    X, uvl, wl = pad_views(obj, imgl)
    _, uvr, _ = pad_views(obj, imgr)
    w = np.concatenate([wl, wl], axis=1)
    smodel = StereoModel(model)
    c = target_centres(X)  # (the solver's poses are about these: see there)
    # numpy in, numpy out: structured_lm runs in float64 whatever the caller's setting.
    data = (X if c is None else X - c[:, None], uvl, uvr, np.full(len(X), float(tie)))
    solve = lambda a, p, w, sigma_tol=sigma_tol, max_iter=max_iter: lm.structured_lm(
        smodel, a, p, data, w, mask=full_mask, loss=loss, loss_scale=loss_scale, max_iter=max_iter,
        xtol=xtol, ftol=ftol, gtol=gtol, sigma_tol=sigma_tol)
    w0 = w
    sol = solve(a0, centre_poses(poses0, c), w)
    P = X.shape[1]
    rejected: list = []
    if reject_outliers is not None:
        sol, w, out = reject_loop(solve, sol, w, reject_outliers, cameras=2)
        rejected = sorted((int(i), int(j) % P, ("left", "right")[j // P])
                          for i, j in zip(*np.nonzero(out)))
    sol, parts = settle_sigma_tol(lambda a, p, s, m: solve(a, p, w, s, m), sol, full_mask,
                                  max_iter)
    n = model.n
    a = sol.shared
    e = sol.residuals
    used = w > 0
    sq = np.where(used, np.sum(e**2, -1), 0.0)
    n_used = int(used.sum())
    rms = float(np.sqrt(sq.sum() / n_used))
    per_view = np.stack([np.sqrt(sq[:, :P].sum(1) / used[:, :P].sum(1)),
                         np.sqrt(sq[:, P:].sum(1) / used[:, P:].sum(1))], axis=1)
    from .calibrate import _drho_np, robust_s2, robust_verdict

    dof = 2 * n_used - int(full_mask.sum()) - 6 * len(obj)
    if loss == "l2":
        wsq = float(np.sum(np.where(used, _drho_np(sq, loss, loss_scale) * sq, 0.0)))
        s2 = wsq / dof if dof > 0 else 0.0
    else:
        s2 = robust_s2(sq[used], loss, loss_scale, dof) if dof > 0 else 0.0
    cov, rcond, Vinv = _schur_cov(sol.U, sol.V, sol.W, full_mask, s2, parts)  # (NaN: see robust_s2)
    std = np.sqrt(np.clip(np.diag(cov), 0, None))
    converged, reason = robust_verdict(*verdict(sol, rcond, dof), s2, loss, dof)
    poses = uncentre_poses(np.asarray(sol.views), c)
    baseline, distance = float(np.linalg.norm(a[2 * n + 3:])), float(
        np.median(np.linalg.norm(poses[:, 3:], axis=1)))
    if converged and not baseline > BASELINE_MIN * distance:
        converged = False
        reason = (f"not determined: the rig's baseline is zero (|T| = {baseline:.3g} against a "
                  f"target distance of {distance:.3g}): the two cameras see the board from the same "
                  "place, so R, T, E and F are not defined (the same images given twice?)")
    std_l, std_r = std[:n].copy(), std[n:2 * n].copy()
    if tie:
        std_l[1], std_r[1] = a[1] * std_l[0], a[n + 1] * std_r[0]
    K_l = _camera_matrix_from(a[:n], tie)
    K_r = _camera_matrix_from(a[n:2 * n], tie)
    converged, reason = focal_verdict(converged, reason, K_l, "left camera's ")
    converged, reason = focal_verdict(converged, reason, K_r, "right camera's ")
    for side, m in (("left", mono_l), ("right", mono_r)):
        if not np.isfinite(m.rms):  # (then the rig's start, and the rig, are not finite either)
            converged, reason = False, f"the {side} camera's own calibration failed: {m.reason}"
            break
    om, T = a[2 * n:2 * n + 3], a[2 * n + 3:]
    R = zhang.rotation_np(om)
    E, F = essential_fundamental(R, T, K_l, K_r)
    counts = view_counts(obj)
    e_all = all_residuals(solve, sol, w, w0)  # (rejected corners' too)
    e_all = e if e_all is None else e_all
    pnames = tuple(f"left.{x}" for x in names) + tuple(f"right.{x}" for x in names) + (
        "om_x", "om_y", "om_z", "T_x", "T_y", "T_z")
    return StereoCalibrationResult(
        rms=rms, camera_matrix_left=K_l, dist_coeffs_left=a[5:n].copy(), camera_matrix_right=K_r,
        dist_coeffs_right=a[n + 5:2 * n].copy(), R=R, T=T.copy(), om=om.copy(), E=E, F=F,
        rvecs=poses[:, :3].copy(), tvecs=poses[:, 3:].copy(), per_view_errors=per_view,
        std_intrinsics_left=std_opencv_order(names, std_l, tie, model.model),
        std_intrinsics_right=std_opencv_order(names, std_r, tie, model.model),
        std_om=std[2 * n:2 * n + 3], std_T=std[2 * n + 3:],
        covariance=cov, param_names=pnames, sigma=float(np.sqrt(s2)), converged=converged,
        reason=reason, iterations=int(sol.iterations), image_size=size, distortion=distortion,
        residuals_left=[e_all[i, :c] for i, c in enumerate(counts)],
        residuals_right=[e_all[i, P:P + c] for i, c in enumerate(counts)],
        std_skew_left=float(std_l[4]), std_skew_right=float(std_r[4]), rejected=rejected,
        inliers_left=[used[i, :c] for i, c in enumerate(counts)],
        inliers_right=[used[i, P:P + c] for i, c in enumerate(counts)],
        _poses=(Vinv, sol.W, full_mask, s2, cov, c))
