"""The OpenCV-named front door: `project_points`, `undistort_points`, `init_undistort_rectify_map`.

These take numpy or JAX arrays in OpenCV's layouts (`(N, 3)` or `(N, 1, 3)` points, `(3,)` or `(3, 1)`
vectors, `(k,)` or `(1, k)` coefficients) and return JAX arrays. Shapes are checked when called; camera
parameters are checked for finiteness and sense (on the host when they are concrete, by `eqx.error_if`
when traced); per-point failures (a point behind the camera, a pixel where the lens model cannot be
inverted) raise unless the caller asks for the per-point mask. Each function is one jitted computation,
so a warm call costs one dispatch.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import _checks
from ._custom_types import Array, Float
from ._fusion import fenced
from .camera import Camera
from .distortion import MODELS, OPENCV_COUNTS, make_distortion
from .pinhole import Intrinsics
from .rotation import rodrigues
from .undistort import fold_radius

__all__ = ["camera_from_opencv", "init_undistort_rectify_map", "project_points", "undistort_points"]


def _check_camera_matrix(K: jax.Array, name: str) -> None:
    _checks.check_shape(K, (3, 3), name)
    if _checks.is_concrete(K):
        Kn = np.asarray(K)
        if not np.all(np.isfinite(Kn)):
            raise ValueError(f"{name} contains non-finite values: {Kn.tolist()}")
        if not (Kn[0, 0] > 0 and Kn[1, 1] > 0):
            raise ValueError(f"{name} must have positive focal lengths, got fx={Kn[0, 0]}, "
                             f"fy={Kn[1, 1]}")
        # A small tolerance lets finite-difference checks perturb every entry; the entries outside
        # fx, fy, cx, cy and skew are not read.
        if not np.allclose(Kn[2], [0.0, 0.0, 1.0], rtol=0, atol=1e-5) or abs(Kn[1, 0]) > 1e-5:
            raise ValueError(f"{name} must be [[fx, skew, cx], [0, fy, cy], [0, 0, 1]], got "
                             f"{Kn.tolist()}")


def _prepare_dist(D, model: str) -> jax.Array:
    if model not in MODELS:
        raise ValueError(f"model must be one of {MODELS}, got {model!r}")
    if D is None:
        D = np.zeros(4 if model == "fisheye" else 0)
    D = _checks.as_float_input(D, "dist_coeffs")
    if D.ndim == 2 and 1 in D.shape:
        D = D.reshape(-1)
    if D.ndim != 1:
        raise ValueError(f"dist_coeffs must be a vector (k,), (k, 1) or (1, k), got {tuple(D.shape)}")
    n = D.shape[0]
    if model == "fisheye" and n != 4:
        raise ValueError(f"the fisheye model takes exactly 4 coefficients (k1..k4), got {n}")
    if model == "opencv" and n not in (0,) + OPENCV_COUNTS:
        raise ValueError(f"OpenCV distortion takes 4, 5, 8, 12 or 14 coefficients (or none), got {n}")
    if _checks.is_concrete(D) and not np.all(np.isfinite(np.asarray(D))):
        raise ValueError(f"dist_coeffs contains non-finite values: {np.asarray(D).tolist()}")
    return D


def _prepare_vec3(v, name) -> jax.Array:
    v = _checks.as_float_input(v, name)
    if v.size != 3:
        raise ValueError(f"{name} must have 3 elements ((3,), (3, 1) or (1, 3)), got shape "
                         f"{tuple(v.shape)}")
    if _checks.is_concrete(v) and not np.all(np.isfinite(np.asarray(v))):
        raise ValueError(f"{name} contains non-finite values: {np.asarray(v).ravel().tolist()}")
    return v.reshape(3)

def _guard(p, name: str):
    """Concrete parameters were checked on the host; traced ones are checked at run time, before the
    per-point work that uses them (so a NaN parameter is reported as such, not as NaN pixels)."""
    if p is None or _checks.is_concrete(p):
        return p
    return eqx.error_if(p, ~jnp.all(jnp.isfinite(p)), f"{name} contains non-finite values")


def _guard_K(K, name: str):
    """`_guard` for a camera matrix, with `_check_camera_matrix`'s other checks: under jit a
    negative focal length, or a last row other than [0, 0, 1], was used silently."""
    if K is None or _checks.is_concrete(K):
        return K
    bad = ~(jnp.all(jnp.isfinite(K)) & (K[0, 0] > 0) & (K[1, 1] > 0) & (jnp.abs(K[1, 0]) <= 1e-5)
            & jnp.all(jnp.abs(K[2] - jnp.array([0.0, 0.0, 1.0], K.dtype)) <= 1e-5))
    return eqx.error_if(K, bad, f"{name} must be finite, [[fx, skew, cx], [0, fy, cy], [0, 0, 1]] "
                        "with fx, fy > 0")


def _build_camera(K, D, model, dtype) -> Camera:
    K = K.astype(dtype)
    return Camera(Intrinsics.from_matrix(K), make_distortion(D.astype(dtype), model))


def camera_from_opencv(camera_matrix, dist_coeffs=None, *, model: str = "opencv") -> Camera:
    """A `Camera` pytree from an OpenCV camera matrix and distortion coefficients.

    `model="opencv"` takes 0, 4, 5, 8, 12 or 14 coefficients (0 or None: no distortion);
    `model="fisheye"` takes the 4 Kannala-Brandt coefficients of `cv2.fisheye`.
    """
    K = _checks.as_float_input(camera_matrix, "camera_matrix")
    _check_camera_matrix(K, "camera_matrix")
    K, D = jnp.asarray(K), jnp.asarray(_prepare_dist(dist_coeffs, model))
    return _build_camera(K, D, model, jnp.result_type(K.dtype, D.dtype))


# The forward model's fold search (`fold_radius`): 64 field angles, refined four times (to
# 89.9 / 64^4 = 5e-6 degrees, finer than undistortion's 1024 twice, 9e-5), at about half its cost
# (60-90 us a call on the development machine for three refinements, against 120-190; it is per
# call, not per point). Its first grid is 1.4 degrees apart: a fold band narrower than that (the
# profile turning back and up again within it) can be missed, where undistortion's (0.09 degrees)
# finds it.
_FOLD_SEARCH = dict(grid=64, levels=4)


@functools.partial(jax.jit, static_argnames=("model", "throw"))
def _project(points, rvec, tvec, K, D, model, throw):
    dtype = jnp.result_type(points.dtype, rvec.dtype, tvec.dtype, K.dtype, D.dtype)
    camera = _build_camera(K, D, model, dtype)
    rvec, t, P = rvec.astype(dtype), tvec.astype(dtype), points.astype(dtype)
    R = rvec if rvec.ndim == 2 else rodrigues(rvec)
    # Past the first fold of the lens model (a strong barrel lens: the distorted radius turns back),
    # a point would land where a point nearer the axis does: a plausible pixel, but not this point's.
    fold2 = fold_radius(camera.distortion, **_FOLD_SEARCH) ** 2
    # Parameters are finished before the per-point pass (the barrier stops XLA from re-deriving them
    # inside the loop, which cost ~2x), and the rotation is written out elementwise so that it fuses
    # with the projection into one pass over memory (an einsum is a separate dot over the batch).
    camera, R, t, fold2 = lax.optimization_barrier((camera, R, t, fold2))
    x, y, z = P[..., 0], P[..., 1], P[..., 2]
    X = R[0, 0] * x + R[0, 1] * y + R[0, 2] * z + t[0]
    Y = R[1, 0] * x + R[1, 1] * y + R[1, 2] * z + t[1]
    Z = R[2, 0] * x + R[2, 1] * y + R[2, 2] * z + t[2]
    if not throw:
        return camera.project_xyz(X, Y, Z, fold2)
    # Behind a control-flow fence, so that the error check's reduction is not fused into (and does not
    # slow down) the per-point pass.
    uv = fenced(jnp.isfinite(camera.intrinsics.fx), lambda: camera.project_xyz(X, Y, Z, fold2))
    return _raise_where_invalid(uv, _BEHIND)


@jax.jit
def _valid(uv):
    # Invalid points are NaN (see Camera.project_xyz and diffcam.undistort). This is a separate
    # executable on purpose: any reduction in the same one gets fused into the per-point pass and
    # makes it about 1.5x slower.
    return jnp.isfinite(uv[..., 0])


def _raise_where_invalid(out, message: str):
    """A run-time error (`eqx.error_if`, raised when the result is used) where `out` is NaN.

    Inside the jitted computation, not a host-side check: that would cost a device sync per call.
    """
    return eqx.error_if(out, ~jnp.isfinite(out[..., 0]), message)


_BEHIND = ("project_points: some points are behind the camera (Z <= 0), beyond the lens model's "
           "fold (the field angle past which its distorted radius turns back: "
           "diffcam.undistort.fold_radius) or not finite; pass return_valid=True to get a per-point "
           "validity mask instead of this error")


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
    - `return_valid`: if False, a point behind the camera (`Z <= 0`), beyond the lens model's fold
      (`diffcam.undistort.fold_radius`: the field angle past which the distorted radius of a strong
      barrel model turns back, so that the point would land on the pixel of one nearer the axis;
      OpenCV returns that pixel) or with non-finite coordinates raises an error; if True, the
      function returns `(pixels, valid)` and invalid pixels are NaN.

    **Returns:** `(..., 2)` pixels (and the `(...)` validity mask with `return_valid=True`), in the
    promoted dtype of the inputs (float64 only when x64 is enabled).
    """
    pts = _checks.points_last_axis(_checks.as_float_input(object_points, "object_points"), 3,
                                   "object_points")
    K = _checks.as_float_input(camera_matrix, "camera_matrix")
    _check_camera_matrix(K, "camera_matrix")
    D = _prepare_dist(dist_coeffs, model)
    rv = _checks.as_float_input(rvec, "rvec")
    if rv.shape == (3, 3):
        _checks.check_rotation_matrix(rv, "rvec")
    else:
        rv = _prepare_vec3(rv, "rvec")
    t = _prepare_vec3(tvec, "tvec")
    uv = _project(pts, _guard(rv, "rvec"), _guard(t, "tvec"), _guard_K(K, "camera_matrix"),
                  _guard(D, "dist_coeffs"), model, not return_valid)
    return (uv, _valid(uv)) if return_valid else uv


