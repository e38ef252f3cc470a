"""Camera calibration from views of a planar target, mirroring `cv2.calibrateCamera`.

`calibrate_camera` initialises by Zhang's closed form (`fitting.zhang`) and refines every parameter by
the Schur-complement Levenberg-Marquardt of `fitting.lm` on the diffcam projection model
(`diffcam.Camera`), in float64. OpenCV is never called to produce the answer. The tilted-sensor
model (opencv14) is refined from two starts, Zhang's and OpenCV's (the principal point at the image
centre), and the lower cost is kept; so is a fisheye camera whose standard start cannot be
evaluated, from Zhang's pinhole closed form (`second_start`).

Parameter layout of the shared (intrinsic) block, fixed for each distortion model:
`[fx, fy, cx, cy, skew, d_1 .. d_k]` with the distortion coefficients in OpenCV's order
(`k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4, tau_x, tau_y`, cut to the model's count; fisheye:
`k1 .. k4`). `fix=` is a mask on this block: fixed parameters get a zero step and stay at their initial
value. With `fix=("aspect_ratio",)` the `fy` slot holds the fixed ratio `fy / fx` instead. Each view's
pose is `[rvec, tvec]` (object -> camera, OpenCV's convention).

Reported numbers follow OpenCV's definitions: `rms = sqrt(sum_points |e|^2 / n_points)` (the value
`cv2.calibrateCamera` returns), per-view errors `sqrt(sum_view |e|^2 / n_view)`, and the 1-sigma standard
deviations `sqrt(diag(sigma^2 (J^T J)^-1))` over the free parameters with
`sigma^2 = SSE / (2 N - n_free)` (`cv2.calibrateCameraExtended`), intrinsics in the order
`(fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4, tau_x, tau_y)`.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from diffcam._custom_types import Array, Float
from diffcam._fusion import fenced
from diffcam.camera import Camera
from diffcam.distortion import FisheyeDistortion, NoDistortion, OpenCVDistortion
from diffcam.pinhole import Intrinsics

from . import lm, zhang
from ._args import is_real

DISTORTIONS = {
    "none": ("opencv", 0),
    "opencv4": ("opencv", 4),
    "opencv5": ("opencv", 5),
    "opencv8": ("opencv", 8),
    "opencv12": ("opencv", 12),
    "opencv14": ("opencv", 14),
    "fisheye": ("fisheye", 4),
}
OPENCV_NAMES = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4", "tau_x",
                "tau_y")
FISHEYE_NAMES = ("k1", "k2", "k3", "k4")
INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "skew")
FIX_GROUPS = {
    "focal_length": ("fx", "fy"),
    "principal_point": ("cx", "cy"),
    "tangential": ("p1", "p2"),
    "radial": ("k1", "k2", "k3", "k4", "k5", "k6"),
    "rational": ("k4", "k5", "k6"),
    "prism": ("s1", "s2", "s3", "s4"),
    "tilt": ("tau_x", "tau_y"),
}
LOSSES = lm.LOSSES
COLUMN_GROUP = 8  # Jacobian columns per fenced group (`CameraModel.linearize_views`)


# ----------------------------------------------------------------------------------------------
# The projection model as a hashable callable (a static argument of the compiled solver)


@dataclasses.dataclass(frozen=True)
class CameraModel:
    """Maps the shared parameter vector to a `diffcam.Camera` and projects a view's points."""

    model: str  # "opencv" or "fisheye"
    nd: int

    @property
    def n(self) -> int:
        return 5 + self.nd

    def camera(self, a, tie=0.0) -> Camera:
        # `tie` (data, not a static flag, so that fixing the aspect ratio does not recompile): the
        # fy slot holds fy / fx.
        fy = jnp.where(tie > 0, a[0] * a[1], a[1])
        intr = Intrinsics(fx=a[0], fy=fy, cx=a[2], cy=a[3], skew=a[4])
        d = a[5:5 + self.nd]
        if self.model == "fisheye":
            dist = FisheyeDistortion(coeffs=d)
        elif self.nd == 0:
            dist = NoDistortion()
        else:
            dist = OpenCVDistortion(coeffs=jnp.pad(d, (0, 14 - self.nd)), count=self.nd)
        return Camera(intr, dist)

    def distortion(self, d):
        if self.model == "fisheye":
            return FisheyeDistortion(coeffs=d)
        if self.nd == 0:
            return NoDistortion()
        return OpenCVDistortion(coeffs=jnp.pad(d, (0, 14 - self.nd)), count=self.nd)

    def project(self, a, pose, X, tie=0.0):
        return self.camera(a, tie).project(rotate(pose[:3], X) + pose[3:])[0]

    def __call__(self, a, pose, data):
        X, uv, tie = data
        return self.project(a, pose, X, tie) - uv

    def linearize_views(self, a, poses, data):
        """Residuals `(V, P, 2)` and Jacobian columns `(V, n + 6, 2 P)` of all views by the chain
        rule, and the per-view factor `blockdiag(Jl, I) (V, 6, 6)` of the pose columns (see
        `fitting.lm._blocks`).

        Equal to `jax.jacfwd` of `__call__` (the tests check it), built from small pieces in a
        structure-of-arrays layout (one `(V, P)` array per quantity):

        - The rotation columns are taken with respect to a left perturbation `R -> exp([w]x) R`,
          for which `d Xc / d w = -[R X]x` per point; the factor `blockdiag(Jl(rvec), I)`, with the
          left Jacobian `Jl` of SO(3), maps them to rvec columns on the view's small blocks.
        - The pinhole and the perspective division are differentiated by hand; only the
          distortion (elementwise in x, y, so any diffcam model) goes through forward mode: 2
          tangents in (x, y), then `nd` in the coefficients alone. (One pass with `2 + nd`
          tangents in both carried the zero parts of each along: twice the arithmetic, 299 000
          against 142 000 flops per 15 x 54 points for opencv5 by XLA's count.)
        - The camera-frame points and the distortion with its derivatives are materialised behind
          fences (`diffcam._fusion.fenced`). Without them XLA computes the whole chain again inside
          each of the ~30 columns it assembles. The columns are assembled behind fences too, in
          groups (see below). Where `a` is not finite, everything is NaN, the constant columns
          too (where `jax.jacfwd` would give their 0 and 1); the solver stops there either way.
        """
        X, uv, tie = data
        tie = tie[0]  # one camera: the same aspect-ratio tie for every view (as calibrate_camera sets)
        R, Jl = rotation_and_left_jacobian(poses[:, :3])
        t = poses[:, 3:]
        live = jnp.all(jnp.isfinite(a))

        def frame(R, t, X):  # (6, V, P): R X, then x, y and 1 / Z
            # (a sum of products, not an einsum: see `fitting.lm._step`)
            Y = jnp.sum(R[:, :, None, :] * X[:, None, :, :], -1).transpose(1, 0, 2)
            Z = Y[2] + t[:, 2:3]
            # Behind the camera everything is NaN, the residual too (as `__call__` gives it): the
            # solver rejects such a step, and a start there is reported as non-finite.
            iz = jnp.where(Z > 0, 1.0 / jnp.where(Z > 0, Z, 1.0), jnp.nan)
            return jnp.concatenate([Y, jnp.stack([(Y[0] + t[:, 0:1]) * iz, (Y[1] + t[:, 1:2]) * iz,
                                                  iz])])

        F = fenced(live, frame, R, t, X)
        m = 2 + self.nd
        Em = jnp.eye(m, dtype=F.dtype)

        def distort(F, d):  # (2 + 2 m, V, P): xd, yd, then d/dx, d/dy, d/dd_j of each
            x, y = F[3], F[4]
            dist = lambda x, y, d: self.distortion(d).distort_xy(x, y)
            ones = jnp.ones_like(x)
            (xd, yd), (dxs, dys) = jax.vmap(
                lambda tx, ty: jax.jvp(lambda x, y: dist(x, y, d), (x, y), (tx * ones, ty * ones)),
                out_axes=(None, 0))(Em[:2, 0], Em[:2, 1])
            if self.nd == 0:
                return jnp.concatenate([jnp.stack([xd, yd]), dxs, dys])
            _, (dxk, dyk) = jax.vmap(lambda td: jax.jvp(lambda d: dist(x, y, d), (d,), (td,)),
                                     out_axes=(None, 0))(Em[2:, 2:])
            return jnp.concatenate([jnp.stack([xd, yd]), dxs, dxk, dys, dyk])

        # F is passed whole to the fences: slices of it as operands would be kernels of their own.
        D = fenced(live, distort, F, a[5:5 + self.nd])

        def columns(lo, hi, D, F, a, tie, uv):  # the residuals and columns lo .. hi - 1
            Y, x, y, iz = F[:3], F[3], F[4], F[5]
            xd, yd, dxd, dyd = D[0], D[1], D[2:2 + m], D[2 + m:]
            fx, a1, s = a[0], a[1], a[4]
            tied = tie > 0
            fy = jnp.where(tied, fx * a1, a1)
            eu = fx * xd + s * yd + a[2] - uv[..., 0]
            ev = fy * yd + a[3] - uv[..., 1]
            z, o = jnp.zeros_like(x), jnp.ones_like(x)
            Ju = [xd, z, o, z, yd] + [fx * dxd[2 + j] + s * dyd[2 + j] for j in range(self.nd)]
            Jv = [jnp.where(tied, a1, 0.0) * yd, jnp.where(tied, fx, 1.0) * yd, z, o, z] + [
                fy * dyd[2 + j] for j in range(self.nd)]
            # d(u, v) / d(x, y), then through the perspective division to g = d(u, v) / d Xc; the
            # rotation columns are R X x g, the translation columns g.
            dudx, dudy = fx * dxd[0] + s * dyd[0], fx * dxd[1] + s * dyd[1]
            dvdx, dvdy = fy * dyd[0], fy * dyd[1]
            for J, gx, gy in ((Ju, dudx, dudy), (Jv, dvdx, dvdy)):
                g = (gx * iz, gy * iz, -(gx * x + gy * y) * iz)
                J += [Y[1] * g[2] - Y[2] * g[1], Y[2] * g[0] - Y[0] * g[2], Y[0] * g[1] - Y[1] * g[0]]
                J += list(g)
            cols = jnp.stack([jnp.concatenate([ju, jv], -1) for ju, jv in zip(Ju[lo:hi], Jv[lo:hi])], 1)
            return jnp.stack([eu, ev], -1), cols

        # The columns in fenced groups of at most COLUMN_GROUP, for XLA's CPU runtime: it runs a
        # graph of kernels on one thread while at most 8 of them are ready at once, and beyond that
        # hands half of the ready ones to another thread. Assembled in one piece, the columns were
        # 12-15 kernels ready together (one per column), and the solver's loop body moved between
        # threads in every pass; in groups of 8, each group is one or two kernels and the body
        # stays on one thread. Faster by 5-7 % at 15 views, 0-4 % at 50 and 200, 8-12 % at 1000
        # (one process, alternating with the one-piece assembly); the columns are equal to rounding
        # (2e-15 relative at most, bit-identical for opencv5), and so are the calibrations.
        ops = (D, F, a, tie, uv)
        k = 11 + self.nd
        groups = [fenced(live, functools.partial(columns, lo, min(lo + COLUMN_GROUP, k)), *ops)
                  for lo in range(0, k, COLUMN_GROUP)]
        E = groups[0][0]  # (the other groups' residuals are dead code, which XLA removes)
        cols = jnp.concatenate([c for _, c in groups], axis=1)
        T = jnp.pad(Jl, ((0, 0), (0, 3), (0, 3))) + jnp.pad(jnp.eye(3, dtype=Jl.dtype), ((3, 0), (3, 0)))
        return E, cols, T


