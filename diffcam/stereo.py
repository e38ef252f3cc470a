"""Calibrated two-view geometry: rectification, triangulation, disparity <-> depth.

Conventions are OpenCV's. The rig maps left-camera points to the right camera,
`X_right = R @ X_left + T`. Rectification (`stereo_rectify`, Bouguet's method as in
`cv2.stereoRectify`) rotates both cameras by half the relative rotation each, then about the optical
axis so that the baseline lies along the image x (or y) axis; the rectified cameras are
`P1 = [K' | 0]`, `P2 = [K' | K' t]` with `t = (T_x', 0, 0)` and a common `K'` with `fx = fy`.
Disparity is positive with `x_right = x_left - d`, so with a left-to-right baseline `T_x' < 0` and
`z = f * B / d` with `B = -T_x'`, and `Q` maps `(x, y, d, 1)` to homogeneous 3-D points in the rectified
left frame (`cv2.reprojectImageTo3D`).

`stereo_rectify` reproduces OpenCV's numbers, including what OpenCV does not state: the principal
points come from four image corners undistorted with 5 fixed-point iterations (`cv.undistortPoints`'s
default) and rounded to float32, and the valid rectangles (for `alpha >= 0`) from a 9x9 grid over
`[0, w - 1] x [0, h - 1]` undistorted the same way. Both are kept here so that the results agree to
1e-8 relative at every `alpha`; neither changes the geometry (`R1`, `R2` are exact).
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
from .projection import _check_camera_matrix
from .rotation import rodrigues, rvec_from_matrix

__all__ = [
    "depth_from_disparity",
    "depth_sigma",
    "disparity_from_depth",
    "reproject_image_to_3d",
    "stereo_rectify",
    "triangulate_points",
]


# --------------------------------------------------------------------------------------------------
# input checks


def _camera_matrix(K, name) -> jax.Array:
    K = _checks.as_float_array(K, name)
    _check_camera_matrix(K, name)  # (finite, fx, fy > 0, [0, 0, 1]: a negative fx was used silently)
    return _checks.check_finite(K, name)


def _dist12(D, name) -> jax.Array:
    """OpenCV coefficients padded to 12 (k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4)."""
    if D is None:
        return jnp.zeros(12)
    D = _checks.as_float_array(D, name).reshape(-1)
    n = D.shape[0]
    if n not in (0, 4, 5, 8, 12, 14):
        raise ValueError(f"{name} must have 0, 4, 5, 8, 12 or 14 coefficients, got {n}")
    D = _checks.check_finite(D, name)
    if n == 14:
        if _checks.is_concrete(D) and np.any(np.asarray(D[12:]) != 0):
            raise ValueError(f"{name}: the tilted-sensor terms (tau_x, tau_y) are not supported")
        D = D[:12]
    return jnp.concatenate([D, jnp.zeros(12 - D.shape[0], D.dtype)])


def _vec3(v, name) -> jax.Array:
    v = _checks.as_float_array(v, name)
    if v.size != 3:
        raise ValueError(f"{name} must have 3 elements, got shape {tuple(v.shape)}")
    return _checks.check_finite(v.reshape(3), name)


# --------------------------------------------------------------------------------------------------
# rectification


def _cv_undistort(uv, K, D, RR, iters: int = 5):
    """`cv.undistortPoints` as OpenCV computes it: fixed-point iterations, not converged.

    This is kept only for parity in `stereo_rectify`, whose principal points and valid rectangles
    OpenCV derives with its default of 5 iterations (`TermCriteria(COUNT, 5, 0.01)`); diffcam's own
    `undistort_points` iterates to convergence.
    """
    u, v = uv[..., 0], uv[..., 1]
    x = (u - K[0, 2]) * (1.0 / K[0, 0])
    y = (v - K[1, 2]) * (1.0 / K[1, 1])
    x0, y0 = x, y
    k = D
    stopped = jnp.zeros(x.shape, bool)
    for _ in range(iters):
        r2 = x * x + y * y
        icdist = (1 + ((k[7] * r2 + k[6]) * r2 + k[5]) * r2) / (
            1 + ((k[4] * r2 + k[1]) * r2 + k[0]) * r2)
        # OpenCV gives up on a point whose radial factor turns negative (regression_14583) and
        # returns its undistorted-by-nothing coordinates.
        stopped = stopped | (icdist < 0)
        dx = 2 * k[2] * x * y + k[3] * (r2 + 2 * x * x) + k[8] * r2 + k[9] * r2 * r2
        dy = k[2] * (r2 + 2 * y * y) + 2 * k[3] * x * y + k[10] * r2 + k[11] * r2 * r2
        x = jnp.where(stopped, x0, (x0 - dx) * icdist)
        y = jnp.where(stopped, y0, (y0 - dy) * icdist)
    xx = RR[0, 0] * x + RR[0, 1] * y + RR[0, 2]
    yy = RR[1, 0] * x + RR[1, 1] * y + RR[1, 2]
    ww = 1.0 / (RR[2, 0] * x + RR[2, 1] * y + RR[2, 2])
    return jnp.stack([xx * ww, yy * ww], axis=-1)


def _f32(x):
    # OpenCV holds these intermediate points in CV_32F: round exactly where it does.
    return x.astype(jnp.float32).astype(x.dtype)


def _undistort_rectangles(K, D, R, P, size):
    """Inner and outer rectangles `(x, y, w, h)` of the undistorted-rectified image outline.

    As OpenCV 5.1's `getUndistortRectangles`: a 9x9 grid spanning `[0, w - 1] x [0, h - 1]` (in the
    working precision; OpenCV's is double), undistorted with 5 fixed-point iterations; the inner
    rectangle from the outermost grid lines, the outer one from all 81 points.
    """
    w, h = size
    n = 9
    g = np.arange(n, dtype=np.float64)
    gx, gy = g * ((w - 1) / (n - 1)), g * ((h - 1) / (n - 1))
    pts = np.stack(np.meshgrid(gx, gy, indexing="xy"), -1).reshape(-1, 2)
    p = _cv_undistort(jnp.asarray(pts, K.dtype), K, D, P[:, :3] @ R).reshape(n, n, 2)
    px, py = p[..., 0], p[..., 1]
    ix0, ix1 = jnp.max(px[:, 0]), jnp.min(px[:, -1])
    iy0, iy1 = jnp.max(py[0, :]), jnp.min(py[-1, :])
    inner = (ix0, iy0, ix1 - ix0, iy1 - iy0)
    ox0, ox1, oy0, oy1 = jnp.min(px), jnp.max(px), jnp.min(py), jnp.max(py)
    outer = (ox0, oy0, ox1 - ox0, oy1 - oy0)
    return inner, outer


def _rect_and(x, y, w, h, W, H):
    x1, y1 = jnp.maximum(x, 0), jnp.maximum(y, 0)
    x2, y2 = jnp.minimum(x + w, W), jnp.minimum(y + h, H)
    ww, hh = x2 - x1, y2 - y1
    empty = (ww <= 0) | (hh <= 0)
    z = jnp.zeros_like(x1)
    return jnp.stack([jnp.where(empty, z, x1), jnp.where(empty, z, y1), jnp.where(empty, z, ww),
                      jnp.where(empty, z, hh)])


def _rectify(K1, D1, K2, D2, om, T, alpha, size, new_size, zero_disparity, idx: int):
    dtype = K1.dtype
    nx, ny = float(size[0]), float(size[1])
    r_r = rodrigues(-0.5 * om)
    t = r_r @ T
    c = t[idx]
    uu = jnp.zeros(3, dtype).at[idx].set(jnp.where(c > 0, 1.0, -1.0))
    ww = jnp.cross(t, uu)
    nt = jnp.linalg.norm(t)
    nw = jnp.linalg.norm(ww)
    nw_safe = jnp.where(nw > 0, nw, 1.0)
    ww = jnp.where(nw > 0, ww * (jnp.arccos(jnp.clip(jnp.abs(c) / nt, -1.0, 1.0)) / nw_safe), ww)
    wR = rodrigues(ww)
    R1 = wR @ r_r.T
    R2 = wR @ r_r
    t = R2 @ T

    ratio = (new_size[1] / size[1] / 2) if idx == 0 else (new_size[0] / size[0] / 2)
    fc = (K1[idx ^ 1, idx ^ 1] + K2[idx ^ 1, idx ^ 1]) * ratio

    corners = jnp.asarray([[0.0, 0.0], [nx - 1, 0.0], [0.0, ny - 1], [nx - 1, ny - 1]], dtype)
    cc = []
    for K, D, Rk in ((K1, D1, R1), (K2, D2, R2)):
        xy = _f32(_cv_undistort(corners, K, D, jnp.eye(3, dtype=dtype)))
        X = jnp.concatenate([xy, jnp.ones_like(xy[:, :1])], axis=1) @ Rk.T
        uv = _f32(fc * X[:, :2] / X[:, 2:])
        avg = jnp.mean(uv, axis=0)
        cc.append(jnp.stack([(nx - 1) / 2 - avg[0], (ny - 1) / 2 - avg[1]]))
    cc1, cc2 = cc
    # zero_disparity is traced (one compilation for both settings): both principal points equal,
    # or only their coordinate across the baseline.
    other = idx ^ 1
    m = 0.5 * (cc1[other] + cc2[other])
    both = 0.5 * (cc1 + cc2)
    cc1 = jnp.where(zero_disparity, both, cc1.at[other].set(m))
    cc2 = jnp.where(zero_disparity, both, cc2.at[other].set(m))

    def pmat(f, ccx, ccy, tx):
        P = jnp.zeros((3, 4), dtype)
        P = P.at[0, 0].set(f).at[1, 1].set(f).at[0, 2].set(ccx).at[1, 2].set(ccy).at[2, 2].set(1.0)
        return P.at[idx, 3].set(tx)

    P1 = pmat(fc, cc1[0], cc1[1], 0.0)
    P2 = pmat(fc, cc2[0], cc2[1], t[idx] * fc)
    inner1, outer1 = _undistort_rectangles(K1, D1, R1, P1, size)
    inner2, outer2 = _undistort_rectangles(K2, D2, R2, P2, size)

    Wn, Hn = float(new_size[0]), float(new_size[1])
    cx1_0, cy1_0, cx2_0, cy2_0 = cc1[0], cc1[1], cc2[0], cc2[1]
    cx1, cy1 = Wn * cx1_0 / nx, Hn * cy1_0 / ny
    cx2, cy2 = Wn * cx2_0 / nx, Hn * cy2_0 / ny

    def ratios(rect, cx, cy, cx0, cy0):
        x, y, w, h = rect
        return jnp.stack([cx / (cx0 - x), cy / (cy0 - y), (Wn - 1 - cx) / (x + w - cx0),
                          (Hn - 1 - cy) / (y + h - cy0)])

    s0 = jnp.maximum(jnp.max(ratios(inner1, cx1, cy1, cx1_0, cy1_0)),
                     jnp.max(ratios(inner2, cx2, cy2, cx2_0, cy2_0)))
    s1 = jnp.minimum(jnp.min(ratios(outer1, cx1, cy1, cx1_0, cy1_0)),
                     jnp.min(ratios(outer2, cx2, cy2, cx2_0, cy2_0)))
    alpha = jnp.minimum(alpha, 1.0)
    s = jnp.where(alpha >= 0, s0 * (1 - alpha) + s1 * alpha, 1.0)
    f = fc * s
    P1 = pmat(f, cx1, cy1, 0.0)
    P2 = pmat(f, cx2, cy2, s * t[idx] * fc)
    q_last = ((cx1 - cx2) if idx == 0 else (cy1 - cy2)) / t[idx]
    Q = jnp.zeros((4, 4), dtype)
    Q = Q.at[0, 0].set(1.0).at[1, 1].set(1.0).at[0, 3].set(-cx1).at[1, 3].set(-cy1)
    Q = Q.at[2, 3].set(f).at[3, 2].set(-1.0 / t[idx]).at[3, 3].set(q_last)

    def roi(inner, cx0, cy0, cx, cy):
        # OpenCV 5.1: the scaled inner rectangle's origin rounded up and its size rounded down,
        # clipped to the image.
        x, y, w, h = inner
        x0, y0 = (x - cx0) * s + cx, (y - cy0) * s + cy
        return _rect_and(jnp.ceil(x0), jnp.ceil(y0), jnp.floor(w * s), jnp.floor(h * s), Wn, Hn)

    rois = (roi(inner1, cx1_0, cy1_0, cx1, cy1), roi(inner2, cx2_0, cy2_0, cx2, cy2))
    return R1, R2, P1, P2, Q, rois


@functools.partial(jax.jit, static_argnames=("size", "new_size"))
def _stereo_rectify(K1, D1, K2, D2, om, T, alpha, size, new_size, zero_disparity):
    t = rodrigues(-0.5 * om) @ T
    args = (K1, D1, K2, D2, om, T, alpha, size, new_size, zero_disparity)
    # OpenCV picks the rectified axis (horizontal or vertical rig) from the larger component of the
    # half-rotated baseline; both branches are traced so that the choice can follow the data.
    return lax.cond(jnp.abs(t[0]) > jnp.abs(t[1]), lambda: _rectify(*args, idx=0),
                    lambda: _rectify(*args, idx=1))


def stereo_rectify(
    K1,
    d1,
    K2,
    d2,
    image_size,
    R,
    T,
    *,
    alpha: float = -1.0,
    zero_disparity: bool = True,
    new_image_size=None,
    return_roi: bool = False,
):
    """Rectifying rotations and projections of a calibrated rig, like `cv2.stereoRectify`.

    **Arguments:**

    - `K1`, `d1`, `K2`, `d2`: camera matrices and OpenCV distortion coefficients (0, 4, 5, 8, 12 or
      None) of the left and right camera.
    - `image_size`: `(width, height)` of the calibration images.
    - `R`, `T`: the rig, `X_right = R @ X_left + T`; `R` is a 3x3 matrix or a rotation vector.
    - `alpha`: free scaling, as in OpenCV: -1 keeps the focal length `(f1 + f2) / 2` (the default),
      0 zooms so that only valid pixels are seen, 1 keeps every source pixel; in between interpolates.
    - `zero_disparity`: `cv2.CALIB_ZERO_DISPARITY`: both principal points equal, so that points at
      infinity have zero disparity.
    - `new_image_size`: `(width, height)` of the rectified images (None: `image_size`).
    - `return_roi`: also return the valid-pixel rectangles `(x, y, w, h)` of both rectified images.

    **Returns:** `(R1, R2, P1, P2, Q)` (and `(roi1, roi2)` as integer arrays with `return_roi`):
    rotations from each camera to its rectified frame, 3x4 rectified projections in the left rectified
    frame, and the 4x4 disparity-to-depth matrix.

    **References:** J.-Y. Bouguet, Camera Calibration Toolbox for Matlab (`rectify_stereo_pair.m`);
    OpenCV `calib3d` `stereoRectify`.
    """
    K1 = _camera_matrix(K1, "K1")
    K2 = _camera_matrix(K2, "K2")
    D1, D2 = _dist12(d1, "d1"), _dist12(d2, "d2")
    Rm = _checks.as_float_array(R, "R")
    if Rm.shape == (3, 3):
        _checks.check_rotation_matrix(Rm, "R")
        om = rvec_from_matrix(_checks.check_finite(Rm, "R"))
    elif Rm.size == 3:
        om = _vec3(Rm, "R")
    else:
        raise ValueError(f"R must be a 3x3 rotation matrix or a rotation vector, got {Rm.shape}")
    T = _vec3(T, "T")
    if _checks.is_concrete(T) and not np.any(np.asarray(T) != 0):
        raise ValueError("T must be a non-zero baseline")
    size = tuple(int(s) for s in image_size)
    new_size = size if new_image_size is None else tuple(int(s) for s in new_image_size)
    if len(size) != 2 or min(size) <= 1 or len(new_size) != 2 or min(new_size) <= 0:
        raise ValueError(f"image sizes must be (width, height) > 1, got {image_size}, "
                         f"{new_image_size}")
    # Each camera's epipole (the image of the other's centre, by its camera matrix: distortion is
    # not applied) must lie outside its image: a baseline that points into the field of view (a rig
    # looking along its baseline) has no planar rectification, and the rectifying rotations come out
    # turned by about 90 degrees (OpenCV returns them without a word).
    for K, C, which in ((K1, -rodrigues(om).T @ T, "left"), (K2, T, "right")):
        e = K @ C
        z = jnp.where(e[2] != 0, e[2], 1.0)
        u, v = e[0] / z, e[1] / z
        inside = (e[2] != 0) & (u >= 0) & (u <= size[0]) & (v >= 0) & (v <= size[1])
        got = f" (at pixel ({float(u):.0f}, {float(v):.0f}))" if _checks.is_concrete(u) else ""
        T = _checks.require(T, ~inside, (
            f"stereo_rectify: the baseline points into the {which} camera's view: its epipole{got} "
            f"lies inside the {size[0]} x {size[1]} image, and no planar rectification exists "
            "(the cameras look along the baseline); check R and T (X_right = R X_left + T)"))
    if _checks.is_concrete(alpha) and not np.isfinite(alpha):  # (NaN behaved as -1)
        raise ValueError(f"alpha must be a finite number (-1, or in [0, 1]), got {alpha}")
    dtype = jnp.result_type(K1.dtype, K2.dtype, D1.dtype, D2.dtype, om.dtype, T.dtype)
    cast = lambda a: jnp.asarray(a, dtype)
    R1, R2, P1, P2, Q, rois = _stereo_rectify(
        cast(K1), cast(D1), cast(K2), cast(D2), cast(om), cast(T), cast(alpha), size, new_size,
        jnp.asarray(bool(zero_disparity)))
    if return_roi:
        return R1, R2, P1, P2, Q, (rois[0].astype(jnp.int32), rois[1].astype(jnp.int32))
    return R1, R2, P1, P2, Q


# --------------------------------------------------------------------------------------------------
# triangulation


def _proj_matrix(P, name) -> jax.Array:
    P = _checks.as_float_array(P, name)
    _checks.check_shape(P, (3, 4), name)
    return _checks.check_finite(P, name)


def _det3(a, b, c):
    """Determinants of the 3x3 matrices with columns a, b, c (batched over leading axes)."""
    return (a[..., 0] * (b[..., 1] * c[..., 2] - b[..., 2] * c[..., 1])
            - b[..., 0] * (a[..., 1] * c[..., 2] - a[..., 2] * c[..., 1])
            + c[..., 0] * (a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]))


def _float_bits(dtype):
    """(unsigned type, mantissa bits, exponent bits) of float32 / float64."""
    return (jnp.uint64, 52, 11) if dtype == jnp.float64 else (jnp.uint32, 23, 8)


def _pow2_recip(y):
    """`2^-E` with `|y| = m 2^E`, `m` in [1, 2): an exact rescaling by bit operations."""
    ut, mant, ebits = _float_bits(y.dtype)
    bias = (1 << (ebits - 1)) - 1
    b = lax.bitcast_convert_type(jnp.abs(y), ut) & ut(((1 << ebits) - 1) << mant)
    return lax.bitcast_convert_type(ut((2 * bias) << mant) - b, y.dtype)


def _recip(y):
    """`1 / y` from cheap elementwise operations only: a bit-level estimate and Newton steps.

    XLA on the CPU never duplicates a division into several consumers, so every division whose result
    is used twice ends a fusion and writes an (N,) array to memory: the LDL^T chain below then ran as
    28 memory-bound kernels. Multiplications and additions are fused freely. With `y = m 2^E`,
    `m` in [1, 2), the estimate `(24 - 8 m) / 17 * 2^-E` (relative error < 1/17) and 4 (float64) or 3
    (float32) Newton steps `r (2 - |y| r)` give the reciprocal to an ulp. Zero gives inf.
    """
    if y.dtype not in (jnp.float32, jnp.float64):
        return 1 / y
    ut, mant, ebits = _float_bits(y.dtype)
    bias = (1 << (ebits - 1)) - 1
    a = jnp.abs(y)
    b = lax.bitcast_convert_type(a, ut)
    m = lax.bitcast_convert_type((b & ut((1 << mant) - 1)) | ut(bias << mant), y.dtype)
    r = (24.0 / 17.0 - (8.0 / 17.0) * m) * _pow2_recip(y)
    for _ in range(4 if y.dtype == jnp.float64 else 3):
        r = r * (2.0 - a * r)
    return jnp.where(y < 0, -r, r)


def _ldl4(m):
    """LDL^T of a symmetric 4x4 matrix `m[(i, j)]`, i >= j (no pivoting: M = A^T A is PSD).

    **Returns:** the strict lower part of `L`, the reciprocals of the first three pivots and the
    last pivot (the one that vanishes with the least eigenvalue: it is never divided by).
    """
    i0 = _recip(m[0, 0])
    l10, l20, l30 = m[1, 0] * i0, m[2, 0] * i0, m[3, 0] * i0
    a11, a21, a31 = m[1, 1] - l10 * m[1, 0], m[2, 1] - l20 * m[1, 0], m[3, 1] - l30 * m[1, 0]
    i1 = _recip(a11)
    l21, l31 = a21 * i1, a31 * i1
    a22 = m[2, 2] - l20 * m[2, 0] - l21 * a21
    a32 = m[3, 2] - l30 * m[2, 0] - l31 * a21
    i2 = _recip(a22)
    l32 = a32 * i2
    d3 = m[3, 3] - l30 * m[3, 0] - l31 * a31 - l32 * a32
    return (l10, l20, l30, l21, l31, l32), (i0, i1, i2), d3


def _ldl_back(L, z):
    """Solve `L^T w = z`."""
    l10, l20, l30, l21, l31, l32 = L
    w3 = z[3]
    w2 = z[2] - l32 * w3
    w1 = z[1] - l21 * w2 - l31 * w3
    w0 = z[0] - l10 * w1 - l20 * w2 - l30 * w3
    return w0, w1, w2, w3


def _inverse_step(fac, v):
    """`d3 M^-1 v` from M's LDL^T: the inverse-iteration step, scaled so that the vanishing last
    pivot multiplies instead of divides (the direction is all that matters), and by a power of two
    (exact) that keeps the iterates near 1: they would grow by `d3 / lambda_1` per step, and
    overflow float32 in three."""
    L, inv, d3 = fac
    l10, l20, l30, l21, l31, l32 = L
    y1 = v[1] - l10 * v[0]
    y2 = v[2] - l20 * v[0] - l21 * y1
    y3 = v[3] - l30 * v[0] - l31 * y1 - l32 * y2
    g = _pow2_recip(y3)
    d = d3 * g
    return _ldl_back(L, (v[0] * inv[0] * d, y1 * inv[1] * d, y2 * inv[2] * d, y3 * g))


def _dlt_rows(P1, P2, x1, y1, x2, y2):
    # The rows of cv2.triangulatePoints, unscaled: its answer is the least right-singular vector of
    # this A, which is what we must reproduce (any row or column scaling would change it with noise).
    rows = []
    for P, u, v in ((P1, x1, y1), (P2, x2, y2)):
        for c, t in ((0, u), (1, v)):
            rows.append([t * P[2, j] - P[c, j] for j in range(4)])
    return rows


def _dlt_xy(P1, P2, x1, y1, x2, y2):
    """The DLT point's X + iY (one complex output: one fused kernel, see `diffcam._fusion`).

    The least eigenvector of `M = A^T A` (that of the SVD of A), elementwise over (N,) arrays: XLA
    vectorises these far better than batched (N, 4, 4) eigensolvers. `L^T v = e_4` from M's LDL^T is
    the inhomogeneous least-squares point (`M v = d_3 e_4`: the normal equations of the first three
    unknowns with `v_4 = 1`); three inverse-iteration steps (each reduces the error by
    `lambda_1 / lambda_2`, tiny unless the point is nearly at infinity) and one Rayleigh-quotient step
    (cubic; it takes care of the points near infinity) make it the eigenvector to rounding error.
    """
    rows = _dlt_rows(P1, P2, x1, y1, x2, y2)
    m = {(i, j): sum(r[i] * r[j] for r in rows) for i in range(4) for j in range(i + 1)}
    fac = _ldl4(m)
    zero = jnp.zeros_like(x1)
    v = _ldl_back(fac[0], (zero, zero, zero, jnp.ones_like(x1)))
    for _ in range(3):
        v = _inverse_step(fac, v)
    # Rayleigh step: the factors of b M - a I, with a / b = v^T M v / v^T v (no division needed).
    Mv = [sum(m[max(i, j), min(i, j)] * v[j] for j in range(4)) for i in range(4)]
    a = sum(v[i] * Mv[i] for i in range(4))
    b = sum(vi * vi for vi in v)
    v = _inverse_step(_ldl4({k: b * e - (a if k[0] == k[1] else 0.0) for k, e in m.items()}), v)
    r = _recip(v[3])
    return lax.complex(v[0] * r, v[1] * r)


def _dlt_z(P1, P2, x1, y1, x2, y2, xy):
    """Z of the DLT point from its X and Y, in closed form.

    A second kernel that repeats `_dlt_xy` would double the cost; this one is a fifth of it. With X, Y
    fixed, Z minimises the Rayleigh quotient `f(Z) = |A v|^2 / |v|^2`, `v = (X, Y, Z, 1)`:
    `f = (m Z^2 + 2 s Z + c) / (Z^2 + e)`, whose stationary points solve `-s Z^2 + p Z + s e = 0`,
    `p = m e - c`; the minimum is the root of sign opposite to `s`, taken in the form without
    cancellation. `c` and `s` come from the partial residuals `q_k = a_k0 X + a_k1 Y + a_k3`, not
    from `M` (sums of squares: no cancellation). Z is well conditioned given X, Y whenever the rig has
    a baseline (the second camera sees Z move), so it inherits their accuracy.
    """
    X, Y = jnp.real(xy), jnp.imag(xy)
    rows = _dlt_rows(P1, P2, x1, y1, x2, y2)
    q = [r[0] * X + r[1] * Y + r[3] for r in rows]
    m = sum(r[2] * r[2] for r in rows)
    s = sum(r[2] * qk for r, qk in zip(rows, q))
    c = sum(qk * qk for qk in q)
    e = X * X + Y * Y + 1.0
    p = m * e - c
    w = jnp.abs(p) + jnp.sqrt(p * p + 4.0 * s * s * e)
    return jnp.where(p <= 0, -w / (2.0 * s), -2.0 * s * e / w)


def _dlt_fast(P1, P2, x1, x2):
    shape = x1.shape[:-1]
    u = [a.reshape(-1) for a in (x1[..., 0], x1[..., 1], x2[..., 0], x2[..., 1])]
    ok = jnp.all(jnp.isfinite(P1)) & jnp.all(jnp.isfinite(P2))  # always true: checked by the caller
    xy = fenced(ok, lambda *o: _dlt_xy(P1, P2, *o), *u)
    z = fenced(ok, lambda *o: _dlt_z(P1, P2, *o), *u, xy)
    return jnp.stack([jnp.real(xy), jnp.imag(xy), z], axis=-1).reshape(shape + (3,))


def _dlt_eigh(P1, P2, x1, x2):
    """The same solution through `eigh`: slower, but with a derivative JAX knows (used for it)."""
    A = jnp.stack([
        x1[..., :1] * P1[2] - P1[0], x1[..., 1:] * P1[2] - P1[1],
        x2[..., :1] * P2[2] - P2[0], x2[..., 1:] * P2[2] - P2[1],
    ], axis=-2)
    _, V = jnp.linalg.eigh(jnp.einsum("...ki,...kj->...ij", A, A))
    v = V[..., :, 0]
    return v[..., :3] / v[..., 3:]


@jax.custom_jvp
def _dlt(P1, P2, x1, x2):
    return _dlt_fast(P1, P2, x1, x2)


@_dlt.defjvp
def _dlt_jvp(primals, tangents):
    # Differentiating the unrolled Rayleigh iterations would build a huge graph; the eigenvector's
    # derivative (simple least eigenvalue) is the same and `eigh`'s JVP provides it.
    _, dX = jax.jvp(_dlt_eigh, primals, tangents)
    return _dlt_fast(*primals), dX


def _centre_and_rays(P, x):
    M, p4 = P[:, :3], P[:, 3]
    Minv = jnp.linalg.inv(M)
    C = -Minv @ p4
    h = jnp.concatenate([x, jnp.ones_like(x[..., :1])], axis=-1)
    return C, jnp.einsum("ij,...j->...i", Minv, h)


def _midpoint(P1, P2, x1, x2):
    C1, r1 = _centre_and_rays(P1, x1)
    C2, r2 = _centre_and_rays(P2, x2)
    w = C1 - C2
    a = jnp.sum(r1 * r1, -1)
    b = jnp.sum(r1 * r2, -1)
    c = jnp.sum(r2 * r2, -1)
    d = jnp.sum(r1 * w, -1)
    e = jnp.sum(r2 * w, -1)
    # a c - b^2 = |r1 x r2|^2 (Lagrange's identity), without its cancellation: in float32 that lost
    # 5 % of the depth at 200 baselines.
    den = jnp.sum(jnp.cross(r1, r2) ** 2, -1)
    den = jnp.where(den == 0, 1.0, den)  # parallel rays: no finite answer; flagged by `_valid`
    s = (b * e - c * d) / den
    u = (a * e - b * d) / den
    return 0.5 * ((C1 + s[..., None] * r1) + (C2 + u[..., None] * r2))


def _reproj_residual(P, X, x):
    h = jnp.einsum("ij,...j->...i", P[:, :3], X) + P[:, 3]
    return h[..., :2] / h[..., 2:] - x


def _optimal(P1, P2, x1, x2, iters: int = 8):
    """Two-view Gauss-Newton on the reprojection error from the DLT point (the 'gold standard')."""
    X = _dlt(P1, P2, x1, x2)

    def normal_eqs(P, X, x):
        h = jnp.einsum("ij,...j->...i", P[:, :3], X) + P[:, 3]
        uv = h[..., :2] / h[..., 2:]
        r = uv - x
        # d(u, v)/dX = (M_row - (u, v) M_2) / h_2
        J = (P[None, :2, :3] - uv[..., :, None] * P[2, :3]) / h[..., 2, None, None]
        return jnp.einsum("...ki,...kj->...ij", J, J), jnp.einsum("...ki,...k->...i", J, r)

    def step(X, _):
        A1, b1 = normal_eqs(P1, X, x1)
        A2, b2 = normal_eqs(P2, X, x2)
        A, b = A1 + A2, b1 + b2
        c0, c1, c2 = A[..., :, 0], A[..., :, 1], A[..., :, 2]
        det = _det3(c0, c1, c2)
        det = jnp.where(det == 0, 1.0, det)
        # Cramer's rule on the 3x3 normal equations: elementwise, so it vectorises over points.
        dx = jnp.stack([_det3(b, c1, c2), _det3(c0, b, c2), _det3(c0, c1, b)], -1) / det[..., None]
        return X - dx, None

    X, _ = lax.scan(step, X, None, length=iters)
    return X


_TRIANGULATORS = {"dlt": _dlt, "midpoint": _midpoint, "optimal": _optimal}


def _valid(P1, P2, x1, x2, X):
    """Whether each point is determined and seen: finite, the two rays not parallel (no disparity:
    a point at infinity), and in front of both cameras (`sign(det M) P[2] [X, 1] > 0`).

    Written out per component (as `diffcam.projection._project` is), so that it is one elementwise
    pass over the points: with `(N, 3)` arrays and reductions over their last axis it took 88 ms
    for 1e6 points, seven times the DLT itself."""

    def ray(P, x):  # M^-1 [u, v, 1], components
        Mi = jnp.linalg.inv(P[:, :3])
        u, v = x[..., 0], x[..., 1]
        return tuple(Mi[i, 0] * u + Mi[i, 1] * v + Mi[i, 2] for i in range(3))

    (ax, ay, az), (bx, by, bz) = ray(P1, x1), ray(P2, x2)
    cx, cy, cz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    tol = 64 * jnp.finfo(X.dtype).eps
    apart = cx * cx + cy * cy + cz * cz > tol**2 * (ax * ax + ay * ay + az * az) * (
        bx * bx + by * by + bz * bz)
    x, y, z = X[..., 0], X[..., 1], X[..., 2]

    def in_front(P):
        s = jnp.sign(_det3(P[:, 0], P[:, 1], P[:, 2]))
        return s * (P[2, 0] * x + P[2, 1] * y + P[2, 2] * z + P[2, 3]) > 0

    return jnp.isfinite(x) & jnp.isfinite(y) & jnp.isfinite(z) & apart & in_front(P1) & in_front(P2)


@functools.partial(jax.jit, static_argnames=("method",))
def _triangulate(P1, P2, x1, x2, method):
    X = _TRIANGULATORS[method](P1, P2, x1, x2)
    valid = _valid(P1, P2, x1, x2, lax.stop_gradient(X))
    return X, valid, jnp.all(valid)


_UNSEEN = ("triangulate_points: some points are not determined (parallel rays: no disparity) or lie "
           "behind a camera (a negative disparity, a wrong match); pass return_valid=True for a "
           "per-point mask instead of this error")


def triangulate_points(
    P1, P2, points1, points2, *, method: str = "dlt", return_valid: bool = False
) -> Float[Array, "*batch 3"]:
    """Triangulate matched points of two views, like `cv2.triangulatePoints` but Euclidean.

    **Arguments:**

    - `P1`, `P2`: 3x4 projection matrices (e.g. `stereo_rectify`'s, or `K [R | t]`).
    - `points1`, `points2`: `(..., 2)` matched pixels (OpenCV's `(2, N)` is not accepted: transpose
      it).
    - `method`: `"dlt"` (the homogeneous linear solution of `cv2.triangulatePoints`), `"midpoint"`
      (the midpoint of the common perpendicular of the two rays) or `"optimal"` (minimises the
      reprojection error in both images by Gauss-Newton from the DLT point; the maximum-likelihood
      point for Gaussian pixel noise).
    - `return_valid`: if False, a point that the two rays do not determine (parallel rays: zero
      disparity, the same centre) or that lies behind either camera (a negative disparity, a wrong
      match) is an error (a `ValueError` naming the points, or a run-time error under jit); if
      True, such points come back NaN, with a `(...)` validity mask.

    **Returns:** `(..., 3)` points in the frame of the projections (and the mask with
    `return_valid=True`). Batched over points, jittable and differentiable in the matrices and the
    pixels.
    """
    if method not in _TRIANGULATORS:
        raise ValueError(f"method must be one of {tuple(_TRIANGULATORS)}, got {method!r}")
    P1 = _proj_matrix(P1, "P1")
    P2 = _proj_matrix(P2, "P2")
    x1 = _checks.as_float_array(points1, "points1")
    x2 = _checks.as_float_array(points2, "points2")
    if x1.shape != x2.shape or x1.ndim == 0 or x1.shape[-1] != 2:
        raise ValueError(f"points1 and points2 must have the same shape (..., 2), got "
                         f"{tuple(x1.shape)} and {tuple(x2.shape)}")
    x1 = _checks.check_finite(x1, "points1")
    x2 = _checks.check_finite(x2, "points2")
    dtype = jnp.result_type(P1.dtype, P2.dtype, x1.dtype, x2.dtype)
    X, valid, all_valid = _triangulate(P1.astype(dtype), P2.astype(dtype), x1.astype(dtype),
                                       x2.astype(dtype), method)
    if return_valid:
        return jnp.where(valid[..., None], X, jnp.nan), valid
    if _checks.is_concrete(all_valid):
        if not bool(all_valid):  # (one scalar to the host; the indices only when there are some)
            bad = np.flatnonzero(~np.asarray(valid).reshape(-1))
            raise ValueError(f"{_UNSEEN} (points {bad.tolist()[:10]} of the flattened batch)")
        return X
    return eqx.error_if(X, ~all_valid, _UNSEEN)


# --------------------------------------------------------------------------------------------------
# disparity and depth


def _positive(x, name: str, hint: str = ""):
    """`x` as an array, checked finite and > 0 (a `ValueError` now if concrete, a run-time error
    under jit): a focal length or a baseline."""
    x = _checks.as_float_input(x, name)
    got = f", got {np.asarray(x).tolist()}{hint}" if _checks.is_concrete(x) else ""
    return _checks.require(x, jnp.isfinite(x) & (x > 0), f"{name} must be finite and > 0{got}")


_BASELINE_HINT = (" (-P2[0, 3] / P2[0, 0] for a horizontal rig, -P2[1, 3] / P2[1, 1] for a vertical "
                  "one; a negative one: the cameras are swapped)")


def depth_from_disparity(disparity, focal, baseline) -> Float[Array, "*batch"]:
    """`z = f * B / d` (rectified pinhole rig); NaN where `d <= 0` or `d` is NaN.

    `focal` in pixels (`P1[0, 0]`), `baseline` in the unit of the result (`-P2[0, 3] / P2[0, 0]`),
    both finite and > 0 (else a `ValueError`). The gradient is finite everywhere (zero where the
    depth is undefined).
    """
    focal = _positive(focal, "focal")
    baseline = _positive(baseline, "baseline", _BASELINE_HINT)
    d = jnp.asarray(disparity)
    ok = d > 0
    d_safe = jnp.where(ok, d, 1.0)
    return jnp.where(ok, focal * baseline / d_safe, jnp.nan)


def disparity_from_depth(depth, focal, baseline) -> Float[Array, "*batch"]:
    """`d = f * B / z`, the inverse of `depth_from_disparity`; NaN where `z <= 0`."""
    return depth_from_disparity(depth, focal, baseline)


def depth_sigma(disparity, focal, baseline, disparity_sigma, *, cov_focal_baseline=None):
    """Standard deviation of `z = f B / d` by first-order propagation.

    `sigma_z^2 = (z / d)^2 sigma_d^2 + J C J^T` with `J = (B / d, f / d)` and `C` the 2x2 covariance of
    `(focal, baseline)` (`cov_focal_baseline`, e.g. from a calibration; None: exact calibration).
    The disparity term grows as `z^2 sigma_d / (f B)`: the reason stereo ranging degrades with distance.
    A focal length or baseline that is not finite and > 0, or a `C` that is not a covariance, is a
    `ValueError`.
    """
    focal = _positive(focal, "focal")
    baseline = _positive(baseline, "baseline", _BASELINE_HINT)
    d = jnp.asarray(disparity)
    ok = d > 0
    d_safe = jnp.where(ok, d, 1.0)
    z = focal * baseline / d_safe
    var = (z / d_safe) ** 2 * jnp.asarray(disparity_sigma) ** 2
    if cov_focal_baseline is not None:
        C = jnp.asarray(cov_focal_baseline)
        if C.shape != (2, 2):
            raise ValueError(f"cov_focal_baseline must be 2x2 (focal, baseline), got {C.shape}")
        if _checks.is_concrete(C):
            _checks.check_covariance2(C, "cov_focal_baseline")
        j0, j1 = baseline / d_safe, focal / d_safe
        var = var + j0 * j0 * C[0, 0] + 2 * j0 * j1 * C[0, 1] + j1 * j1 * C[1, 1]
    return jnp.where(ok, jnp.sqrt(var), jnp.nan)


def reproject_image_to_3d(disparity, Q, *, handle_missing_values: bool = False):
    """3-D points of a disparity map through `Q`, like `cv2.reprojectImageTo3D`.

    `[X, Y, Z, W] = Q @ [x, y, d, 1]`, the point is `(X, Y, Z) / W`. Pixels whose disparity is NaN or
    makes `W = 0` come back NaN; with `handle_missing_values=True` OpenCV's convention is used for
    pixels at the minimum disparity or NaN (the "missing" ones): their Z is 10000.

    **Returns:** `(H, W, 3)` points in the rectified left frame.
    """
    d = _checks.as_float_array(disparity, "disparity")
    if d.ndim != 2:
        raise ValueError(f"disparity must be a 2-D (H, W) map, got shape {tuple(d.shape)}")
    Q = _checks.as_float_array(Q, "Q")
    _checks.check_shape(Q, (4, 4), "Q")
    Q = _checks.check_finite(Q, "Q")
    dtype = jnp.result_type(d.dtype, Q.dtype)
    return _reproject(d.astype(dtype), Q.astype(dtype), handle_missing_values)


@functools.partial(jax.jit, static_argnames=("handle_missing_values",))
def _reproject(d, Q, handle_missing_values):
    H, W = d.shape
    y, x = jnp.meshgrid(jnp.arange(H, dtype=d.dtype), jnp.arange(W, dtype=d.dtype), indexing="ij")
    missing = jnp.isnan(d)
    if handle_missing_values:
        missing = missing | (d == jnp.nanmin(d))
    dd = jnp.where(jnp.isnan(d), 0.0, d)
    h = jnp.einsum("ij,hwj->hwi", Q, jnp.stack([x, y, dd, jnp.ones_like(x)], axis=-1))
    ok = h[..., 3] != 0
    Xs = h[..., :3] / jnp.where(ok, h[..., 3], 1.0)[..., None]
    Xs = jnp.where(ok[..., None], Xs, jnp.nan)
    if handle_missing_values:
        return jnp.where(missing[..., None], Xs.at[..., 2].set(10000.0), Xs)
    return jnp.where(missing[..., None], jnp.nan, Xs)
