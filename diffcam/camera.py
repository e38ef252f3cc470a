"""A camera as a pytree: intrinsics plus a distortion model, with projection and unprojection."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

from ._custom_types import Array, Bool, Float
from .distortion import AbstractDistortion, NoDistortion
from .pinhole import Intrinsics
from .undistort import undistort_normalized


class Camera(eqx.Module):
    """Intrinsics and distortion. Points are in the camera frame (z along the optical axis)."""

    intrinsics: Intrinsics
    distortion: AbstractDistortion = NoDistortion()

    def project(
        self, points: Float[Array, "*batch 3"]
    ) -> tuple[Float[Array, "*batch 2"], Bool[Array, "*batch"]]:
        """Camera-frame points -> pixels, and a validity mask (`Z > 0` and every value finite).

        Invalid pixels are NaN; their gradients are zero, not NaN. Points past the lens model's fold
        are not tested here (the calibration solvers' model, where the search would cost every
        evaluation): `diffcam.project_points` tests them, or `project_xyz` with `fold2`.
        """
        uv = self.project_xyz(points[..., 0], points[..., 1], points[..., 2])
        return uv, jnp.isfinite(uv[..., 0])

    def project_xyz(self, X, Y, Z, fold2=None) -> Float[Array, "*batch 2"]:
        """`project` on separate coordinate arrays, returning only the pixels (NaN where invalid).

        One output keeps the whole projection a single fused pass over memory under XLA; a second
        output (the mask) made it about twice as slow, so the mask is read off the NaNs instead.
        `fold2`: the square of the lens model's fold radius (`diffcam.undistort.fold_radius`); points
        at or beyond it are invalid too (None: not tested).
        """
        valid = (Z > 0) & jnp.isfinite(X) & jnp.isfinite(Y) & jnp.isfinite(Z)
        if fold2 is not None:
            valid = valid & (X * X + Y * Y < fold2 * (Z * Z))
        iz = 1.0 / jnp.where(valid, Z, 1.0)
        xd, yd = self.distortion.distort_xy(jnp.where(valid, X, 0.0) * iz,
                                            jnp.where(valid, Y, 0.0) * iz)
        K = self.intrinsics
        u = K.fx * xd + K.skew * yd + K.cx
        v = K.fy * yd + K.cy
        valid = valid & jnp.isfinite(u) & jnp.isfinite(v)
        return jnp.stack([jnp.where(valid, u, jnp.nan), jnp.where(valid, v, jnp.nan)], axis=-1)

    def unproject(
        self, uv: Float[Array, "*batch 2"], *, tol: float | None = None, max_iter: int = 50
    ) -> tuple[Float[Array, "*batch 3"], Bool[Array, "*batch"]]:
        """Pixels -> unit-norm rays in the camera frame, and the per-point convergence flag."""
        xy, ok = self.undistort(uv, tol=tol, max_iter=max_iter)
        ray = jnp.concatenate([xy, jnp.ones_like(xy[..., :1])], axis=-1)
        return ray / jnp.linalg.norm(ray, axis=-1, keepdims=True), ok

    def undistort(
        self, uv: Float[Array, "*batch 2"], *, tol: float | None = None, max_iter: int = 50
    ) -> tuple[Float[Array, "*batch 2"], Bool[Array, "*batch"]]:
        """Pixels -> undistorted normalised coordinates `(X/Z, Y/Z)`, and the convergence flag."""
        xd = self.intrinsics.to_normalized(uv)
        return undistort_normalized(self.distortion, self.intrinsics, xd, tol=tol,
                                    max_iter=max_iter)