def _so3_coefficients(t2):
    """`a = sin(t)/t`, `b = (1 - cos t)/t^2`, `c = (t - sin t)/t^3` of `t^2 = |r|^2`, from their
    Taylor series (to `t^6`: error below 1e-16) below `t^2 = 1e-4`; double where, so that the exact
    branch never sees t = 0 and forward-mode derivatives there are exact and finite."""
    small = t2 < 1e-4
    t2s = jnp.where(small, 1.0, t2)
    t = jnp.sqrt(t2s)
    sn, cs = jnp.sin(t), jnp.cos(t)
    a = jnp.where(small, 1.0 - t2 / 6.0 * (1.0 - t2 / 20.0 * (1.0 - t2 / 42.0)), sn / t)
    b = jnp.where(small, 0.5 - t2 / 24.0 * (1.0 - t2 / 30.0 * (1.0 - t2 / 56.0)), (1.0 - cs) / t2s)
    c = jnp.where(small, 1.0 / 6.0 - t2 / 120.0 * (1.0 - t2 / 42.0 * (1.0 - t2 / 72.0)),
                  (1.0 - sn / t) / t2s)
    return a, b, c


def rotation_and_left_jacobian(rvec: Float[Array, "*b 3"]) -> tuple[Array, Array]:
    """`R(rvec)` and the left Jacobian `Jl(rvec)` of SO(3), both `(*b, 3, 3)`.

    `R = I + a K + b K^2` and `Jl = I + b K + c K^2` with `K = [r]x` (`_so3_coefficients`), so
    that `R(r + dr) = exp([Jl(r) dr]x) R(r)` to first order.
    """
    t2 = jnp.sum(rvec * rvec, -1)
    a, b, c = _so3_coefficients(t2)
    r0, r1, r2 = rvec[..., 0], rvec[..., 1], rvec[..., 2]
    z = jnp.zeros_like(t2)
    K = jnp.stack([jnp.stack([z, -r2, r1], -1), jnp.stack([r2, z, -r0], -1),
                   jnp.stack([-r1, r0, z], -1)], -2)
    eye = jnp.eye(3, dtype=rvec.dtype)
    K2 = rvec[..., :, None] * rvec[..., None, :] - t2[..., None, None] * eye
    R = eye + a[..., None, None] * K + b[..., None, None] * K2
    Jl = eye + b[..., None, None] * K + c[..., None, None] * K2
    return R, Jl


LEVER_MAX = 3.0  # targets further than this many times their extent from their origin: centred


def target_centres(X):
    """The points `(V, 3)` about which the solver takes each view's pose, or None (the target's own
    origin): each view's centroid when the targets' coordinates lie further than `LEVER_MAX` times
    their extent from their origin (padding repeats a point: any point would do).

    About the target's own origin, rotation and translation are coupled by the lever arm: a board
    whose coordinates start 3000 mm from the origin (a room's or a robot cell's frame) took 21
    iterations instead of 5 (15 synthetic views; 1000 mm: 14, 500 mm: 5), and 5 at any offset about
    its centroid. The usual chessboard, with its origin at a corner, takes the same count either way,
    and is not centred (two reductions decide it: the centring costs about 0.3 ms of numpy, 5 % of
    a 15-view calibration; in the compiled solver it cost 0.3 s more compilation of the first)."""
    lo, hi = X.min((0, 1)), X.max((0, 1))
    if max(float(np.abs(lo).max()), float(np.abs(hi).max())) <= LEVER_MAX * float((hi - lo).max()):
        return None
    return X.mean(1)


def centre_poses(poses, c):
    """`(V, 6)` poses `[rvec, t]` of the targets -> those of the targets centred on `c` (None: as they
    are): `[rvec, t + R c]`, `t'` the centroid's position in the camera frame."""
    if c is None:
        return poses
    R = zhang.rotation_np(poses[:, :3])
    return np.concatenate([poses[:, :3], poses[:, 3:] + np.sum(R * c[:, None, :], -1)], axis=1)


def uncentre_poses(poses, c):
    """`centre_poses`' inverse: `t = t' - R c`."""
    return poses if c is None else centre_poses(poses, -c)


def pose_jacobians(rvecs, c):
    """`d(rvec, t) / d(rvec, t')` `(V, 6, 6)` of `uncentre_poses`, `t = t' - R c` (None: c is None):
    `[[I, 0], [[R c]x Jl, I]]` (`R(r + dr) c = R c - [R c]x Jl dr` to first order, `Jl` the left
    Jacobian of SO(3)). The solver's normal equations are of its own poses: a view's covariance `C`
    from them is `G C G^T` for the reported poses."""
    if c is None:
        return None
    with jax.enable_x64(True):  # (float64 whatever the caller's setting; on first use only)
        R, Jl = (np.asarray(M) for M in rotation_and_left_jacobian(jnp.asarray(rvecs, jnp.float64)))
    Rc = np.sum(R * c[:, None, :], -1)
    x, y, z = Rc[:, 0, None], Rc[:, 1, None], Rc[:, 2, None]
    G = np.zeros((len(c), 6, 6))
    G[:, _DIAG6, _DIAG6] = 1.0
    G[:, 3, :3] = y * Jl[:, 2] - z * Jl[:, 1]  # [R c]x Jl, row by row
    G[:, 4, :3] = z * Jl[:, 0] - x * Jl[:, 2]
    G[:, 5, :3] = x * Jl[:, 1] - y * Jl[:, 0]
    return G


