"""Closed-form initialisation of a camera from views of a planar target (Zhang's method).

Z. Zhang, "A flexible new technique for camera calibration", IEEE TPAMI 22(11), 2000 (MSR-TR-98-71):
each view's homography `H = s K [r1 r2 t]` gives two linear constraints on the image of the absolute
conic `B = K^-T K^-1` (`h1^T B h2 = 0`, `h1^T B h1 = h2^T B h2`); K follows from B in closed
form and each pose from `K^-1 H`. Constraints known in advance (zero skew, a known principal point,
a known aspect ratio) are imposed exactly by writing `b = P z` and solving the smaller
homogeneous system in `z`.

The image points are first normalised (image centre to the origin, size to about 1), which keeps the
homogeneous system well conditioned; K is mapped back afterwards.

For the fisheye model the standard initialisation of `cv2.fisheye.calibrate` is used instead: focal
length `max(w, h) / pi`, principal point at the centre, zero distortion, poses from the homographies of
the points undistorted by that guess.

This runs once per calibration, outside any gradient, in numpy on all views at once (views padded to
a common point count, padded points weighted 0): its cost is the number of numpy calls, not the
arithmetic (15 views, 810 points), so the work is arranged in few, batched calls: 0.6 ms at 15 views
and 2.6 ms at 200 on a fast day, against 1.1 ms at 15 views for per-view lists with A built row by
row. Weighted sums as products rather than `einsum`, one inversion for the DLT's inverse iteration
rather than three solves, no `np.cross`, `K^-1` in Python floats and the nearest rotations by
quaternion rather than SVD and Rodrigues took it from 1.54 to 1.14 ms at 15 views on a slow day
(2026-12-19; 2.24 to 1.79 ms after an idle pause). The same algebra in JAX, compiled into the
calibration program, took 1.8 ms off a 15-view calibration after an idle pause but added 1.1 s of
compilation to the first one (about 100 small kernels), which the first-call budget cannot take.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

# Below this relative depth change across every board, the boards are parallel to the image plane.
TILT_MIN = 2e-3
# Below this ratio of the two smallest singular values of the conic system to its largest, its null
# space is not one-dimensional.
CONIC_SV_MIN = 1e-9


class DegenerateViewsError(ValueError):
    """The views do not determine the camera (too few, or all boards parallel to the image plane)."""


# ----------------------------------------------------------------------------------------------
# Targets


# A target is planar when its out-of-plane spread is below this fraction of its in-plane spread (the
# singular values of the centred points): rounding (float32 coordinates, a CAD model in microns) is far
# below it, and a target this flat only perturbs the closed form's start (the refinement uses the
# points as given).
PLANAR_TOL = 1e-3
# `InitialGuess.method` of the closed form with the principal point at the image centre (OpenCV's start).
CENTRE_START = "Zhang closed form (principal point at the centre)"


def plane_frames(object_points) -> tuple:
    """Per view, the 2-D coordinates of the (planar) target points and the plane-to-object pose.

    `object_points`: a sequence of `(N_i, 3)` arrays (or one `(V, N, 3)` array). Returns `(xy, T)`
    with `X_object = T[:3, :3] @ [x, y, 0] + T[:3, 3]`, `xy` a list of `(N_i, 2)` arrays (one
    `(V, N, 2)` array when every target has `Z = 0` and the same count). Targets with `Z = 0` (the usual
    chessboard) get the identity, so their poses are the board's own; `T` is None when every
    target has `Z = 0`.
    """
    if isinstance(object_points, np.ndarray) or len({np.shape(X) for X in object_points}) == 1:
        Xs = np.asarray(object_points, float)
        if Xs.ndim == 3 and Xs.shape[-1] == 3 and not Xs[..., 2].any():
            return Xs[..., :2], None
    xy, T, flat = [], [], True
    for i, X in enumerate(object_points):
        X = np.asarray(X, float)
        if np.all(X[:, 2] == 0):
            xy.append(X[:, :2])
            T.append(np.eye(4))
            continue
        flat = False
        c = X.mean(0)
        _, s, Vt = np.linalg.svd(X - c)
        if s[2] > PLANAR_TOL * max(s[0], 1e-300):
            raise ValueError(
                f"view {i}: the object points are not planar (out-of-plane spread {s[2]:.3g} vs "
                f"{s[0]:.3g} in the plane); calibration needs a planar target (a chessboard): "
                "3-D targets are not supported")
        R = Vt.copy()
        if np.linalg.det(R) < 0:
            R[2] *= -1
        xy.append((X - c) @ R[:2].T)
        Ti = np.eye(4)
        Ti[:3, :3] = R.T
        Ti[:3, 3] = c
        T.append(Ti)
    return xy, None if flat else T


def fisheye_initial_matrix(image_size) -> np.ndarray:
    w, h = image_size
    f = max(w, h) / np.pi
    return np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])


def fisheye_undistort_guess(K: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Pixels `(..., 2)` -> pinhole pixels under the zero-coefficient fisheye model
    (`r = tan(theta_d)`)."""
    fx, s, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    y = (uv[..., 1] - cy) / fy
    x = (uv[..., 0] - cx - s * y) / fx
    rd = np.sqrt(x * x + y * y)
    th = np.minimum(rd, np.pi / 2 * 0.95)
    scale = np.where(rd > 1e-12, np.tan(th) / np.maximum(rd, 1e-12), 1.0)
    x, y = x * scale, y * scale
    return np.stack([fx * x + s * y + cx, fy * y + cy], axis=-1)