@functools.partial(jax.jit, static_argnames=("model", "tol", "max_iter", "throw"))
def _undistort(uv, K, D, R, P, model, tol, max_iter, throw):
    dtype = jnp.result_type(uv.dtype, K.dtype, D.dtype)
    camera = _build_camera(K, D, model, dtype)
    xy, _ = camera.undistort(uv.astype(dtype), tol=tol, max_iter=max_iter)
    if R is not None or P is not None:
        M = jnp.eye(3, dtype=dtype) if R is None else R.astype(dtype)
        if P is not None:
            M = P[:3, :3].astype(dtype) @ M
        h = jnp.einsum("ij,...j->...i", M, jnp.concatenate([xy, jnp.ones_like(xy[..., :1])], -1))
        # A ray behind the new camera has no pixel there (it came back as one, on the far side).
        front = h[..., 2:] > 0
        xy = jnp.where(front, h[..., :2] / jnp.where(front, h[..., 2:], 1.0), jnp.nan)
    return _raise_where_invalid(xy, _NOT_INVERTED) if throw else xy


_NOT_INVERTED = ("undistort_points: the lens model could not be inverted at some pixels (no converged "
                 "solution inside the model's invertible region), or their rays point behind the "
                 "camera of R and P; pass return_converged=True to get a per-point flag instead of "
                 "this error")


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
    OpenCV. The inversion runs Newton's method per point until the re-projection error is below `tol`
    pixels (default 1e-9 px in float64, 1e-3 px in float32); see `diffcam.undistort`.

    **Returns:** `(..., 2)` points; with `return_converged=True`, `(points, converged)` where points that
    did not converge (or lie past a fold of the lens model, or whose ray `R` turns behind the camera
    of `P`; OpenCV returns a pixel on the far side for those) are NaN. Without it such points raise.
    """
    uv = _checks.points_last_axis(_checks.as_float_input(image_points, "image_points"), 2,
                                  "image_points")
    K = _checks.as_float_input(camera_matrix, "camera_matrix")
    _check_camera_matrix(K, "camera_matrix")
    D = _prepare_dist(dist_coeffs, model)
    if R is not None:
        R = _checks.as_float_input(R, "R")
        _checks.check_shape(R, (3, 3), "R")
    if P is not None:
        P = _checks.as_float_input(P, "P")
        if P.shape not in ((3, 3), (3, 4)):
            raise ValueError(f"P must have shape (3, 3) or (3, 4), got {tuple(P.shape)}")
    for name, M in (("R", R), ("P", P)):
        if M is not None and _checks.is_concrete(M) and not np.all(np.isfinite(np.asarray(M))):
            raise ValueError(f"{name} contains non-finite values")
    xy = _undistort(uv, _guard_K(K, "camera_matrix"), _guard(D, "dist_coeffs"), _guard(R, "R"),
                    _guard(P, "P"), model, tol, max_iter, not return_converged)
    # Unconverged points are NaN (see diffcam.undistort).
    return (xy, _valid(xy)) if return_converged else xy


@functools.partial(jax.jit, static_argnames=("model", "size"))
def _rectify_map(K, D, R, newK, model, size):
    dtype = jnp.result_type(K.dtype, D.dtype, R.dtype, newK.dtype)
    camera = _build_camera(K, D, model, dtype)
    w, h = size
    iR = jnp.linalg.inv(newK.astype(dtype) @ R.astype(dtype))
    v, u = jnp.meshgrid(jnp.arange(h, dtype=dtype), jnp.arange(w, dtype=dtype), indexing="ij")
    X = iR[0, 0] * u + iR[0, 1] * v + iR[0, 2]
    Y = iR[1, 0] * u + iR[1, 1] * v + iR[1, 2]
    W = iR[2, 0] * u + iR[2, 1] * v + iR[2, 2]
    ahead = W > 0
    Ws = jnp.where(ahead, W, 1.0)
    ahead = ahead & (X * X + Y * Y < fold_radius(camera.distortion, **_FOLD_SEARCH) ** 2 * (W * W))
    xd, yd = camera.distortion.distort_xy(X / Ws, Y / Ws)
    K_ = camera.intrinsics
    mx = K_.fx * xd + K_.skew * yd + K_.cx
    my = K_.fy * yd + K_.cy
    # Rays that leave through the back of the camera, or past the lens model's fold (see `_project`),
    # map nowhere: -1 is outside every image, so cv2.remap fills them with the border value (OpenCV
    # maps the latter to the pixels of rays nearer the axis).
    mx, my = jnp.where(ahead, mx, -1.0), jnp.where(ahead, my, -1.0)
    return mx.astype(jnp.float32), my.astype(jnp.float32)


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
    point when it is empty); a 3x4 projection matrix from `stereo_rectify` is accepted, as in OpenCV,
    and its left 3x3 block used. `image_size` is `(width, height)` of the output, as in OpenCV.

    **Returns:** `(map_x, map_y)`, float32 arrays of shape `(height, width)` (OpenCV's `CV_32FC1`).
    """
    K = _checks.as_float_input(camera_matrix, "camera_matrix")
    _check_camera_matrix(K, "camera_matrix")
    D = _prepare_dist(dist_coeffs, model)
    R = np.eye(3) if R is None else _checks.as_float_input(R, "R")
    _checks.check_shape(R, (3, 3), "R")
    if _checks.is_concrete(R) and not np.all(np.isfinite(np.asarray(R))):
        raise ValueError("R contains non-finite values")
    if new_camera_matrix is None:
        newK = K
    else:
        newK = _checks.as_float_input(new_camera_matrix, "new_camera_matrix")
        if newK.shape == (3, 4):
            newK = newK[:, :3]
        _check_camera_matrix(newK, "new_camera_matrix")
    try:
        size = tuple(int(s) for s in image_size)
    except (TypeError, ValueError) as e:
        raise ValueError(f"image_size must be (width, height), got {image_size!r}") from e
    if len(size) != 2 or min(size) <= 0:
        raise ValueError(f"image_size must be (width, height) with positive sizes, got {image_size}")
    return _rectify_map(_guard_K(K, "camera_matrix"), _guard(D, "dist_coeffs"), _guard(R, "R"),
                        _guard_K(newK, "new_camera_matrix"), model, size)