_DIAG6 = np.arange(6)


def rotate(rvec: Float[Array, "3"], X: Float[Array, "N 3"]) -> Float[Array, "N 3"]:
    """`R(rvec) @ X` by Rodrigues' formula `X + a (r x X) + b r x (r x X)` (`_so3_coefficients`).

    Equal to `diffcam.rotation.rodrigues(rvec) @ X`; written out because jaxlie's quaternion route
    compiles to a graph several times larger inside the solver's Jacobian, and compile time is part of
    the first calibration.
    """
    a, b, _ = _so3_coefficients(rvec @ rvec)
    c = jnp.cross(rvec, X)
    return X + a * c + b * jnp.cross(rvec, c)


def parameter_names(distortion: str) -> tuple[str, ...]:
    model, nd = DISTORTIONS[distortion]
    return INTRINSIC_NAMES + (FISHEYE_NAMES if model == "fisheye" else OPENCV_NAMES[:nd])


def names_tuple(names, arg: str = "fix") -> tuple:
    """`fix=` / `free=` as a tuple of names: one name may be given as a string."""
    if isinstance(names, str):
        return (names,)
    try:
        out = tuple(names)
    except TypeError:
        raise TypeError(f"{arg}= must be a parameter name or a sequence of names, got "
                        f"{names!r}") from None
    for name in out:
        if not isinstance(name, str):
            raise TypeError(f"{arg}= must hold parameter names (strings), got {name!r}")
    return out


def _layout(distortion: str, fix, free):
    """The model, its parameter names, the 0/1 mask of the free ones, the fixed names and whether
    the aspect ratio is tied (cached: every calibration asks, with few distinct settings)."""
    fix, free = names_tuple(fix), names_tuple(free, "free")
    if not isinstance(distortion, str):
        raise TypeError(f"distortion must be one of {tuple(DISTORTIONS)}, got {distortion!r}")
    model, names, mask, fixed, tie = _layout_cached(distortion, fix, free)
    return model, names, mask.copy(), fixed, tie


@functools.lru_cache(maxsize=64)
def _layout_cached(distortion, fix, free):
    model, names, mask, fixed, tie = _layout_checked(distortion, fix, free)
    return model, names, mask, frozenset(fixed), tie


def _layout_checked(distortion: str, fix, free):
    if distortion not in DISTORTIONS:
        raise ValueError(f"distortion must be one of {tuple(DISTORTIONS)}, got {distortion!r}")
    model, nd = DISTORTIONS[distortion]
    names = parameter_names(distortion)
    for f in free:
        if f != "skew":
            raise ValueError(f"free= only accepts 'skew' (everything else is free unless fixed), "
                             f"got {f!r}")
        if f in fix:
            raise ValueError("'skew' is in both fix= and free=: choose one")
    valid = set(INTRINSIC_NAMES) | set(OPENCV_NAMES) | set(FISHEYE_NAMES) | set(FIX_GROUPS) | {
        "aspect_ratio", "distortion"}
    fixed = set()
    if "skew" not in free:
        fixed.add("skew")
    tie = False
    for f in fix:
        if f not in valid:
            raise ValueError(f"unknown parameter {f!r} in fix=; valid names: {sorted(valid)}")
        if f == "aspect_ratio":
            tie = True
            fixed.add("fy")
        elif f == "distortion":
            fixed.update(names[5:])
        else:
            fixed.update(FIX_GROUPS.get(f, (f,)))
    if tie and "skew" in free:
        raise ValueError("fix=('aspect_ratio',) with free skew is not supported")
    # A name not in this model (k3 for opencv4, say) is ignored, as OpenCV ignores CALIB_FIX_K3.
    mask = np.array([0.0 if nm in fixed else 1.0 for nm in names])
    return CameraModel(model, nd), names, mask, fixed, tie


# ----------------------------------------------------------------------------------------------
# Input checks


def _as_views(points, name, dim):
    """`points` as a sequence of `(N_i, dim)` float arrays: a `(V, N, dim)` array when every view has
    the same count (the usual case, one board with every corner found), else a list."""
    if not isinstance(points, np.ndarray):
        # A list of equal-sized views (OpenCV's layout) in one call, not one per view; views of
        # different sizes (or bad input) are taken one by one below.
        try:
            stacked = np.asarray(points, dtype=float)
        except (TypeError, ValueError):
            stacked = None
        if stacked is not None and stacked.ndim == 3 and stacked.shape[-1] == dim and len(
                stacked) > 1 and np.isfinite(stacked).all():
            return stacked  # (already a new array: no second copy)
        if stacked is not None and stacked.ndim in (3, 4):
            points = stacked
    if isinstance(points, np.ndarray) and points.ndim == 2:
        points = [points]
    if isinstance(points, np.ndarray) and points.ndim in (3, 4) and points.shape[-1] == dim and (
            points.ndim == 3 or points.shape[2] == 1) and len(points) > 1:
        try:
            stacked = np.array(points, dtype=float).reshape(len(points), points.shape[1], dim)
        except (TypeError, ValueError) as e:
            raise TypeError(f"{name} must be a sequence of (N, {dim}) arrays, one per view") from e
        if np.isfinite(stacked).all():
            return stacked
        points = list(stacked)  # the per-view checks below name the bad points
    try:
        views = [np.asarray(p, dtype=float) for p in points]
    except (TypeError, ValueError) as e:
        raise TypeError(f"{name} must be a sequence of (N, {dim}) arrays, one per view") from e
    shapes = {v.shape for v in views}
    if len(shapes) == 1 and len(views) > 1:
        # The usual case (one board, every corner found): one check for all views.
        (shape,) = shapes
        if (len(shape) == 2 and shape[1] == dim) or (len(shape) == 3 and shape[1:] == (1, dim)):
            stacked = np.stack(views).reshape(len(views), shape[0], dim)
            if np.all(np.isfinite(stacked)):
                return stacked
    out = []
    for i, p in enumerate(views):
        if p.ndim == 3 and p.shape[1] == 1:
            p = p[:, 0]
        elif p.ndim == 3 and p.shape[0] == 1:  # (1, N, dim): cv2.fisheye.calibrate's layout
            p = p[0]
        if p.ndim != 2 or p.shape[1] != dim:
            raise ValueError(f"{name}[{i}] must have shape (N, {dim}), (N, 1, {dim}) or (1, N, "
                             f"{dim}), got {p.shape}")
        if not np.all(np.isfinite(p)):
            bad = np.flatnonzero(~np.all(np.isfinite(p), axis=1))
            raise ValueError(f"{name}[{i}] contains non-finite values (NaN or inf) at points "
                             f"{bad.tolist()[:10]}")
        out.append(p)
    return out


def check_views(object_points, image_points, name="image_points"):
    obj = _as_views(object_points, "object_points", 3)
    img = _as_views(image_points, name, 2)
    if len(obj) != len(img):
        raise ValueError(f"object_points has {len(obj)} views but {name} has {len(img)}")
    if len(obj) == 0:
        raise ValueError("no views given")
    if isinstance(obj, np.ndarray) and isinstance(img, np.ndarray):
        counts = [(obj.shape[1], img.shape[1])]  # every view has the same counts
    else:
        counts = [(len(o), len(p)) for o, p in zip(obj, img)]
    for i, (no, ni) in enumerate(counts):
        if no != ni:
            raise ValueError(f"view {i}: {no} object points but {ni} points in {name}")
        if no < 4:
            raise ValueError(f"view {i}: {no} points; each view needs at least 4")
    return obj, img


def check_loss(loss, loss_scale):
    if loss not in LOSSES:
        raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")
    if not (is_real(loss_scale) and math.isfinite(float(loss_scale)) and loss_scale > 0):
        raise ValueError(f"loss_scale must be a positive number of pixels, got {loss_scale!r}")