# ----------------------------------------------------------------------------------------------
# Homographies


def _normalise(pts, w):
    """Hartley's normalisation of `(2, V, P, 2)` point sets (target, image) with `(V, P)` 0/1 weights:
    the normalised points, the centroids `c (2, V, 2)`, the scales `s (2, V)` (mean distance to the
    centroid to sqrt(2)) and the scatter matrices `(2, V, 2, 2)` about the centroids."""
    # (Weighted sums as products with the weights: `einsum` costs 10x more on arrays this small.)
    wn = (w / np.sum(w, axis=-1, keepdims=True))[:, None, :]  # (V, 1, P)
    c = (wn @ pts)[:, :, 0]  # (2, V, 2)
    q = pts - c[:, :, None]
    scatter = np.swapaxes(q * w[:, :, None], -1, -2) @ q
    d = (wn @ np.hypot(q[..., 0], q[..., 1])[..., None])[..., 0, 0]  # (2, V)
    s = np.sqrt(2.0) / np.where(d > 0, d, 1.0)
    return q * s[..., None, None], c, s, scatter


def _collinearity(scatter):
    """Per point set, the ratio of the smaller to the larger principal variance (0 when collinear)."""
    a, b, c = scatter[..., 0, 0], scatter[..., 0, 1], scatter[..., 1, 1]
    half_tr, det = (a + c) / 2, a * c - b * b
    root = np.sqrt(np.maximum(half_tr**2 - det, 0.0))
    return np.where(half_tr > 0, (half_tr - root) / np.where(half_tr > 0, half_tr + root, 1.0), 0.0)


def _check_collinear(scatter):
    spreads = _collinearity(scatter)
    if (spreads >= 1e-10).all():
        return
    for name, spread in zip(("target", "image"), spreads):
        bad = np.flatnonzero(~(spread >= 1e-10))
        if bad.size:
            raise DegenerateViewsError(
                f"view(s) {bad.tolist()}: the {name} points are (nearly) collinear, which determines "
                "no homography; remove the view or detect the whole board")


def _similarity(c, s, inverse=False):
    """`(V, 3, 3)` matrices `x -> s (x - c)` (or their inverses `x -> x / s + c`)."""
    T = np.zeros((len(s), 3, 3))
    T[:, 0, 0] = T[:, 1, 1] = 1.0 / s if inverse else s
    T[:, :2, 2] = c if inverse else -s[:, None] * c
    T[:, 2, 2] = 1.0
    return T


