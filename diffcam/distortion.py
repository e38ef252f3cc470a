"""Lens distortion models, in OpenCV's order and meaning.

All models map undistorted normalised coordinates `(x, y) = (X/Z, Y/Z)` to distorted normalised
coordinates; the intrinsics (`pinhole.py`) then map those to pixels.

- `NoDistortion`: the identity.
- `OpenCVDistortion`: OpenCV's full model with up to 14 coefficients
  `(k1, k2, p1, p2[, k3[, k4, k5, k6[, s1, s2, s3, s4[, tau_x, tau_y]]]])`: rational radial
  `(1 + k1 r^2 + k2 r^4 + k3 r^6) / (1 + k4 r^2 + k5 r^4 + k6 r^6)`, tangential p1, p2, thin prism
  s1..s4, and the tilted-sensor model tau_x, tau_y (`cv::computeTiltProjectionMatrix`). The caller's
  coefficient count (4, 5, 8, 12 or 14) is kept so that results come back in the same layout.
- `FisheyeDistortion`: OpenCV's fisheye (Kannala-Brandt) model with `(k1, k2, k3, k4)`:
  `theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)`, `theta = atan(r)`, and the
  distorted point is `(theta_d / r) (x, y)`.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

from ._custom_types import Array, Float

OPENCV_COUNTS = (4, 5, 8, 12, 14)
MODELS = ("opencv", "fisheye")


class AbstractDistortion(eqx.Module):
    """A distortion model: `distort` maps undistorted to distorted normalised coordinates.

    Subclasses implement `distort_xy` on separate x and y arrays: keeping the two coordinates apart
    (instead of stacking them on a last axis) lets XLA fuse a whole Newton iteration into one loop.
    `radial_profile(r)` is the distorted radius of an undistorted radius `r` along the radial part of
    the model; undistortion uses it to find where the model folds over.
    """

    def distort_xy(self, x, y):
        raise NotImplementedError

    def radial_profile(self, r):
        raise NotImplementedError

    def distort(self, xy: Float[Array, "*batch 2"]) -> Float[Array, "*batch 2"]:
        xd, yd = self.distort_xy(xy[..., 0], xy[..., 1])
        return jnp.stack([xd, yd], axis=-1)

    def coefficients(self) -> Float[Array, " k"]:
        """The coefficients in OpenCV's layout for this model."""
        raise NotImplementedError


class NoDistortion(AbstractDistortion):
    """The identity: an ideal pinhole."""

    def distort_xy(self, x, y):
        return x, y

    def radial_profile(self, r):
        return r

    def coefficients(self):
        return jnp.zeros((0,))


class OpenCVDistortion(AbstractDistortion):
    """OpenCV's radial-tangential-prism-tilt model. `coeffs` always holds all 14 values."""

    coeffs: Float[Array, "14"]
    count: int = eqx.field(static=True, default=14)

    @classmethod
    def from_coeffs(cls, dist_coeffs: Float[Array, " k"]) -> OpenCVDistortion:
        n = dist_coeffs.shape[0]
        if n not in OPENCV_COUNTS:
            raise ValueError(
                f"OpenCV distortion takes 4, 5, 8, 12 or 14 coefficients, got {n}"
            )
        return cls(coeffs=jnp.pad(dist_coeffs, (0, 14 - n)), count=n)

    def coefficients(self):
        return self.coeffs[: self.count]

    def radial_profile(self, r):
        k = self.coeffs
        r2 = r * r
        num = 1 + r2 * (k[0] + r2 * (k[1] + r2 * k[4]))
        den = 1 + r2 * (k[5] + r2 * (k[6] + r2 * k[7]))
        # Past a zero of the rational denominator the model is not a lens any more: report it as a
        # fold (a non-increasing profile) so that undistortion refuses points beyond it.
        return jnp.where(den > 0, r * num / jnp.where(den > 0, den, 1.0), -jnp.inf)

    def distort_xy(self, x, y):
        k = self.coeffs
        r2 = x * x + y * y
        r4 = r2 * r2
        a1 = 2 * x * y
        a2 = r2 + 2 * x * x
        a3 = r2 + 2 * y * y
        radial = 1 + r2 * (k[0] + r2 * (k[1] + r2 * k[4]))
        if self.count >= 8:  # rational denominator; skipped for speed when it is identically 1
            radial = radial / (1 + r2 * (k[5] + r2 * (k[6] + r2 * k[7])))
        xd = x * radial + k[2] * a1 + k[3] * a2
        yd = y * radial + k[2] * a3 + k[3] * a1
        if self.count >= 12:
            xd = xd + k[8] * r2 + k[9] * r4
            yd = yd + k[10] * r2 + k[11] * r4
        if self.count >= 14:
            H = tilt_matrix(k[12], k[13])
            w = H[2, 0] * xd + H[2, 1] * yd + H[2, 2]
            xt = (H[0, 0] * xd + H[0, 1] * yd + H[0, 2]) / w
            yt = (H[1, 0] * xd + H[1, 1] * yd + H[1, 2]) / w
            xd, yd = xt, yt
        return xd, yd