def check_reject(reject_outliers):
    if reject_outliers is not None and not (is_real(reject_outliers) and reject_outliers > 0):
        raise ValueError(f"reject_outliers must be a positive multiple of sigma (3 is usual), got "
                         f"{reject_outliers!r}")


FAR_OUTSIDE = 100.0  # image points further than this many image sizes from the image are an error
NEAR_ORIGIN = 0.01  # ... and so are image points all within this fraction of the image size of (0, 0)


def check_in_image(img, size, name="image_points"):
    """Image points far outside the image (`FAR_OUTSIDE` image sizes) are not detections: wrong units,
    or the wrong `image_size`."""
    limit = FAR_OUTSIDE * max(size)
    views = [img] if isinstance(img, np.ndarray) else img
    largest = max(float(np.max(np.abs(v))) for v in views)
    if largest < NEAR_ORIGIN * max(size):
        raise ValueError(
            f"every image point lies within {largest:.3g} px of the origin of a {size[0]} x "
            f"{size[1]} image: is image_size (width, height) in pixels, as the corners are?")
    if largest <= limit:
        _check_not_swapped(views, size)
        return
    for i, p in enumerate(img):
        far = np.flatnonzero(np.max(np.abs(p), axis=1) > limit)
        if far.size:
            raise ValueError(
                f"{name}[{i}] has points far outside the {size[0]} x {size[1]} image (at "
                f"{np.abs(p[far[0]]).max():.3g} px, points {far.tolist()[:10]}): are the "
                "corners in pixels, and image_size (width, height)?")


SWAP_MARGIN = 0.05  # image points this fraction of the size beyond an edge are outside the image
SWAP_FRACTION = 0.05  # ... and this fraction of them outside, but inside it turned, a swapped size


def _outside(views, size, m):
    """The fraction of the image points more than `m` px beyond the image's right or bottom edge."""
    pts = np.concatenate([np.reshape(v, (-1, 2)) for v in views])
    return float(np.mean((pts[:, 0] > size[0] + m) | (pts[:, 1] > size[1] + m)))


def _check_not_swapped(views, size):
    """Image points outside the image that fit it with width and height swapped: `image_size` given
    as (height, width)."""
    w, h = size
    if w == h:
        return
    u = max(float(np.max(v[..., 0])) for v in views)
    v = max(float(np.max(v[..., 1])) for v in views)
    m = SWAP_MARGIN * max(size)
    if (u > w + m or v > h + m) and u <= h + m and v <= w + m and _outside(views, size, m) >= (
            SWAP_FRACTION):
        raise ValueError(
            f"image points reach ({u:.0f}, {v:.0f}), outside the {w} x {h} image but inside a {h} x "
            f"{w} one: image_size must be (width, height)")


def view_counts(obj) -> list[int]:
    """The point count of each view of `check_views`' output."""
    return [obj.shape[1]] * len(obj) if isinstance(obj, np.ndarray) else [len(o) for o in obj]


def _image_size(image_size):
    try:
        w, h = (int(s) for s in image_size)
    except (TypeError, ValueError) as e:
        raise TypeError(f"image_size must be (width, height), got {image_size!r}") from e
    if w <= 0 or h <= 0:
        raise ValueError(f"image_size must be (width, height) with positive sizes, got {image_size}")
    return w, h


def pad_views(obj, img):
    """Stack views to `(V, P, .)` with P the largest count; padding repeats the first point, weight 0.

    Views already stacked by `check_views` (equal counts) are returned as they are, not copied, with
    unit weights."""
    if isinstance(obj, np.ndarray) and isinstance(img, np.ndarray):  # check_views' stacked views
        return obj, img, np.ones(obj.shape[:2])
    P = max(len(o) for o in obj)
    V = len(obj)
    if all(len(o) == P for o in obj):
        return np.stack(obj), np.stack(img), np.ones((V, P))
    X = np.zeros((V, P, 3))
    uv = np.zeros((V, P, 2))
    w = np.zeros((V, P))
    for i, (o, p) in enumerate(zip(obj, img)):
        n = len(o)
        X[i, :n], uv[i, :n], w[i, :n] = o, p, 1.0
        X[i, n:], uv[i, n:] = o[0], p[0]
    return X, uv, w


# ----------------------------------------------------------------------------------------------
# Result


@dataclasses.dataclass(frozen=True, eq=False)
class CalibrationResult:
    """What `calibrate_camera` returns (numpy arrays, OpenCV layouts).

    - `rms`: OpenCV's RMS re-projection error (px) over the points used.
    - `camera_matrix` (3x3), `dist_coeffs` (OpenCV order, the model's count), `rvecs`, `tvecs` (V x 3).
    - `per_view_errors` (V,): per-view RMS (px).
    - `std_intrinsics`: 1-sigma in OpenCV's calibrateCameraExtended order (18 values; fisheye: 8,
      `fx, fy, cx, cy, k1..k4`); fixed parameters have 0. `std_skew`: the skew's (0 if fixed).
      With the aspect ratio fixed, `fx` is free and `fy = a fx`: both have their sigma (`fy`'s is
      `a` times `fx`'s), where OpenCV, which frees `fy` and derives `fx`, reports 0 for `fx`.
    - `std_extrinsics` (V x 6): 1-sigma of `[rvec, tvec]` per view (computed on first use).
    - `covariance`: covariance of the shared block (`param_names` order, fixed rows/columns 0);
      `full_covariance()` gives the covariance of every parameter (shared block, then the poses).
    - `sigma`: the estimated per-coordinate noise (px); for a robust loss, the scale that makes
      `covariance` honest (`robust_s2`): the noise for Huber's loss where no corner is beyond
      `loss_scale`, and close to it (within about 10 % at noise 0.3 loss_scale) for the smooth ones.
    - `converged`, `reason`, `iterations`: the solver's verdict and stop reason.
    - `residuals`: per view `(n_i, 2)` projected minus observed (rejected corners' too, at the
      solution that left them out); `inliers`: per view bool masks;
      `rejected`: `(view, corner)` pairs removed by outlier rejection.
    """

    rms: float
    camera_matrix: np.ndarray
    dist_coeffs: np.ndarray
    rvecs: np.ndarray
    tvecs: np.ndarray
    per_view_errors: np.ndarray
    std_intrinsics: np.ndarray
    std_skew: float
    covariance: np.ndarray
    param_names: tuple
    sigma: float
    converged: bool
    reason: str
    iterations: int
    image_size: tuple
    distortion: str
    loss: str
    residuals: list
    inliers: list
    rejected: list
    initial_camera_matrix: np.ndarray
    init_method: str
    # U, V, W, mask, s2, cov, the targets' centres, V^-1
    _normal: tuple = dataclasses.field(repr=False, default=())

    @property
    def model(self) -> str:
        return "fisheye" if self.distortion == "fisheye" else "opencv"

    @property
    def camera(self) -> Camera:
        """The calibrated camera as a diffcam `Camera` pytree."""
        from diffcam.projection import camera_from_opencv

        return camera_from_opencv(self.camera_matrix, self.dist_coeffs, model=self.model)

    @functools.cached_property
    def std_extrinsics(self) -> np.ndarray:
        """(V x 6): 1-sigma of `[rvec, tvec]` per view (computed on first use)."""
        _, _, W, mask, s2, cov, c, Vinv = self._normal
        return pose_sigmas(Vinv, W, mask, cov, s2, self.rvecs, c)

    def full_covariance(self) -> np.ndarray:
        """Dense covariance of `[shared block, pose_1, ..., pose_V]` (fixed parameters: 0)."""
        U, V, W, mask, s2, _, c, _ = self._normal
        return _full_covariance(U, V, W, mask, s2, pose_jacobians(self.rvecs, c))


def _schur_parts(U, V, W, mask):
    """The pose blocks' inverses `V_i^-1`, and on the free shared parameters the Jacobi-scaled
    Schur complement `Sn = S / d d^T` (`d = sqrt(diag(S))`), `d`, its index and its eigenvalues and
    eigenvectors (ascending; `_schur_cov` inverts `Sn` with them)."""
    i = np.flatnonzero(mask)
    ix = (i[:, None], i)  # the free rows and columns (cheaper than np.ix_)
    try:
        Vinv = np.linalg.inv(V)
    except np.linalg.LinAlgError:  # a singular pose block (a start that could not be evaluated)
        Vinv = np.full_like(V, np.nan)
    S = U - (W @ Vinv @ np.swapaxes(W, 1, 2)).sum(0)  # (matmul: 10x faster than a 3-way einsum)
    Sf = S[ix]
    d = np.sqrt(np.abs(np.diag(Sf)))
    d[d == 0] = 1.0
    Sn = Sf / np.outer(d, d)
    try:
        ev, Q = np.linalg.eigh(Sn) if i.size else (np.ones(1), np.ones((0, 0)))
    except np.linalg.LinAlgError:  # NaN: a start the solver could not evaluate (its stop says so)
        ev, Q = np.full(max(i.size, 1), np.nan), np.full(Sn.shape, np.nan)
    return Vinv, Sn, d, ix, (ev, Q)