_SYM3 = np.array([[0, 1, 2], [1, 3, 4], [2, 4, 5]])  # `pp`'s entries of the symmetric 3 x 3 `p p^T`


def _dlt(a, c, s, w):
    """Homographies `(V, 3, 3)` from `_normalise`'s output.

    `A^T A` of the DLT rows `[-p, 0, u p]`, `[0, -p, v p]` (`p = [x, y, 1]`,
    `diffcam.homography.find_homography`) is formed from four weighted moment matrices,
    `[[S, 0, -S_u], [0, S, -S_v], [-S_u, -S_v, S_uu + S_vv]]` with `S_f = sum w f p p^T`, in one
    product. Its null vector is the solution with `h9 = 1` refined by two steps of inverse iteration
    (each divides the error by the ratio of the two smallest eigenvalues): equal to the eigenvector
    to rounding, and twice as fast as numpy's batched `eigh` on 9 x 9 matrices.
    """
    V = w.shape[0]
    x, y = a[0, ..., 0], a[0, ..., 1]
    u, v = a[1, ..., 0], a[1, ..., 1]
    f = np.empty(u.shape + (4,))  # (V, P, 4), filled in place (cheaper than np.stack)
    f[..., 0], f[..., 1], f[..., 2], f[..., 3] = 1.0, u, v, u * u + v * v
    f *= w[..., None]
    # The six distinct entries of p p^T, then all four moment matrices in one (V, 4, 6) product.
    pp = np.empty(x.shape + (6,))
    pp[..., 0], pp[..., 1], pp[..., 2] = x * x, x * y, x
    pp[..., 3], pp[..., 4], pp[..., 5] = y * y, y, 1.0
    S = (np.swapaxes(f, -1, -2) @ pp)[..., _SYM3]  # (V, 4, 3, 3)
    M = np.zeros((V, 9, 9))
    M[:, :3, :3] = M[:, 3:6, 3:6] = S[:, 0]
    M[:, :3, 6:] = M[:, 6:, :3] = -S[:, 1]
    M[:, 3:6, 6:] = M[:, 6:, 3:6] = -S[:, 2]
    M[:, 6:, 6:] = S[:, 3]
    try:
        # The solution with h9 = 1 solves M h = mu e9 (its first eight equations, for some mu), so it
        # is the last column of M^-1; then two steps of inverse iteration, by products with M^-1
        # (one inversion instead of three solves: numpy's per-call cost dominates at this size).
        # (No rescaling between the steps: each multiplies h by at most 1 / eigmin(M), and h stays
        # far from overflow.)
        Mi = np.linalg.inv(M)
        h = Mi @ (Mi @ Mi[:, :, 8:])
        if not np.isfinite(h).all():  # a pivot far below rounding: as if exactly singular
            raise np.linalg.LinAlgError
    except np.linalg.LinAlgError:  # exactly singular (rare once the views are checked)
        h = np.linalg.eigh(M)[1][..., :, :1]
    H = _similarity(c[1], s[1], inverse=True) @ h.reshape(V, 3, 3) @ _similarity(c[0], s[0])
    return H / H[:, 2:, 2:]


