"""The frame chain camera -> end effector -> base of an eye-in-hand camera (S1 eq 7).

Names follow `T_a_b`: the pose that maps coordinates in frame b to frame a, `X_a = T_a_b @ X_b`. With the
arm pose `T_base_ee` (from `cc_forward`, `DHChain.forward`, ...) and the hand-eye transform `T_ee_cam`
(from `fitting.hand_eye`; S1 takes it as the identity: "the camera coordinate frame and the robot end
effector coordinate frame are the same"), the camera sits at `T_base_cam = T_base_ee @ T_ee_cam`.

S1 eq 7, `[u, v, 1, 1]^T = (1 / Z) Omega ^eT_b [x_b, y_b, z_b, 1]^T`, projects a base point to pixels
through `T_cam_base = (T_base_ee T_ee_cam)^-1`; that is `project_base_points`. Its inverse, used by
S1's servoing to turn a pixel and a stereo depth into a base target for `cc_inverse`, is
`pixels_to_base`. Lens distortion follows diffcam's OpenCV models.
"""

from __future__ import annotations

import jax.numpy as jnp

from . import _checks
from ._custom_types import Array, Float
from .projection import project_points, undistort_points
from .rotation import inverse, transform_points


def _pose(T, name):
    T = _checks.as_float_array(T, name)
    if T.ndim < 2 or T.shape[-2:] != (4, 4):
        raise ValueError(f"{name} must have shape (..., 4, 4), got {tuple(T.shape)}")
    return _checks.check_finite(T, name)


def _default_hand_eye(T_ee_cam, dtype):
    return jnp.eye(4, dtype=dtype) if T_ee_cam is None else _pose(T_ee_cam, "T_ee_cam")


def camera_pose_in_base(T_base_ee, T_ee_cam=None) -> Float[Array, "*batch 4 4"]:
    """`T_base_cam = T_base_ee @ T_ee_cam` (`T_ee_cam = I` if None, S1's assumption)."""
    T_base_ee = _pose(T_base_ee, "T_base_ee")
    return T_base_ee @ _default_hand_eye(T_ee_cam, T_base_ee.dtype)


def camera_to_base(points_cam, T_base_ee, T_ee_cam=None) -> Float[Array, "*batch 3"]:
    """Map camera-frame points `(..., 3)` to the base frame."""
    X = _checks.points_last_axis(_checks.as_float_array(points_cam, "points_cam"), 3, "points_cam")
    return transform_points(camera_pose_in_base(T_base_ee, T_ee_cam), X)


def base_to_camera(points_base, T_base_ee, T_ee_cam=None) -> Float[Array, "*batch 3"]:
    """Map base-frame points `(..., 3)` to the camera frame."""
    X = _checks.points_last_axis(_checks.as_float_array(points_base, "points_base"), 3,
                                 "points_base")
    return transform_points(inverse(camera_pose_in_base(T_base_ee, T_ee_cam)), X)


def project_base_points(
    points_base, camera_matrix, T_base_ee, T_ee_cam=None, dist_coeffs=None, *, model="opencv"
) -> Float[Array, "*batch 2"]:
    """Pixels of base-frame points seen by the eye-in-hand camera (S1 eq 7).

    **Arguments:**

    - `points_base`: `(N, 3)` points in the arm's base frame.
    - `camera_matrix`, `dist_coeffs`, `model`: the camera, as for `diffcam.project_points`.
    - `T_base_ee`: `(4, 4)` arm pose; `T_ee_cam`: `(4, 4)` hand-eye transform (identity if None).

    **Returns:** `(N, 2)` pixels; a point behind the camera or past the lens model's fold raises
    (see `project_points`).
    """
    T_cam_base = inverse(camera_pose_in_base(T_base_ee, T_ee_cam))
    return project_points(points_base, T_cam_base[..., :3, :3], T_cam_base[..., :3, 3],
                          camera_matrix, dist_coeffs, model=model)


def pixels_to_base(
    pixels, depth, camera_matrix, T_base_ee, T_ee_cam=None, dist_coeffs=None, *, model="opencv"
) -> Float[Array, "*batch 3"]:
    """Base-frame points of pixels with known depth (the inverse of S1 eq 7).

    **Arguments:**

    - `pixels`: `(..., 2)` pixel coordinates; `depth`: `(...)` camera-frame `Z > 0` of each (for
      instance from stereo disparity).
    - `camera_matrix`, `dist_coeffs`, `model`: the camera; distortion is inverted by
      `diffcam.undistort_points` (converged Newton).
    - `T_base_ee`, `T_ee_cam`: as in `project_base_points`.

    **Returns:** `(..., 3)` points in the base frame. Raises `ValueError` for `depth <= 0`.
    """
    uv = _checks.points_last_axis(_checks.as_float_array(pixels, "pixels"), 2, "pixels")
    Z = _checks.check_finite(_checks.as_float_array(depth, "depth"), "depth")
    # (Under jit too: there the point came back behind the camera.)
    Z = _checks.require(Z, Z > 0, "depth must be > 0 (camera-frame Z)")
    xy = undistort_points(uv, camera_matrix, dist_coeffs, model=model)
    Z = jnp.broadcast_to(Z, xy.shape[:-1])
    X_cam = jnp.concatenate([xy * Z[..., None], Z[..., None]], axis=-1)
    return camera_to_base(X_cam, T_base_ee, T_ee_cam)


__all__ = [
    "base_to_camera",
    "camera_pose_in_base",
    "camera_to_base",
    "pixels_to_base",
    "project_base_points",
]