def damping_negligible(lam, U, V, parts, factor=0.1) -> bool:
    """Whether the solver's last damped step (damping `lam`, see `fitting.lm._step`) is at least
    `1 / (1 + factor)` of the undamped Gauss-Newton step in every direction: the damping that it adds
    to the diagonal of the Jacobi-scaled Schur complement is below `factor` of that matrix's smallest
    eigenvalue, and the damping of each view's Jacobi-scaled pose block (`lam`) below `factor` of a
    lower bound on its smallest eigenvalue, `1 / (p max_j V_jj (V^-1)_jj)` (from
    `trace(V'^-1) <= p max_j (V'^-1)_jj`).

    The `sigma_tol` bound holds for the damped step; this says whether it holds, within that
    factor, for the undamped one. It does not in a nearly singular problem, where the damping holds
    the weak directions back (the ratio is then far above 1). On the benchmark's views the ratio is
    1.5e-4 to 2.2e-3 at the sigma_tol stop (15 to 1000 views), all from the shared block."""
    Vinv, Sn, d, ix, (ev, _) = parts
    lam = float(lam)
    dU = U.diagonal()[ix[1]]
    if dU.size and lam * float((np.maximum(dU, 1e-12 * dU.max()) / (d * d)).max()) > factor * ev[0]:
        return False
    # (few numpy calls: this runs after every calibration that stops on sigma_tol)
    diagonal = lambda M: np.diagonal(M, axis1=1, axis2=2)
    return lam * V.shape[-1] * float((diagonal(V) * diagonal(Vinv)).max()) <= factor


def verdict(sol, rcond, dof):
    """`(converged, reason)` of a calibration from the solver's stop and the normal equations'
    conditioning `rcond` (`_schur_cov`; NaN where they are not finite)."""
    stop = int(sol.stop)
    if stop == lm.NONFINITE:
        # The solver's residuals are those of the start here: name the views it could not evaluate.
        bad = np.flatnonzero(~np.isfinite(np.asarray(sol.residuals)).all(axis=(1, 2)))
        what = (lm.stop_message(stop) + ": the initial guess projects points behind the camera or "
                "outside the model's domain")
        if 0 < bad.size <= len(sol.residuals) // 2:  # (a few bad views among good ones)
            return False, (f"{what} in view(s) {bad.tolist()}: check those views' corners (their "
                           "order, the board size), or remove them")
        count = f" (in {bad.size} of {len(sol.residuals)} views)" if bad.size else ""
        return False, (f"{what}{count}; check that image_size is (width, height) and any "
                       "camera_matrix / dist_coeffs given")
    if not (np.isfinite(sol.shared).all() and np.isfinite(sol.views).all()):
        return False, "not converged: the solution is not finite"
    if dof <= 0:
        return False, "not determined: no degrees of freedom left for the noise estimate"
    if not rcond >= 1e-14:
        what = (f"singular (rcond {rcond:.2g})" if rcond >= 0 else
                f"not positive definite at the solution (smallest scaled eigenvalue ratio "
                f"{rcond:.2g}: rounding swamps them)" if rcond < 0 else "not finite")
        return False, (f"not determined: the normal equations are {what}; the views do not "
                       "constrain every free parameter (tilt the board more, add views, or fix "
                       "parameters), or the solver stopped far from a minimum (wrong corners, a "
                       "poor initial camera_matrix)")
    return stop in lm.CONVERGED_CODES, lm.stop_message(stop)


def focal_verdict(converged, reason, K, camera=""):
    """`verdict`'s `(converged, reason)`, not converged where a focal length of `K` came out <= 0
    (the data fit a camera turned half a turn just as well: a start 180 degrees off)."""
    if converged and not (K[0, 0] > 0 and K[1, 1] > 0):
        return False, (f"not converged: the {camera}focal lengths came out negative (fx = "
                       f"{K[0, 0]:.6g}, fy = {K[1, 1]:.6g}), the start was half a turn off")
    return converged, reason


def _schur_cov(U, V, W, mask, s2, parts=None):
    """sigma^2 S^-1 on the free shared parameters, S the Schur complement of the pose blocks."""
    Vinv, Sn, d, ix, (ev, Q) = _schur_parts(U, V, W, mask) if parts is None else parts
    rcond = ev[0] / ev[-1] if ev[-1] > 0 else (0.0 if np.isfinite(ev[-1]) else np.nan)
    cov = np.zeros_like(U)
    if rcond > 0:  # Sn^-1 = Q diag(1 / ev) Q^T (one LAPACK call for the eigenvalues and the inverse)
        cov[ix] = (Q * (s2 / ev)) @ Q.T / np.outer(d, d)
    return cov, rcond, Vinv


def _vinv_wt(Vinv, W, mask):
    """`V_i^-1 W_i^T (V, p, n)` with the fixed shared parameters' columns zero."""
    return Vinv @ np.swapaxes(W * mask[None, :, None], 1, 2)


def pose_sigmas(Vinv, W, mask, cov, s2, rvecs, c):
    """Per-view pose sigmas `(V, 6)`: the square roots of the diagonal of `G C G^T`, with
    `C = sigma^2 V_i^-1 + V_i^-1 W_i^T cov W_i V_i^-1` the covariance of the solver's pose (`cov`
    that of the shared block, fixed parameters masked out) and `G` the Jacobian to the reported
    one (`pose_jacobians`; `rvecs`, the centroids `c`)."""
    H = _vinv_wt(Vinv, W, mask)
    C = s2 * Vinv + H @ cov @ np.swapaxes(H, 1, 2)
    G = pose_jacobians(rvecs, c)
    if G is not None:
        C = G @ C @ np.swapaxes(G, 1, 2)
    return np.sqrt(np.clip(np.diagonal(C, axis1=1, axis2=2), 0, None))


def _full_covariance(U, V, W, mask, s2, jac=None):
    """The dense covariance from the normal equations `U, V, W` of the solver's poses; `jac`
    `(V, p, p)`: each view's Jacobian from those to the reported poses (`pose_jacobians`),
    applied as `B C B^T`, `B = blockdiag(I, jac_1, ..., jac_V)`."""
    n, p, nv = U.shape[0], V.shape[-1], V.shape[0]
    cov_a, _, Vinv = _schur_cov(U, V, W, mask, s2)
    Sinv = cov_a / s2
    G = _vinv_wt(Vinv, W, mask)
    out = np.zeros((n + p * nv, n + p * nv))
    out[:n, :n] = Sinv
    out[n:, :n] = -(G @ Sinv).reshape(p * nv, n)
    out[:n, n:] = out[n:, :n].T
    Gf = G.reshape(p * nv, n)
    out[n:, n:] = Gf @ Sinv @ Gf.T
    for i in range(nv):
        out[n + p * i:n + p * (i + 1), n + p * i:n + p * (i + 1)] += Vinv[i]
    if jac is not None:
        m = n + p * nv
        out[n:] = (jac @ out[n:].reshape(nv, p, m)).reshape(p * nv, m)
        out[:, n:] = np.einsum("rvj,vij->rvi", out[:, n:].reshape(m, nv, p), jac).reshape(m, p * nv)
    return s2 * out


def std_opencv_order(names, std_shared, tie_aspect, model):
    """Map the shared-block sigmas to OpenCV's stdDeviationsIntrinsics layout."""
    idx = {nm: i for i, nm in enumerate(names)}
    out = np.zeros(8 if model == "fisheye" else 18)
    out[0] = std_shared[idx["fx"]]
    out[1] = std_shared[idx["fy"]]
    out[2] = std_shared[idx["cx"]]
    out[3] = std_shared[idx["cy"]]
    out[4:4 + len(names) - 5] = std_shared[5:]
    return out