def dlt_homographies(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Batched normalised DLT, `(V, N, 2) x 2 -> (V, 3, 3)`: `diffcam.homography.find_homography`'s
    estimate (Hartley normalisation, the null vector of `A^T A`, `H[2, 2] = 1`) in numpy, with
    optional `(V, N)` 0/1 point weights (padding). The tests check both agree."""
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    w = np.ones(src.shape[:-1]) if weights is None else np.asarray(weights, float)
    a, c, s, _ = _normalise(np.stack([src, dst]), w)
    return _dlt(a, c, s, w)


def board_tilt_ratio(H: np.ndarray, plane_xy: np.ndarray, weights: np.ndarray | None = None
                     ) -> np.ndarray:
    """Per view, the relative depth variation across the board: the spread of `h31 x + h32 y + h33`
    over the board's `(V, P, 2)` points divided by its mean.

    It is 0 for a board parallel to the image plane (whatever K is) and about `tan(tilt) * size / Z`
    otherwise. When it is ~0 for every view, the focal length is not determined.
    """
    z = (plane_xy @ H[:, 2, :2, None])[..., 0] + H[:, 2, 2:]
    if weights is None:
        return (z.max(1) - z.min(1)) / np.abs(z.mean(1))
    ok = weights > 0
    hi, lo = np.where(ok, z, -np.inf).max(1), np.where(ok, z, np.inf).min(1)
    return (hi - lo) / np.abs(np.sum(weights * z, 1) / np.sum(weights, 1))


# ----------------------------------------------------------------------------------------------
# Camera matrix and poses

_UPPER = (np.array([0, 0, 1, 0, 1, 2]), np.array([0, 1, 1, 2, 2, 2]))
_HALF_DIAGONAL = np.array([0.5, 1.0, 0.5, 1.0, 1.0, 0.5])
_EYE6 = np.eye(6)
_ZERO_SKEW = _EYE6[:, [0, 2, 3, 4, 5]]  # b = P z with B12 = 0


def _conic_rows(Hn):
    """Zhang's constraints `[v_12; v_11 - v_22]` `(2V, 6)` on `b = [B11, B12, B22, B13, B23, B33]`: the
    upper triangle of the symmetrised outer products of the homographies' first two columns."""
    h1, h2 = Hn[:, :, 0], Hn[:, :, 1]
    O = np.stack([h1[:, :, None] * h2[:, None, :],
                  h1[:, :, None] * h1[:, None, :] - h2[:, :, None] * h2[:, None, :]])
    O = O + np.swapaxes(O, -1, -2)
    return (O[..., _UPPER[1], _UPPER[0]] * _HALF_DIAGONAL).reshape(-1, 6)


def _check_constraints(n_views, skew, principal_point, aspect_ratio) -> int:
    """The number of conic components the closed form solves for, after the checks that need no
    data."""
    if principal_point is not None:
        if skew:
            raise ValueError("a fixed principal point with free skew is not supported by the "
                             "closed-form initialisation")
        k = 2 if aspect_ratio is not None else 3
    elif aspect_ratio is not None:
        if skew:
            raise ValueError("a fixed aspect ratio with free skew is not supported by the "
                             "closed-form initialisation")
        k = 4
    else:
        k = 6 if skew else 5
    if 2 * n_views < k - 1:
        raise DegenerateViewsError(
            f"{n_views} view(s) give {2 * n_views} constraints for {k - 1} unknowns of the camera "
            "matrix: use more views (at least 3 with free skew, 2 otherwise) or fix more parameters")
    return k


def intrinsics_from_homographies(
    H: np.ndarray,
    image_size: tuple[int, int],
    *,
    skew: bool = False,
    principal_point: tuple[float, float] | None = None,
    aspect_ratio: float | None = None,
) -> np.ndarray:
    """Zhang's closed-form camera matrix from `(V, 3, 3)` plane -> image homographies.

    **Arguments:**

    - `H`: homographies in pixels.
    - `image_size`: `(width, height)`, used only to normalise.
    - `skew`: estimate the skew (else it is 0).
    - `principal_point`: if given, held at this value.
    - `aspect_ratio`: if given, `fy / fx` is held at this value.

    **Returns:** the 3x3 camera matrix. Raises `DegenerateViewsError` when the views do not determine it.
    """
    H = np.asarray(H, float)
    k = _check_constraints(len(H), skew, principal_point, aspect_ratio)
    w, h = image_size
    s = 1.0 / max(w, h)
    ox, oy = (w - 1) / 2, (h - 1) / 2
    N = np.array([[s, 0, -s * ox], [0, s, -s * oy], [0, 0, 1.0]])
    Hn = N @ H
    Hn = Hn / np.sqrt(np.sum(Hn * Hn, axis=(1, 2)))[:, None, None]
    A = _conic_rows(Hn)
    # b = [B11, B12, B22, B13, B23, B33] = P z
    e = _EYE6
    if principal_point is not None:
        u0, v0 = s * (principal_point[0] - ox), s * (principal_point[1] - oy)
        if aspect_ratio is not None:
            r2 = aspect_ratio**2
            P = np.stack([e[0] + e[2] / r2 - u0 * e[3] - v0 / r2 * e[4], e[5]], axis=1)
        else:
            P = np.stack([e[0] - u0 * e[3], e[2] - v0 * e[4], e[5]], axis=1)
    elif aspect_ratio is not None:
        P = np.stack([e[0] + e[2] / aspect_ratio**2, e[3], e[4], e[5]], axis=1)
    else:
        P = e if skew else _ZERO_SKEW
    _, sv, Vt = np.linalg.svd(A @ P, full_matrices=False)
    if len(sv) >= k and sv[k - 2] < CONIC_SV_MIN * sv[0]:
        raise DegenerateViewsError(
            "the views do not determine the camera matrix (the homography constraints have a "
            "multi-dimensional null space): tilt the board differently between views")
    B11, B12, B22, B13, B23, B33 = (P @ Vt[-1]).tolist()
    if B11 < 0:
        B11, B12, B22, B13, B23, B33 = -B11, -B12, -B22, -B13, -B23, -B33
    den = B11 * B22 - B12**2
    ok = B11 > 0 and den > 0
    if ok:
        v0 = (B12 * B13 - B11 * B23) / den
        lam = B33 - (B13**2 + v0 * (B12 * B13 - B11 * B23)) / B11
        ok = lam / B11 > 0
    if not ok:
        raise DegenerateViewsError(
            "Zhang's closed form gave no valid camera matrix (the conic estimate is not positive "
            "definite): the views are nearly degenerate (boards parallel to the image plane or to "
            "each other) or the corners are wrong")
    alpha = np.sqrt(lam / B11)
    beta = np.sqrt(lam * B11 / den)
    gamma = -B12 * alpha**2 * beta / lam
    u0 = gamma * v0 / beta - B13 * alpha**2 / lam
    # K = N^-1 Kn, written out (N scales by s and shifts by the centre).
    return np.array([[alpha / s, gamma / s, u0 / s + ox], [0, beta / s, v0 / s + oy], [0, 0, 1.0]])


# The symmetric 4 x 4 matrix N of a 3 x 3 matrix B (Horn's N, scalar first, for an active rotation
# matrix as `rotation_np` gives; 3x Bar-Itzhack's K3, which is scalar last and for the transposed,
# attitude matrix), as a linear map of B's entries (`N.flat = B.flat @ _QUATERNION_MAP`): its
# eigenvector of the largest eigenvalue is the quaternion (w, x, y, z) of the rotation nearest to B in
# the Frobenius norm (I. Y. Bar-Itzhack, "New method for extracting the quaternion from a rotation
# matrix", J. Guidance 23(6), 2000; B. K. P. Horn, "Closed-form solution of absolute orientation using
# unit quaternions", JOSA A 4(4), 1987).
def _quaternion_map() -> np.ndarray:
    L = np.zeros((9, 16))
    for k, terms in enumerate([
            "+00 +11 +22", "+21 -12", "+02 -20", "+10 -01",
            "+21 -12", "+00 -11 -22", "+01 +10", "+02 +20",
            "+02 -20", "+01 +10", "-00 +11 -22", "+12 +21",
            "+10 -01", "+02 +20", "+12 +21", "-00 -11 +22"]):
        for t in terms.split():
            L[3 * int(t[1]) + int(t[2]), k] = 1.0 if t[0] == "+" else -1.0
    return L


_QUATERNION_MAP = _quaternion_map()


# The rotation matrix of a unit quaternion (w, x, y, z) as a linear map of its outer product:
# `R.flat = (q q^T).flat @ _ROTATION_MAP`.
def _rotation_map() -> np.ndarray:
    L = np.zeros((16, 9))
    for k, terms in enumerate([
            "+00 +11 -22 -33", "+12 +21 -03 -30", "+13 +31 +02 +20",
            "+12 +21 +03 +30", "+00 -11 +22 -33", "+23 +32 -01 -10",
            "+13 +31 -02 -20", "+23 +32 +01 +10", "+00 -11 -22 +33"]):
        for t in terms.split():
            L[4 * int(t[1]) + int(t[2]), k] = 1.0 if t[0] == "+" else -1.0
    return L


_ROTATION_MAP = _rotation_map()


def _nearest_quaternions(B: np.ndarray) -> np.ndarray:
    """Unit quaternions `(V, 4)` (w, x, y, z; w >= 0) of the rotations nearest to `(V, 3, 3)` `B`."""
    N = (B.reshape(len(B), 9) @ _QUATERNION_MAP).reshape(-1, 4, 4)
    q = np.linalg.eigh(N)[1][:, :, 3]  # (w, x, y, z) up to sign
    return q * np.where(q[:, :1] < 0, -1.0, 1.0)


def nearest_rotation_vectors(B: np.ndarray) -> np.ndarray:
    """Rotation vectors `(V, 3)` of the rotations nearest (Frobenius norm) to `(V, 3, 3)` matrices, the
    projection onto SO(3) that an SVD gives (`U diag(1, 1, det(U V^T)) V^T`), here by Horn's and
    Bar-Itzhack's quaternion: one batched 4 x 4 `eigh` and no conversion from a matrix (an angle in
    [0, pi])."""
    return _rotation_vectors(_nearest_quaternions(B))


def _rotation_vectors(q: np.ndarray) -> np.ndarray:
    v = q[:, 1:]
    nv = np.sqrt(np.sum(v * v, axis=1, keepdims=True))
    return v * (2.0 * np.arctan2(nv, q[:, :1]) / np.where(nv > 0, nv, 1.0))


def _inverse3(K) -> np.ndarray:
    """The inverse of a 3 x 3 matrix by its adjugate, in Python floats: one numpy call instead of
    LAPACK's (0.08 ms after an idle pause against 0.01 ms)."""
    (a, b, c), (d, e, f), (g, h, i) = np.asarray(K, float).tolist()
    A, B, C = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * A + b * B + c * C
    if not det:
        raise ValueError(f"the camera matrix is singular: {K}")
    return np.array([[A, c * h - b * i, b * f - c * e], [B, a * i - c * g, c * d - a * f],
                     [C, b * g - a * h, a * e - b * d]]) / det


def poses_from_homographies(K, H, plane_T=None, centre=None) -> np.ndarray:
    """`(V, 6)` poses `[rvec, tvec]` from `H ~ K [r1 r2 t]`, rotations projected onto SO(3).

    With `plane_T` (`(V, 4, 4)`, from `plane_frames`), the poses are of the object frame rather than
    the plane's. `centre` (`(V, 2)`, say the centroid of each view's plane points): the pose is
    found about that point and the translation set so that it projects where `H` puts it. The
    projection onto SO(3) changes the rotation, and without a centre the board's image moves by that
    change times the board's distance from the plane's origin: a board whose coordinates start
    3000 units from the origin (a room's or a robot cell's frame) put points behind the camera.
    """
    if centre is not None:  # H's third column to the centre's image: H [c, 1]
        H = H.copy()
        H[:, :, 2] += np.sum(H[:, :, :2] * centre[:, None, :], axis=-1)
    M = _inverse3(K) @ H
    n = np.sqrt(np.sum(M[:, :, :2] ** 2, axis=1))
    lam = 2.0 / (n[:, 0] + n[:, 1])
    lam = np.where(M[:, 2, 2] < 0, -lam, lam)  # the board must lie in front of the camera
    R = M * lam[:, None, None]
    t = R[:, :, 2].copy()
    R[:, :, 2] = R[:, [1, 2, 0], 0] * R[:, [2, 0, 1], 1] - R[:, [2, 0, 1], 0] * R[:, [1, 2, 0], 1]
    q = _nearest_quaternions(R)
    rvecs = _rotation_vectors(q)
    if centre is not None:  # t = t_c - R [c, 0], R the rotation kept
        Rq = ((q[:, :, None] * q[:, None, :]).reshape(-1, 16) @ _ROTATION_MAP).reshape(-1, 3, 3)
        t = t - np.sum(Rq[:, :, :2] * centre[:, None, :], axis=-1)
    if plane_T is not None:
        # X_cam = R (Rp^T (X_obj - tp)) + t
        Tp = np.asarray(plane_T)
        R = rotation_np(rvecs) @ np.swapaxes(Tp[:, :3, :3], -1, -2)
        t = t - np.einsum("vij,vj->vi", R, Tp[:, :3, 3])
        rvecs = rodrigues_np(R)
    return np.concatenate([rvecs, t], axis=1)


# ----------------------------------------------------------------------------------------------
# The whole initialisation


def _closed_form_fallback(error, H, image_size, centre, skew, fixed_pp, aspect_ratio):
    """The closed form with the principal point at the image centre (OpenCV's initialisation) where
    the full one failed on these views; else `error` again, naming the views whose removal would let
    the full closed form succeed, if any (a bad detection among good views)."""
    # (With the principal point already fixed, that is the closed form that failed; with free skew
    # a fixed principal point is not supported.)
    if not (skew or fixed_pp):
        try:
            return intrinsics_from_homographies(H, image_size, principal_point=centre,
                                                aspect_ratio=aspect_ratio)
        except DegenerateViewsError:
            pass
    suspects = []
    if len(H) >= 3:
        for i in range(len(H)):
            try:
                intrinsics_from_homographies(np.delete(H, i, axis=0), image_size, skew=skew,
                                             principal_point=centre if fixed_pp else None,
                                             aspect_ratio=aspect_ratio)
            except DegenerateViewsError:
                continue
            suspects.append(i)
    if 0 < len(suspects) <= max(1, len(H) // 4):
        raise DegenerateViewsError(
            f"{error} (without view(s) {suspects} it would succeed: check those views' corners, or "
            "remove them)") from error
    raise error


class InitialGuess(NamedTuple):
    K: np.ndarray  # (3, 3) initial camera matrix
    poses: np.ndarray  # (V, 6) initial [rvec, tvec]
    method: str  # how K was found


def initial_guess(mode: str, plane_xy, image_points, weights, image_size, *, K=None, plane_T=None,
                  skew=False, fixed_pp=False, aspect_ratio=None, fisheye=False, check_tilt=True
                  ) -> InitialGuess:
    """Initial camera matrix and poses from views padded to `(V, P, 2)` plane and image points with
    `(V, P)` 0/1 weights; raises `DegenerateViewsError` for views that cannot determine them.

    `mode`: `"zhang"` (the closed form; `skew`, `fixed_pp` (at the image centre) and `aspect_ratio`
    as in `intrinsics_from_homographies`; a principal point outside the image is replaced by the
    centre, as OpenCV initialises), `"given"` (`K`) or `"fisheye"` (the standard guess).
    `fisheye`: the points are undistorted by `fisheye_undistort_guess` before the homographies (always
    in the `"fisheye"` mode). `check_tilt`: whether boards all parallel to the image plane are an
    error.
    """
    if mode not in ("zhang", "given", "fisheye") or (mode == "given" and K is None):
        raise ValueError(f"mode must be 'zhang', 'fisheye' or 'given' (with K), got {mode!r}")
    a, c, s, scatter = _normalise(np.stack([plane_xy, image_points]), weights)
    _check_collinear(scatter)
    if mode == "fisheye":
        K, fisheye = fisheye_initial_matrix(image_size), True
    if fisheye:
        a, c, s, _ = _normalise(np.stack([plane_xy, fisheye_undistort_guess(K, image_points)]),
                                weights)
    H = _dlt(a, c, s, weights)
    if check_tilt:
        tilt = board_tilt_ratio(H, plane_xy, weights)
        if np.max(tilt) < TILT_MIN:
            raise DegenerateViewsError(
                "degenerate views: every board is (nearly) parallel to the image plane (largest "
                f"relative depth change across a board {np.max(tilt):.2g}); the focal length is "
                "then not determined. Tilt the board (by 10-45 degrees) in several views")
    method = {"given": "given camera_matrix", "zhang": "Zhang closed form",
              "fisheye": "fisheye standard guess (f = max(w, h) / pi, centred)"}[mode]
    if mode == "zhang":
        w, h = image_size
        centre = ((w - 1) / 2, (h - 1) / 2)
        # Too few views for this closed form is the caller's error, not a case for the fallback
        # (OpenCV calibrates one view from the centre start; the data do not determine the result).
        _check_constraints(len(H), skew, centre if fixed_pp else None, aspect_ratio)
        try:
            K = intrinsics_from_homographies(H, image_size, skew=skew,
                                             principal_point=centre if fixed_pp else None,
                                             aspect_ratio=aspect_ratio)
        except DegenerateViewsError as error:
            K = _closed_form_fallback(error, H, image_size, centre, skew, fixed_pp, aspect_ratio)
            method = CENTRE_START
            fixed_pp = True  # (K's principal point is the centre: set it exactly below)
        if fixed_pp:
            K[0, 2], K[1, 2] = centre  # exactly, not through the normalisation round trip
        elif not (0 <= K[0, 2] <= w and 0 <= K[1, 2] <= h):
            # Zhang's principal point is the least stable part of the closed form; a wild one
            # (few views, strong distortion) is replaced by the centre, as OpenCV initialises.
            K = intrinsics_from_homographies(H, image_size, principal_point=centre,
                                             aspect_ratio=aspect_ratio)
            method = CENTRE_START
    return InitialGuess(K, poses_from_homographies(K, H, plane_T, centre=c[0]), method)


# ----------------------------------------------------------------------------------------------
# numpy rotation helpers


def rodrigues_np(R: np.ndarray) -> np.ndarray:
    """Rotation vectors of `(..., 3, 3)` rotation matrices (numpy; angle in [0, pi])."""
    R = np.asarray(R, float)
    c = np.clip((R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1) / 2, -1.0, 1.0)
    th = np.arccos(c)
    w = R[..., [2, 0, 1], [1, 2, 0]] - R[..., [1, 2, 0], [2, 0, 1]]
    s = np.sin(th)
    out = np.where((th < 1e-8)[..., None], w / 2,
                   w * (th / (2 * np.where(s > 1e-12, s, 1.0)))[..., None])
    near_pi = np.pi - th < 1e-5
    if np.any(near_pi):
        # Near pi, sin(theta) vanishes: the axis comes from the symmetric part R + I = 2 a a^T.
        for idx in zip(*np.nonzero(np.atleast_1d(near_pi))):
            Ri = R[idx] if R.ndim > 2 else R
            M = (Ri + np.eye(3)) / 2
            ax = M[np.argmax(np.diag(M))]
            ax = ax / np.linalg.norm(ax)
            wi = w[idx] if R.ndim > 2 else w
            if ax @ wi < 0:
                ax = -ax
            if R.ndim > 2:
                out[idx] = ax * th[idx]
            else:
                out = ax * th
    return out


def rotation_np(r: np.ndarray) -> np.ndarray:
    """Rotation matrices of `(..., 3)` rotation vectors (numpy Rodrigues)."""
    r = np.asarray(r, float)
    t2 = np.sum(r * r, -1)
    small = t2 < 1e-12
    t = np.sqrt(np.where(small, 1.0, t2))
    a = np.where(small, 1.0 - t2 / 6, np.sin(t) / t)
    b = np.where(small, 0.5 - t2 / 24, (1 - np.cos(t)) / np.where(small, 1.0, t2))
    K = np.zeros(r.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -r[..., 2], r[..., 1], -r[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = r[..., 2], -r[..., 1], r[..., 0]
    return np.eye(3) + a[..., None, None] * K + b[..., None, None] * (K @ K)


