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
"""

from __future__ import annotations

import numpy as np


class DegenerateViewsError(ValueError):
    """The views do not determine the camera (too few, or all boards parallel to the image plane)."""


def _normalizer_np(p):
    """Hartley's normalisation of `(V, N, 2)` points: per view the centroid `c (V, 2)` and the scale
    `s (V,)` that brings the mean distance to the centroid to sqrt(2)."""
    c = p.mean(-2)
    d = np.sqrt(np.sum((p - c[:, None]) ** 2, axis=-1)).mean(-1)
    return c, np.sqrt(2.0) / np.where(d > 0, d, 1.0)


def _similarity(c, s, inverse=False):
    """`(V, 3, 3)` matrices `x -> s (x - c)` (or their inverses `x -> x / s + c`)."""
    T = np.zeros((len(s), 3, 3))
    T[:, 0, 0] = T[:, 1, 1] = 1.0 / s if inverse else s
    T[:, :2, 2] = c if inverse else -s[:, None] * c
    T[:, 2, 2] = 1.0
    return T


def dlt_homographies(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Batched normalised DLT, `(V, N, 2) x 2 -> (V, 3, 3)`: `diffcam.homography.find_homography`.

    The same estimate (Hartley normalisation, the null vector of `A^T A`, `H[2, 2] = 1`) in numpy.
    The initialisation runs once per calibration, outside any gradient, and jit-compiling the JAX
    version costs over a second of the first calibration's time; the tests check both agree. The
    null vector comes from the solution with `h9 = 1` refined by two steps of inverse iteration on
    `A^T A` (each divides the error by the ratio of its two smallest eigenvalues): equal to the
    eigenvector to rounding, and twice as fast as numpy's batched `eigh` on 9 x 9 matrices.
    """
    cs, ss = _normalizer_np(src)
    cd, sd = _normalizer_np(dst)
    a = (src - cs[:, None]) * ss[:, None, None]
    b = (dst - cd[:, None]) * sd[:, None, None]
    V, N = src.shape[:2]
    x, y, u, v = a[..., 0], a[..., 1], b[..., 0], b[..., 1]
    A = np.zeros((V, 2 * N, 9))
    A[:, :N, 0], A[:, :N, 1], A[:, :N, 2] = -x, -y, -1.0
    A[:, N:, 3], A[:, N:, 4], A[:, N:, 5] = -x, -y, -1.0
    A[:, :N, 6], A[:, :N, 7], A[:, :N, 8] = u * x, u * y, u
    A[:, N:, 6], A[:, N:, 7], A[:, N:, 8] = v * x, v * y, v
    M = np.swapaxes(A, -1, -2) @ A
    try:
        h = np.ones((V, 9, 1))
        h[:, :8] = np.linalg.solve(M[:, :8, :8], -M[:, :8, 8:])
        for _ in range(2):
            h = np.linalg.solve(M, h)
            h /= np.linalg.norm(h, axis=1, keepdims=True)
    except np.linalg.LinAlgError:  # exactly singular (rare once `homographies` has checked the views)
        h = np.linalg.eigh(M)[1][..., :, :1]
    H = _similarity(cd, sd, inverse=True) @ h.reshape(V, 3, 3) @ _similarity(cs, ss)
    return H / H[:, 2:, 2:]