def _camera_matrix_from(a, tie):
    fy = a[0] * a[1] if tie else a[1]
    return np.array([[a[0], a[4], a[2]], [0.0, fy, a[3]], [0.0, 0.0, 1.0]])


# ----------------------------------------------------------------------------------------------
# Initialisation


def _initial_shared(model: CameraModel, tie, fixed, obj, img, X, uv, w, image_size, camera_matrix,
                    dist_coeffs, start=None):
    """Initial shared vector and poses: Zhang (or the fisheye guess), or the caller's camera.
    `start` (`second_start`): `"centre"`, Zhang's closed form with the principal point at the image
    centre (OpenCV's start); `"pinhole"`, for the fisheye model, the camera matrix of Zhang's
    (pinhole) closed form instead of the standard guess."""
    xy, plane_T = zhang.plane_frames(obj)
    if plane_T is None:
        xy = X[..., :2]  # Z = 0 targets: the plane is the target's own
    else:
        xy = pad_views([np.c_[p, np.zeros(len(p))] for p in xy], img)[0][..., :2]
        plane_T = np.stack(plane_T)
    if camera_matrix is None and holds_focal(fixed, tie):
        held = "fx" if tie else " and ".join(x for x in ("fx", "fy") if x in fixed)  # (tie: fy / fx)
        raise ValueError(f"fixing {held} needs an initial camera_matrix (without one it would be "
                         "held at the rough initial estimate)")
    closed_form = dict(skew="skew" not in fixed, aspect_ratio=1.0 if tie else None,
                       fixed_pp=start == "centre" or bool({"cx", "cy"} & fixed))
    check_tilt = not {"fx", "fy"} <= fixed
    if camera_matrix is not None:
        K0 = _camera_matrix_guess(camera_matrix)
        mode = "given"
        cfg = dict(K=K0, fisheye=model.model == "fisheye", check_tilt=check_tilt)
    elif model.model == "fisheye" and start == "pinhole":
        # (Zero skew in the closed form: a free one then starts at 0, as from the standard guess.)
        K0 = zhang.initial_guess("zhang", xy, uv, w, image_size, plane_T=plane_T,
                                 **dict(closed_form, skew=False)).K
        mode = "given"
        cfg = dict(K=K0, fisheye=True, check_tilt=check_tilt)
    elif model.model == "fisheye":
        mode = "fisheye"
        cfg = dict(check_tilt=check_tilt)
    else:
        mode = "zhang"
        cfg = closed_form
    K0, poses, method = zhang.initial_guess(mode, xy, uv, w, image_size, plane_T=plane_T, **cfg)
    method = {"centre": zhang.CENTRE_START, "pinhole": PINHOLE_START}.get(start, method)
    a0 = np.zeros(model.n)
    a0[0] = K0[0, 0]
    a0[1] = K0[1, 1] / K0[0, 0] if tie else K0[1, 1]
    a0[2], a0[3] = K0[0, 2], K0[1, 2]
    if "skew" in fixed and camera_matrix is not None and abs(K0[0, 1]) > 1e-9 * K0[0, 0]:
        # (OpenCV refuses such a guess too; a skew at rounding level, from a decomposition, is 0.)
        raise ValueError(
            f"camera_matrix has a skew K[0, 1] = {K0[0, 1]:g}, but the skew is held at 0 unless "
            "free=('skew',) (CLI: --free-skew) estimates it: free it, or set K[0, 1] = 0")
    a0[4] = 0.0 if "skew" in fixed else K0[0, 1]
    if dist_coeffs is not None:
        D = dist_coeffs_guess(dist_coeffs, model)
        a0[5:5 + len(D)] = D
    return a0, poses, K0, method


TWO_STARTS_NOTE = "Zhang's and the image centre's principal point"
PINHOLE_START = "Zhang's pinhole closed form (the fisheye standard guess's start was not finite)"


def second_start(model: CameraModel, fixed, camera_matrix, sol) -> str | None:
    """The second start `calibrate_camera` refines from after the first gave `sol` (None: none), of
    which it keeps the solution of lower cost. Only without an initial camera matrix:

    - `"centre"`, for the tilted-sensor model (opencv14) with a free tilt and principal point and
      zero skew (the closed form has no fixed principal point with free skew): the image centre's
      principal point (OpenCV's start), unless Zhang's closed form fell back to it already. A
      sensor tilt moves the image much as a principal-point shift does, so the two are nearly
      degenerate, and which of the near-equal minima the refinement reaches depends on the start:
      on Bouguet's 13 left views Zhang's start alone ends at rms 0.18124 px (cx 366, 709
      iterations), the centre's at OpenCV's 0.17862 (cx 209, 112 iterations). On his right views
      both end "not determined" (rcond below 1e-15), the centre's lower, and below OpenCV's
      0.18394 px. The other models reach the same minimum from either start (Bouguet's views, left
      and right), so they run once.
    - `"pinhole"`, for the fisheye model when the standard guess (f = max(w, h) / pi) could not be
      evaluated: the camera matrix of Zhang's pinhole closed form. A lens of long focal length
      (f = 800 px on a 640 x 480 image, say) puts corners beyond 90 degrees under that guess, and
      the poses from their homographies put the board behind the camera.

    (`iterations` is the kept run's.)"""
    if camera_matrix is not None:
        return None
    if (model.model == "opencv" and model.nd == 14 and not ({"cx", "cy", "tau_x", "tau_y"} & fixed)
            and "skew" in fixed):
        return "centre"
    if model.model == "fisheye" and (int(sol.stop) == lm.NONFINITE or not np.isfinite(sol.cost)):
        return "pinhole"
    return None


def holds_focal(fixed, tie) -> bool:
    """Whether `fix=` holds a focal length (fx, or fy other than by a tied aspect ratio, which holds
    fy / fx): that needs an initial camera matrix."""
    return "fx" in fixed or ("fy" in fixed and not tie)


def _camera_matrix_guess(camera_matrix) -> np.ndarray:
    """A given initial `camera_matrix`, checked: 3 x 3, finite, `[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`
    with focal lengths of at least one pixel."""
    try:
        K0 = np.array(camera_matrix, dtype=float)
    except (TypeError, ValueError) as e:
        raise TypeError(f"camera_matrix must be a 3 x 3 array of numbers, got {camera_matrix!r}") from e
    if K0.size != 9:
        raise ValueError(f"camera_matrix must be 3 x 3, got shape {K0.shape}")
    K0 = K0.reshape(3, 3)
    if not np.all(np.isfinite(K0)):
        raise ValueError(f"camera_matrix must be finite, got {K0.tolist()}")
    tol = 1e-9 * max(abs(K0[0, 0]), abs(K0[1, 1]), 1.0)  # (rounding, from a decomposition say)
    if max(abs(K0[1, 0]), abs(K0[2, 0]), abs(K0[2, 1])) > tol or abs(K0[2, 2] - 1) > 1e-9:
        raise ValueError("camera_matrix must be [[fx, skew, cx], [0, fy, cy], [0, 0, 1]], got "
                         f"{K0.tolist()}")
    K0[1, 0] = K0[2, 0] = K0[2, 1] = 0.0
    K0[2, 2] = 1.0
    if not (K0[0, 0] >= 1 and K0[1, 1] >= 1):
        raise ValueError(f"camera_matrix must have focal lengths of at least 1 pixel, got fx = "
                         f"{K0[0, 0]:g}, fy = {K0[1, 1]:g}")
    return K0


def dist_coeffs_guess(dist_coeffs, model: CameraModel) -> np.ndarray:
    """A given initial `dist_coeffs` as the model's coefficients: OpenCV's counts (0, 4, 5, 8, 12
    or 14; fisheye: 4), zero-padded to the model's; coefficients the model does not have must be 0."""
    try:
        D = np.array(dist_coeffs, dtype=float).reshape(-1)
    except (TypeError, ValueError) as e:
        raise TypeError(f"dist_coeffs must be an array of numbers, got {dist_coeffs!r}") from e
    counts = (0, 4) if model.model == "fisheye" else (0, 4, 5, 8, 12, 14)
    if D.size not in counts:
        raise ValueError(f"dist_coeffs has {D.size} coefficients; {model.model} distortion takes "
                         f"{' or '.join(map(str, counts[1:]))}")
    if not np.all(np.isfinite(D)):
        raise ValueError(f"dist_coeffs contains non-finite values: {D.tolist()}")
    if np.any(D[model.nd:]):
        raise ValueError(f"dist_coeffs has {D.size} coefficients but the model has {model.nd}; the "
                         f"extra ones are not zero ({D[model.nd:].tolist()}): choose the distortion "
                         "model that has them")
    return D[:model.nd]