def tilt_matrix(tau_x, tau_y) -> Float[Array, "3 3"]:
    """OpenCV's tilted-sensor projection (`cv::computeTiltProjectionMatrix`).

    The sensor plane is rotated by `R = Ry(tau_y) Rx(tau_x)` and the ray re-projected onto it along the
    optical axis, which gives the homography `[[R22, 0, -R02], [0, R22, -R12], [0, 0, 1]] @ R`.
    """
    cx, sx = jnp.cos(tau_x), jnp.sin(tau_x)
    cy, sy = jnp.cos(tau_y), jnp.sin(tau_y)
    o = jnp.ones_like(cx)
    z = jnp.zeros_like(cx)
    Rx = jnp.stack([jnp.stack([o, z, z]), jnp.stack([z, cx, sx]), jnp.stack([z, -sx, cx])])
    Ry = jnp.stack([jnp.stack([cy, z, -sy]), jnp.stack([z, o, z]), jnp.stack([sy, z, cy])])
    R = Ry @ Rx
    P = jnp.stack(
        [jnp.stack([R[2, 2], z, -R[0, 2]]), jnp.stack([z, R[2, 2], -R[1, 2]]), jnp.stack([z, z, o])]
    )
    return P @ R


class FisheyeDistortion(AbstractDistortion):
    """OpenCV's fisheye (Kannala-Brandt) model with four coefficients."""

    coeffs: Float[Array, "4"]

    @classmethod
    def from_coeffs(cls, dist_coeffs: Float[Array, " k"]) -> FisheyeDistortion:
        if dist_coeffs.shape[0] != 4:
            raise ValueError(
                f"the fisheye model takes exactly 4 coefficients (k1..k4), got {dist_coeffs.shape[0]}"
            )
        return cls(coeffs=dist_coeffs)

    def coefficients(self):
        return self.coeffs

    def radial_profile(self, r):
        k = self.coeffs
        theta = jnp.arctan(r)
        t2 = theta * theta
        return theta * (1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))

    def distort_xy(self, x, y):
        k = self.coeffs
        r2 = x * x + y * y
        # atan(r)/r has a removable singularity at r = 0: use its Taylor series there, and feed the exact
        # branch a safe r so that neither branch makes a NaN in the value or the gradient.
        small = r2 < 1e-12
        r2_safe = jnp.where(small, 1.0, r2)
        r_safe = jnp.sqrt(r2_safe)
        theta = jnp.arctan(r_safe)
        t2 = theta * theta
        poly = 1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3])))
        exact = theta / r_safe * poly
        taylor = 1 + r2 * (k[0] - 1.0 / 3.0)
        scale = jnp.where(small, taylor, exact)
        return x * scale, y * scale


def make_distortion(dist_coeffs, model: str) -> AbstractDistortion:
    """Distortion module from OpenCV-layout coefficients (an empty array means no distortion)."""
    if model not in MODELS:
        raise ValueError(f"model must be one of {MODELS}, got {model!r}")
    if model == "fisheye":
        return FisheyeDistortion.from_coeffs(dist_coeffs)
    if dist_coeffs.shape[0] == 0:
        return NoDistortion()
    return OpenCVDistortion.from_coeffs(dist_coeffs)
