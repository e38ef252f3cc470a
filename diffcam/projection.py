"""The OpenCV-named front door: `project_points`, `undistort_points`, `init_undistort_rectify_map`.

These take numpy or JAX arrays in OpenCV's layouts (`(N, 3)` or `(N, 1, 3)` points, `(3,)` or `(3, 1)`
vectors, `(k,)` or `(1, k)` coefficients) and return JAX arrays. Shapes are checked when called, camera
parameters are checked for finiteness and sense, and per-point failures (a point behind the camera, a
pixel where the lens model cannot be inverted) raise unless the caller asks for the per-point mask.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _checks
from ._custom_types import Array, Float
from .camera import Camera
from .distortion import MODELS, make_distortion
from .pinhole import Intrinsics
from .rotation import rodrigues

__all__ = ["camera_from_opencv", "init_undistort_rectify_map", "project_points", "undistort_points"]


def _camera_matrix(K, name="camera_matrix") -> jax.Array:
    K = _checks.as_float_array(K, name)
    _checks.check_shape(K, (3, 3), name)
    K = _checks.check_finite(K, name)
    if _checks.is_concrete(K):
        Kn = np.asarray(K)
        if not (Kn[0, 0] > 0 and Kn[1, 1] > 0):
            raise ValueError(f"{name} must have positive focal lengths, got fx={Kn[0, 0]}, "
                             f"fy={Kn[1, 1]}")
        if not np.allclose(Kn[2], [0.0, 0.0, 1.0]):
            raise ValueError(f"{name} must have last row [0, 0, 1], got {Kn[2]}")
        if Kn[1, 0] != 0:
            raise ValueError(f"{name} must be upper triangular, got K[1, 0] = {Kn[1, 0]}")
    return K


def _dist_coeffs(D, model: str) -> jax.Array:
    if model not in MODELS:
        raise ValueError(f"model must be one of {MODELS}, got {model!r}")
    if D is None:
        D = np.zeros(4 if model == "fisheye" else 0)
    D = _checks.as_float_array(D, "dist_coeffs")
    if D.ndim == 2 and 1 in D.shape:
        D = D.reshape(-1)
    if D.ndim != 1:
        raise ValueError(f"dist_coeffs must be a vector (k,), (k, 1) or (1, k), got {tuple(D.shape)}")
    return _checks.check_finite(D, "dist_coeffs")


def _vec3(v, name) -> jax.Array:
    v = _checks.as_float_array(v, name)
    if v.size != 3:
        raise ValueError(f"{name} must have 3 elements ((3,), (3, 1) or (1, 3)), got shape "
                         f"{tuple(v.shape)}")
    return _checks.check_finite(v.reshape(3), name)


def camera_from_opencv(camera_matrix, dist_coeffs=None, *, model: str = "opencv") -> Camera:
    """A `Camera` pytree from an OpenCV camera matrix and distortion coefficients.

    `model="opencv"` takes 0, 4, 5, 8, 12 or 14 coefficients (0 or None: no distortion);
    `model="fisheye"` takes the 4 Kannala-Brandt coefficients of `cv2.fisheye`.
    """
    K = _camera_matrix(camera_matrix)
    D = _dist_coeffs(dist_coeffs, model)
    dtype = jnp.result_type(K.dtype, D.dtype)
    return Camera(Intrinsics.from_matrix(K.astype(dtype)), make_distortion(D.astype(dtype), model))


@functools.partial(jax.jit, static_argnames=("throw",))
def _project(camera, R, tvec, points, throw: bool):
    Xc = jnp.einsum("ij,...j->...i", R, points) + tvec
    uv, valid = camera.project(Xc)
    if throw:
        uv = eqx.error_if(
            uv, ~valid, "project_points: some points are behind the camera (Z <= 0) or not finite; "
            "pass return_valid=True to get a per-point validity mask instead of this error")
    return uv, valid


def project_points(
    object_points,
    rvec,
    tvec,
    camera_matrix,
    dist_coeffs=None,
    *,
    model: str = "opencv",
    return_valid: bool = False,
):
    """Project 3-D points to pixels, like `cv2.projectPoints` / `cv2.fisheye.projectPoints`.

    **Arguments:**

    - `object_points`: `(..., 3)` points in the world (object) frame; OpenCV's `(N, 1, 3)` works too.
    - `rvec`, `tvec`: the pose world -> camera (`X_cam = R(rvec) X + tvec`); `rvec` may also be a 3x3
      rotation matrix.
    - `camera_matrix`: 3x3 `K`; `K[0, 1]` is the skew (OpenCV ignores it, diffcam does not).
    - `dist_coeffs`: OpenCV's 4, 5, 8, 12 or 14 coefficients (or None), or fisheye's 4.
    - `model`: `"opencv"` or `"fisheye"`.
    - `return_valid`: if False, a point behind the camera (`Z <= 0`) or with non-finite coordinates
      raises an error; if True, the function returns `(pixels, valid)` and invalid pixels are NaN.

    **Returns:** `(..., 2)` pixels (and the `(...)` validity mask with `return_valid=True`).
    """
    pts = _checks.points_last_axis(_checks.as_float_array(object_points, "object_points"), 3,
                                   "object_points")
    camera = camera_from_opencv(camera_matrix, dist_coeffs, model=model)
    rv = _checks.as_float_array(rvec, "rvec")
    if rv.shape == (3, 3):
        R = _checks.check_finite(rv, "rvec")
    else:
        R = rodrigues(_vec3(rv, "rvec"))
    t = _vec3(tvec, "tvec")
    dtype = jnp.result_type(pts.dtype, R.dtype, t.dtype, camera.intrinsics.fx.dtype)
    camera = jax.tree.map(lambda a: a.astype(dtype), camera)
    uv, valid = _project(camera, R.astype(dtype), t.astype(dtype), pts.astype(dtype),
                         throw=not return_valid)
    return (uv, valid) if return_valid else uv


@functools.partial(jax.jit, static_argnames=("throw", "tol", "max_iter"))
def _undistort(camera, uv, R, P, throw, tol, max_iter):
    xy, ok = camera.undistort(uv, tol=tol, max_iter=max_iter)
    if R is not None or P is not None:
        h = jnp.concatenate([xy, jnp.ones_like(xy[..., :1])], axis=-1)
        M = jnp.eye(3, dtype=xy.dtype)
        if R is not None:
            M = R
        if P is not None:
            M = P[:3, :3] @ M
        h = jnp.einsum("ij,...j->...i", M, h)
        xy = h[..., :2] / h[..., 2:]
    if throw:
        xy = eqx.error_if(
            xy, ~ok, "undistort_points: the lens model could not be inverted at some pixels (no "
            "converged solution inside the model's invertible region); pass return_converged=True "
            "to get a per-point flag instead of this error")
    return xy, ok


def undistort_points(
    image_points,
    camera_matrix,
    dist_coeffs=None,
    *,
    model: str = "opencv",
    R=None,
    P=None,
    return_converged: bool = False,
    tol: float | None = None,
    max_iter: int = 50,
):
    """Undistort pixels to normalised coordinates, like `cv2.undistortPoints`, but converged.

    With `R` and `P` left at None the result is the undistorted normalised point `(X/Z, Y/Z)` whose
    projection is the input pixel; `R` (3x3) rotates the ray and `P` (3x3 or 3x4) re-projects it, as in
    OpenCV. The inversion runs a damped Newton iteration per point until the re-projection error is below
    `tol` pixels (default 1e-9 px in float64, 1e-3 px in float32).

    **Returns:** `(..., 2)` points; with `return_converged=True`, `(points, converged)` where points that
    did not converge (or lie past a fold of the lens model) are NaN. Without it such points raise.
    """
    uv = _checks.points_last_axis(_checks.as_float_array(image_points, "image_points"), 2,
                                  "image_points")
    camera = camera_from_opencv(camera_matrix, dist_coeffs, model=model)
    if R is not None:
        R = _checks.as_float_array(R, "R")
        _checks.check_shape(R, (3, 3), "R")
        R = _checks.check_finite(R, "R")
    if P is not None:
        P = _checks.as_float_array(P, "P")
        if P.shape not in ((3, 3), (3, 4)):
            raise ValueError(f"P must have shape (3, 3) or (3, 4), got {tuple(P.shape)}")
        P = _checks.check_finite(P, "P")
    dtype = jnp.result_type(uv.dtype, camera.intrinsics.fx.dtype)
    camera = jax.tree.map(lambda a: a.astype(dtype), camera)
    cast = lambda a: None if a is None else a.astype(dtype)
    xy, ok = _undistort(camera, uv.astype(dtype), cast(R), cast(P), not return_converged, tol,
                        max_iter)
    return (xy, ok) if return_converged else xy


@functools.partial(jax.jit, static_argnames=("size",))
def _rectify_map(camera, R, newK, size):
    w, h = size
    iR = jnp.linalg.inv(newK @ R)
    v, u = jnp.meshgrid(jnp.arange(h, dtype=R.dtype), jnp.arange(w, dtype=R.dtype), indexing="ij")
    X = iR[0, 0] * u + iR[0, 1] * v + iR[0, 2]
    Y = iR[1, 0] * u + iR[1, 1] * v + iR[1, 2]
    W = iR[2, 0] * u + iR[2, 1] * v + iR[2, 2]
    ahead = W > 0
    Ws = jnp.where(ahead, W, 1.0)
    uv = camera.intrinsics.to_pixels(camera.distortion.distort(jnp.stack([X / Ws, Y / Ws], -1)))
    # Rays that leave through the back of the camera map nowhere: -1 is outside every image, so
    # cv2.remap fills them with the border value.
    uv = jnp.where(ahead[..., None], uv, -1.0)
    return uv[..., 0].astype(jnp.float32), uv[..., 1].astype(jnp.float32)


def init_undistort_rectify_map(
    camera_matrix,
    dist_coeffs,
    R,
    new_camera_matrix,
    image_size,
    *,
    model: str = "opencv",
) -> tuple[Float[Array, "H W"], Float[Array, "H W"]]:
    """Undistortion and rectification maps for `cv2.remap`, like `cv2.initUndistortRectifyMap`.

    For each pixel `(u, v)` of the output image, `map_x[v, u], map_y[v, u]` is where to sample the
    distorted input image. `R` (None: identity) rotates the rectified frame to the camera; the rectified
    pixels use `new_camera_matrix` (None: `camera_matrix`; note OpenCV instead centres the principal
    point when it is empty). `image_size` is `(width, height)` of the output, as in OpenCV.

    **Returns:** `(map_x, map_y)`, float32 arrays of shape `(height, width)` (OpenCV's `CV_32FC1`).
    """
    camera = camera_from_opencv(camera_matrix, dist_coeffs, model=model)
    dtype = camera.intrinsics.fx.dtype
    R = jnp.eye(3, dtype=dtype) if R is None else _checks.as_float_array(R, "R")
    _checks.check_shape(R, (3, 3), "R")
    R = _checks.check_finite(R, "R")
    newK = camera.intrinsics.matrix() if new_camera_matrix is None else _camera_matrix(
        new_camera_matrix, "new_camera_matrix")
    size = tuple(int(s) for s in image_size)
    if len(size) != 2 or min(size) <= 0:
        raise ValueError(f"image_size must be (width, height) with positive sizes, got {image_size}")
    return _rectify_map(camera, R.astype(dtype), newK.astype(dtype), size)