# ----------------------------------------------------------------------------------------------
# Public API


def calibrate_camera(
    object_points,
    image_points,
    image_size,
    *,
    distortion: str = "opencv5",
    fix=(),
    free=(),
    loss: str = "l2",
    loss_scale: float = 1.0,
    reject_outliers: float | None = None,
    camera_matrix=None,
    dist_coeffs=None,
    max_iter: int = 200,
    xtol: float = 1e-10,
    ftol: float = 1e-12,
    gtol: float = 1e-10,
    sigma_tol: float = 5e-4,
) -> CalibrationResult:
    """Calibrate a camera from views of a planar target, like `cv2.calibrateCamera`.

    **Arguments:**

    - `object_points`: per view, `(N_i, 3)` target points (planar; a chessboard has `Z = 0`).
    - `image_points`: per view, `(N_i, 2)` detected pixels, in the same order. Views may differ in N_i.
    - `image_size`: `(width, height)`.
    - `distortion`: `"none"`, `"opencv4"`, `"opencv5"`, `"opencv8"`, `"opencv12"`, `"opencv14"` or
      `"fisheye"`.
    - `fix`: parameters held at their initial value: names (`fx`, `cx`, `k3`, `p1`, `tau_x`, ...) or
      groups (`focal_length`, `principal_point`, `aspect_ratio`, `tangential`, `radial`, `rational`,
      `prism`, `tilt`, `distortion`). Without `camera_matrix`, a fixed principal point is the image
      centre `((w-1)/2, (h-1)/2)`, a fixed aspect ratio is 1 and fixed coefficients are 0 (OpenCV's
      behaviour), or `dist_coeffs`' values when it is given.
    - `free`: `("skew",)` estimates the skew `K[0, 1]` (held at 0 otherwise: a `camera_matrix`
      guess with a skew is then an error, as in OpenCV).
    - `loss`, `loss_scale`: `"l2"` (OpenCV's), or a robust `"huber"`, `"cauchy"`, `"soft_l1"`,
      `"arctan"` on each corner's pixel-error norm, with `loss_scale` in pixels.
    - `reject_outliers`: `k`: after solving, corners whose error norm exceeds `k` robust sigmas
      (1.4826 * the median absolute coordinate error) are removed and the problem re-solved, until the
      set is stable (at most 5 rounds; each round judges every corner at the current solution, so one
      rejected earlier comes back once it fits). A view left with fewer than 4 corners is an error.
    - `camera_matrix`, `dist_coeffs`: an initial guess (OpenCV's CALIB_USE_INTRINSIC_GUESS). Without
      one, the opencv14 model (with a free tilt and principal point and zero skew) is refined from
      two starts (`second_start`), which doubles its time, and a fisheye camera whose standard start
      cannot be evaluated from a second one.
    - `max_iter`, `xtol`, `ftol`, `gtol`, `sigma_tol`: the Levenberg-Marquardt stopping criteria
      (`fitting.lm`): at most `max_iter` iterations; stop on a relative step below `xtol`, a
      relative cost decrease below `ftol`, a scaled gradient below `gtol`, or when the next step
      would move no parameter by more than `sigma_tol` of its standard deviation (0: off).

    **Returns:** a `CalibrationResult`. Raises `ValueError` (or its subclass
    `fitting.zhang.DegenerateViewsError`) for bad or insufficient input; a solution the data do not
    determine is returned with `converged=False` and the reason.
    """
    check_loss(loss, loss_scale)
    check_reject(reject_outliers)
    size = _image_size(image_size)
    obj, img = check_views(object_points, image_points)
    check_in_image(img, size)
    model, names, mask, fixed, tie = _layout(distortion, fix, free)
    counts = view_counts(obj)
    n_points = sum(counts)
    n_free = int(mask.sum()) + 6 * len(obj)
    if 2 * n_points <= n_free:
        raise ValueError(
            f"too few points for the model: {n_points} points give {2 * n_points} equations for "
            f"{n_free} free parameters ({int(mask.sum())} intrinsic + 6 per view); add views or "
            "fix parameters")
    X, uv, w = pad_views(obj, img)
    a0, poses0, K0, method = _initial_shared(model, tie, fixed, obj, img, X, uv, w, size,
                                             camera_matrix, dist_coeffs)
    c = target_centres(X)  # (the solver's poses are about these: see there)
    # numpy in, numpy out: structured_lm runs in float64 whatever the caller's setting.
    data = (X if c is None else X - c[:, None], uv, np.full(len(X), float(tie)))
    solve = lambda a, p, w, sigma_tol=sigma_tol, max_iter=max_iter: lm.structured_lm(
        model, a, p, data, w, mask=mask, loss=loss, loss_scale=loss_scale, max_iter=max_iter,
        xtol=xtol, ftol=ftol, gtol=gtol, sigma_tol=sigma_tol)
    w0 = w
    sol = solve(a0, centre_poses(poses0, c), w)
    start = second_start(model, fixed, camera_matrix, sol)
    if start == "centre" and method == zhang.CENTRE_START:
        start = None  # (Zhang's closed form fell back to that start already)
    if start is not None:
        try:
            a1, poses1, K1, method1 = _initial_shared(model, tie, fixed, obj, img, X, uv, w, size,
                                                      None, dist_coeffs, start)
        except zhang.DegenerateViewsError:  # (the pinhole closed form on a wide fisheye lens)
            a1 = None
        sol1 = None if a1 is None else solve(a1, centre_poses(poses1, c), w)
        if sol1 is not None and (float(sol1.cost) < float(sol.cost) or not np.isfinite(sol.cost)):
            sol, K0, method = sol1, K1, method1
        if start == "centre" and sol1 is not None:
            method += f" (the lower cost of two starts: {TWO_STARTS_NOTE})"
    rejected: list = []
    if reject_outliers is not None:
        sol, w, out = reject_loop(solve, sol, w, reject_outliers)
        rejected = [(int(i), int(j)) for i, j in zip(*np.nonzero(out))]
    sol, parts = settle_sigma_tol(lambda a, p, s, m: solve(a, p, w, s, m), sol, mask, max_iter)
    return _mono_result(model, tie, names, mask, sol, w, counts, size, distortion,
                        loss, loss_scale, rejected, K0, method, parts, c,
                        all_residuals(solve, sol, w, w0))


OUTLIER_ROUNDS = 5  # reject_outliers: at most this many rounds of rejection and re-solve


def reject_loop(solve, sol, w0, k, cameras=1):
    """`reject_outliers=k`: the solution, the weights and the mask of the rejected corners once that
    set is stable (or after `OUTLIER_ROUNDS` rounds). Each round judges every corner of `w0` at the
    current solution (`reject_step`), so a corner rejected while an outlier still pulled the solution
    comes back once it fits; `solve(shared, views, w, max_iter=...)` runs the solver (`max_iter=0`
    only evaluates the residuals of the corners that `w` weights)."""
    w = w0
    for _ in range(OUTLIER_ROUNDS):
        e = sol.residuals if w is w0 else solve(sol.shared, sol.views, w0, max_iter=0).residuals
        w_new = reject_step(e, w, w0, k, cameras)
        if w_new is None:
            break
        w = w_new
        sol = solve(sol.shared, sol.views, w)
    return sol, w, (w0 > 0) & ~(w > 0)


def all_residuals(solve, sol, w, w0):
    """The residuals of every corner of `w0` at `sol` (the solver's are 0 where `w` is: the
    corners that rejection removed), one evaluation, or None where `w` is `w0`."""
    return None if w is w0 else np.asarray(solve(sol.shared, sol.views, w0, max_iter=0).residuals)


