"""Pinhole intrinsics: the affine map between normalised image coordinates and pixels.

Convention (OpenCV's camera matrix `K = [[fx, skew, cx], [0, fy, cy], [0, 0, 1]]`):
`u = fx * x + skew * y + cx`, `v = fy * y + cy`, where `(x, y)` are distorted normalised coordinates.
Note that OpenCV's own `projectPoints`, `undistortPoints` and `initUndistortRectifyMap` ignore `K[0, 1]`;
diffcam honours it (the fisheye `alpha` of `cv2.fisheye` is `skew / fx`). With skew = 0 they agree.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

from ._custom_types import Array, Float


class Intrinsics(eqx.Module):
    """Focal lengths, principal point and skew, in pixels. A pytree of scalar arrays."""

    fx: Float[Array, ""]
    fy: Float[Array, ""]
    cx: Float[Array, ""]
    cy: Float[Array, ""]
    skew: Float[Array, ""]

    @classmethod
    def from_matrix(cls, K: Float[Array, "3 3"]) -> Intrinsics:
        """From a 3x3 camera matrix (`K[0, 1]` is the skew)."""
        return cls(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2], skew=K[0, 1])

    def matrix(self) -> Float[Array, "3 3"]:
        """The 3x3 camera matrix."""
        z = jnp.zeros_like(self.fx)
        o = jnp.ones_like(self.fx)
        return jnp.stack(
            [
                jnp.stack([self.fx, self.skew, self.cx]),
                jnp.stack([z, self.fy, self.cy]),
                jnp.stack([z, z, o]),
            ]
        )

    def to_pixels(self, xy: Float[Array, "*batch 2"]) -> Float[Array, "*batch 2"]:
        """Normalised (distorted) coordinates -> pixels."""
        x, y = xy[..., 0], xy[..., 1]
        return jnp.stack([self.fx * x + self.skew * y + self.cx, self.fy * y + self.cy], axis=-1)

    def to_normalized(self, uv: Float[Array, "*batch 2"]) -> Float[Array, "*batch 2"]:
        """Pixels -> normalised (distorted) coordinates; the exact inverse of `to_pixels`."""
        y = (uv[..., 1] - self.cy) / self.fy
        x = (uv[..., 0] - self.cx - self.skew * y) / self.fx
        return jnp.stack([x, y], axis=-1)

    def scale_to_pixels(self, dxy: Float[Array, "*batch 2"]) -> Float[Array, "*batch 2"]:
        """A normalised-coordinate difference expressed in pixels (the linear part of `to_pixels`)."""
        return jnp.stack([self.fx * dxy[..., 0] + self.skew * dxy[..., 1], self.fy * dxy[..., 1]],
                         axis=-1)