def plane_frames(object_points: list[np.ndarray]) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per view, the 2-D coordinates of the (planar) target points and the plane-to-object pose.

    Returns `(xy, T)` with `X_object = T[:3, :3] @ [x, y, 0] + T[:3, 3]`. Targets with `Z = 0` (the usual
    chessboard) get the identity, so their poses are the board's own.
    """
    if len({np.shape(X) for X in object_points}) == 1:
        Xs = np.asarray(object_points, float)
        if Xs.ndim == 3 and Xs.shape[-1] == 3 and np.all(Xs[..., 2] == 0):
            return list(Xs[..., :2]), [np.eye(4) for _ in range(len(Xs))]
    xy, T = [], []
    for i, X in enumerate(object_points):
        X = np.asarray(X, float)
        if np.all(X[:, 2] == 0):
            xy.append(X[:, :2])
            T.append(np.eye(4))
            continue
        c = X.mean(0)
        _, s, Vt = np.linalg.svd(X - c)
        if s[2] > 1e-9 * max(s[0], 1e-300):
            raise ValueError(
                f"view {i}: the object points are not planar (out-of-plane spread {s[2]:.3g} vs "
                f"{s[0]:.3g}); a closed-form initialisation needs a planar target, pass an initial "
                "camera_matrix for a 3-D target")
        R = Vt.copy()
        if np.linalg.det(R) < 0:
            R[2] *= -1
        xy.append((X - c) @ R[:2].T)
        Ti = np.eye(4)
        Ti[:3, :3] = R.T
        Ti[:3, 3] = c
        T.append(Ti)
    return xy, T


def _collinearity(points: list[np.ndarray]) -> np.ndarray:
    """Per view, the ratio of the smaller to the larger principal variance of its 2-D points (0 for
    collinear points)."""
    if len({len(p) for p in points}) == 1:  # the usual case: one board, batched
        groups = [np.stack(points)]
    else:
        groups = [p[None] for p in points]
    out = []
    for q in groups:
        q = q - q.mean(1, keepdims=True)
        a, b, c = (np.sum(q[..., i] * q[..., j], axis=1) for i, j in ((0, 0), (0, 1), (1, 1)))
        half_tr, det = (a + c) / 2, a * c - b * b
        root = np.sqrt(np.maximum(half_tr**2 - det, 0.0))
        out.append(np.where(half_tr > 0, (half_tr - root) / np.where(half_tr > 0, half_tr + root,
                                                                      1.0), 0.0))
    return np.concatenate(out)


def homographies(plane_xy: list[np.ndarray], image_points: list[np.ndarray]) -> np.ndarray:
    """`(V, 3, 3)` homographies plane -> image; views with equal point counts are batched together."""
    for name, pts in (("target", plane_xy), ("image", image_points)):
        spread = _collinearity(pts)
        bad = np.flatnonzero(spread < 1e-10)
        if bad.size:
            raise DegenerateViewsError(
                f"view(s) {bad.tolist()}: the {name} points are (nearly) collinear, which determines "
                "no homography; remove the view or detect the whole board")
    H = np.zeros((len(plane_xy), 3, 3))
    groups: dict[int, list[int]] = {}
    for i, p in enumerate(plane_xy):
        groups.setdefault(len(p), []).append(i)
    for _, idx in groups.items():
        src = np.stack([plane_xy[i] for i in idx])
        dst = np.stack([image_points[i] for i in idx])
        H[idx] = dlt_homographies(src, dst)
    return H


def _v(H, i, j):
    h = H  # columns h_i = H[:, i]
    return np.stack([
        h[:, 0, i] * h[:, 0, j],
        h[:, 0, i] * h[:, 1, j] + h[:, 1, i] * h[:, 0, j],
        h[:, 1, i] * h[:, 1, j],
        h[:, 2, i] * h[:, 0, j] + h[:, 0, i] * h[:, 2, j],
        h[:, 2, i] * h[:, 1, j] + h[:, 1, i] * h[:, 2, j],
        h[:, 2, i] * h[:, 2, j],
    ], axis=-1)


def board_tilt_ratio(H: np.ndarray, plane_xy: list[np.ndarray]) -> np.ndarray:
    """Per view, the relative depth variation across the board: the spread of `h31 x + h32 y + h33`
    over the board's points divided by its mean.

    It is 0 for a board parallel to the image plane (whatever K is) and about `tan(tilt) * size / Z`
    otherwise. When it is ~0 for every view, the focal length is not determined.
    """
    if len({len(p) for p in plane_xy}) == 1:  # the usual case: one board, batched
        p = np.stack(plane_xy)
        w = H[:, 2, 0, None] * p[..., 0] + H[:, 2, 1, None] * p[..., 1] + H[:, 2, 2, None]
        return (w.max(1) - w.min(1)) / np.abs(w.mean(1))
    out = np.zeros(len(plane_xy))
    for i, p in enumerate(plane_xy):
        w = H[i, 2, 0] * p[:, 0] + H[i, 2, 1] * p[:, 1] + H[i, 2, 2]
        out[i] = (w.max() - w.min()) / abs(w.mean())
    return out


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
    w, h = image_size
    s = 1.0 / max(w, h)
    N = np.array([[s, 0, -s * (w - 1) / 2], [0, s, -s * (h - 1) / 2], [0, 0, 1.0]])
    Hn = N @ H
    Hn = Hn / np.linalg.norm(Hn.reshape(len(H), -1), axis=1)[:, None, None]
    A = np.concatenate([_v(Hn, 0, 1), _v(Hn, 0, 0) - _v(Hn, 1, 1)], axis=0)
    # b = [B11, B12, B22, B13, B23, B33] = P z
    cols = []
    e = np.eye(6)
    if principal_point is not None:
        u0, v0 = (N @ np.array([principal_point[0], principal_point[1], 1.0]))[:2]
        if skew:
            raise ValueError("a fixed principal point with free skew is not supported by the "
                             "closed-form initialisation")
        if aspect_ratio is not None:
            r2 = aspect_ratio**2
            cols = [e[0] + e[2] / r2 - u0 * e[3] - v0 / r2 * e[4], e[5]]
        else:
            cols = [e[0] - u0 * e[3], e[2] - v0 * e[4], e[5]]
    else:
        if aspect_ratio is not None:
            if skew:
                raise ValueError("a fixed aspect ratio with free skew is not supported by the "
                                 "closed-form initialisation")
            cols = [e[0] + e[2] / aspect_ratio**2, e[3], e[4], e[5]]
        elif skew:
            cols = list(e)
        else:
            cols = [e[0], e[2], e[3], e[4], e[5]]
    P = np.stack(cols, axis=1)
    M = A @ P
    k = P.shape[1]
    if M.shape[0] < k - 1:
        raise DegenerateViewsError(
            f"{len(H)} view(s) give {M.shape[0]} constraints for {k - 1} unknowns of the camera "
            "matrix: use more views (at least 3 with free skew, 2 otherwise) or fix more parameters")
    _, sv, Vt = np.linalg.svd(M, full_matrices=False)
    z = Vt[-1]
    if len(sv) >= k and sv[k - 2] < 1e-9 * sv[0]:
        raise DegenerateViewsError(
            "the views do not determine the camera matrix (the homography constraints have a "
            "multi-dimensional null space): tilt the board differently between views")
    B11, B12, B22, B13, B23, B33 = P @ z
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
    Kn = np.array([[alpha, gamma, u0], [0, beta, v0], [0, 0, 1.0]])
    K = np.linalg.inv(N) @ Kn
    return K / K[2, 2]


def rodrigues_np(R: np.ndarray) -> np.ndarray:
    """Rotation vectors of `(..., 3, 3)` rotation matrices (numpy; angle in [0, pi])."""
    R = np.asarray(R, float)
    c = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)
    th = np.arccos(c)
    w = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                  R[..., 1, 0] - R[..., 0, 1]], axis=-1)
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


def poses_from_homographies(K, H, plane_T=None) -> np.ndarray:
    """`(V, 6)` poses `[rvec, tvec]` from `H ~ K [r1 r2 t]`, rotations projected onto SO(3).

    With `plane_T` (from `plane_frames`), the poses are of the object frame rather than the plane's.
    """
    M = np.linalg.solve(K, H)
    lam = 2.0 / (np.linalg.norm(M[:, :, 0], axis=-1) + np.linalg.norm(M[:, :, 1], axis=-1))
    lam = np.where(M[:, 2, 2] < 0, -lam, lam)  # the board must lie in front of the camera
    r1, r2, t = (lam[:, None] * M[:, :, j] for j in range(3))
    R = np.stack([r1, r2, np.cross(r1, r2)], axis=-1)
    U, _, Vt = np.linalg.svd(R)
    D = np.ones((len(H), 3))
    D[:, 2] = np.linalg.det(U @ Vt)
    R = (U * D[:, None, :]) @ Vt
    if plane_T is not None:
        # X_cam = R (Rp^T (X_obj - tp)) + t
        Tp = np.asarray(plane_T)
        Rp, tp = Tp[:, :3, :3], Tp[:, :3, 3]
        R = R @ np.swapaxes(Rp, -1, -2)
        t = t - np.einsum("vij,vj->vi", R, tp)
    return np.concatenate([rodrigues_np(R), t], axis=1)


def fisheye_initial_matrix(image_size) -> np.ndarray:
    w, h = image_size
    f = max(w, h) / np.pi
    return np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])


def fisheye_undistort_guess(K: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Pixels -> pinhole pixels under the zero-coefficient fisheye model (`r = tan(theta_d)`)."""
    x = np.linalg.solve(K, np.concatenate([uv, np.ones((len(uv), 1))], 1).T).T[:, :2]
    rd = np.linalg.norm(x, axis=1)
    th = np.minimum(rd, np.pi / 2 * 0.95)
    scale = np.where(rd > 1e-12, np.tan(th) / np.maximum(rd, 1e-12), 1.0)
    xu = x * scale[:, None]
    return (K[:2, :2] @ xu.T).T + K[:2, 2]