def reject_step(residuals, w, w0, k, cameras=1):
    """One round of `reject_outliers`: the weights `w0` with the corners whose error norm exceeds `k`
    robust sigmas set to 0, or None when that is the set `w` already has. Sigma is 1.4826 * the median
    absolute coordinate error of the corners `w` keeps; `residuals (V, P, 2)` are those of every
    corner of `w0 (V, P)`, which may hold `cameras` cameras' corners side by side (a rig's left and
    right). A view left with fewer than 4 corners in a camera is an error (its pose would be
    undetermined)."""
    used = w > 0
    sig = 1.4826 * np.median(np.abs(residuals[used]))
    out = (w0 > 0) & (np.linalg.norm(residuals, axis=-1) > k * max(sig, 1e-12))
    w_new = np.where(out, 0.0, w0)
    if np.array_equal(w_new > 0, used):
        return None
    per = w_new.reshape(len(w_new), cameras, -1)
    few = np.flatnonzero(((per > 0).sum(-1) < 4).any(-1))
    if few.size:
        raise ValueError(
            f"view(s) {few.tolist()}: fewer than 4 corners left after rejecting the outliers beyond "
            f"{k} sigma: either the threshold is too small for the noise (3 is usual), or the view "
            "does not fit the others (wrong corner order, another board, a bad detection) and should "
            "be removed")
    return w_new


def _drho_np(s, loss, c):
    """rho'(s) of `lm.robust_rho` in numpy (the IRLS weight of each point at the solution)."""
    c2 = c * c
    if loss == "huber":
        return np.where(s <= c2, 1.0, c / np.sqrt(np.maximum(s, c2)))
    if loss == "cauchy":
        return 1.0 / (1.0 + s / c2)
    if loss == "soft_l1":
        return 1.0 / np.sqrt(1.0 + s / c2)
    if loss == "arctan":
        return 1.0 / (1.0 + (s / c2) ** 2)
    return np.ones_like(s)


def _dpsi_np(s, w, loss, c):
    """`rho'(s) + s rho''(s)` from the weights `w = rho'(s)`: the mean over a point's 2 coordinates
    of the derivative of its influence `rho'(s) e` (`rho' I + 2 rho'' e e^T`, isotropic errors)."""
    if loss == "huber":  # (c / |e| beyond c: half the weight, as the radial derivative is 0)
        return np.where(s <= c * c, w, 0.5 * w)
    if loss == "cauchy":
        return w * w
    if loss == "soft_l1":
        return w * w * w * (1.0 + 0.5 * s / (c * c))
    if loss == "arctan":
        z = s / (c * c)
        return (1.0 - z * z) * w * w
    return w


def robust_s2(s, loss, c, dof):
    """The factor `sigma^2` that makes `sigma^2 S^-1` the covariance of a robust fit (`S` the
    robust-reweighted normal equations' Schur complement), from the squared error norms `s` of the
    points used: the first of Huber's estimates for M-estimators (Robust Statistics, 1981, sec. 7.6),
    `K^2 [sum psi^2 / dof] / mean(psi')^2 (J^T J)^-1`, with `(J^T J)^-1 ~ mean(rho') S^-1`.

    Per point (a 2-vector `e`, `s = |e|^2`) the estimating equations are `sum J^T rho'(s) e`: the
    influence `psi = rho'(s) e` has `|psi|^2 = rho'^2 s` over its 2 coordinates and `psi'` is
    `_dpsi_np`; `K = 1 + (p / n) var(psi') / mean(psi')^2` (`n` coordinates, `p = n - dof`
    parameters). `sum rho' s / dof` (the factor before) took an outlier's pull `rho' s` (`c |e|`
    for Huber) for its variance (`c^2`): with 5 % of the corners 20 px off, Huber's sigmas were
    2.1-2.3x too large (500 draws, 13 views); this brings huber, cauchy, soft_l1 and arctan to
    0.93-1.09 of the empirical sigma (fx, cx, k1; 300-1600 draws), with and without outliers.
    For Huber's loss with no point beyond `c` it is the l2 factor (to rounding). NaN where
    `mean(psi') <= 0` (arctan with most points beyond `c`: the mean curvature is not that of a
    minimum)."""
    n = s.size
    w = _drho_np(s, loss, c)
    d = _dpsi_np(s, w, loss, c)
    md = float(d.sum()) / n if n else np.nan
    if not (dof > 0 and md > 0):
        return np.nan
    K = 1.0 + (2 * n - dof) / (2 * n) * (float(d @ d) / n / md**2 - 1.0)
    return K * K * float((w * w) @ s) / dof * (float(w.sum()) / n) / md**2


def robust_verdict(converged, reason, s2, loss, dof):
    """`verdict`'s `(converged, reason)`, not converged where a robust loss's covariance scale
    (`robust_s2`) is not defined (its sigmas are then NaN)."""
    if converged and loss != "l2" and dof > 0 and not np.isfinite(s2):
        return False, (f"not determined: the {loss} loss's mean curvature at the solution is not "
                       "positive (most corners lie beyond loss_scale), so its covariance, and every "
                       "sigma, is not defined; raise loss_scale")
    return converged, reason


def settle_sigma_tol(solve, sol, mask, max_iter):
    """`sol` and its `_schur_parts`; continued without the sigma_tol test when that test stopped it
    but the last step's damping held a direction back (`damping_negligible`: a nearly singular
    problem, where the test does not bound the distance to the minimum), within `max_iter`
    iterations in all. `solve(shared, views, sigma_tol, max_iter)` runs the solver."""
    parts = _schur_parts(sol.U, sol.V, sol.W, mask)
    if int(sol.stop) == lm.SIGMA_TOL and not damping_negligible(sol.lam, sol.U, sol.V, parts):
        it = int(sol.iterations)
        more = solve(sol.shared, sol.views, 0.0, max(max_iter - it, 0))
        sol = eqx.tree_at(lambda s: s.iterations, more, np.asarray(int(more.iterations) + it))
        parts = _schur_parts(sol.U, sol.V, sol.W, mask)
    return sol, parts


def _mono_result(model, tie, names, mask, sol, w, counts, size, distortion, loss, loss_scale,
                 rejected, K0, method, parts, c, e_all=None):
    a = np.asarray(sol.shared)
    poses = uncentre_poses(np.asarray(sol.views), c)
    e = np.asarray(sol.residuals)
    used = w > 0
    sq = np.sum(e * e, -1)  # (the solver's residuals are 0 where the weight is)
    per_point = used.sum(1)
    n_used = int(per_point.sum())
    total = float(sq.sum())
    rms = float(np.sqrt(total / n_used)) if n_used else float("nan")
    per_view = np.sqrt(sq.sum(1) / np.maximum(per_point, 1))
    n_par = int(mask.sum()) + poses.shape[0] * poses.shape[1]
    dof = 2 * n_used - n_par
    if loss == "l2":
        s2 = total / dof if dof > 0 else np.nan
    else:
        s2 = robust_s2(sq[used], loss, loss_scale, dof)
    U, V, W = (np.asarray(x) for x in (sol.U, sol.V, sol.W))
    # (An undefined robust scale gives NaN sigmas, with the reason; no noise estimate at all, l2
    # with no degrees of freedom, sigmas of 0 with "not determined".)
    cov, rcond, Vinv = _schur_cov(U, V, W, mask, s2 if np.isfinite(s2) or loss != "l2" else 0.0,
                                  parts)
    converged, reason = robust_verdict(*verdict(sol, rcond, dof), s2, loss, dof)
    std_a = np.sqrt(np.clip(np.diag(cov), 0, None))
    if tie:
        std_a[1] = a[1] * std_a[0]
    K = _camera_matrix_from(a, tie)
    converged, reason = focal_verdict(converged, reason, K)
    e = e if e_all is None else e_all  # (rejected corners' too)
    if min(counts) == e.shape[1]:  # every view has the padded count: rows, without a slice each
        residuals, inliers = list(e), list(used)
    else:
        residuals = [e[i, :c] for i, c in enumerate(counts)]
        inliers = [used[i, :c] for i, c in enumerate(counts)]
    return CalibrationResult(
        rms=rms, camera_matrix=K, dist_coeffs=a[5:].copy(), rvecs=poses[:, :3].copy(),
        tvecs=poses[:, 3:].copy(), per_view_errors=per_view,
        std_intrinsics=std_opencv_order(names, std_a, tie, model.model),
        std_skew=float(std_a[4]), covariance=cov, param_names=names,
        sigma=float(np.sqrt(s2)) if s2 >= 0 else float("nan"), converged=converged, reason=reason,
        iterations=int(sol.iterations), image_size=size, distortion=distortion, loss=loss,
        residuals=residuals, inliers=inliers, rejected=rejected, initial_camera_matrix=K0,
        init_method=method, _normal=(U, V, W, mask, s2, cov, c, Vinv))
