"""Image measurements of a target for the rangers: from a detector's box or a segmentation mask.

All outputs are in OpenCV pixel coordinates (pixel centres at integers). A box edge or a mask edge
is a *boundary*, so the top of a mask whose first row is `r` is at `r - 0.5`. Detectors (YOLO,
torchvision) report boxes in continuous image coordinates where pixel `i` covers `[i, i + 1)`;
`origin="corner"` (the default) converts those by subtracting 0.5.

The measurements are a `TargetMeasurements` pytree: `top` and `bottom` rows (the target's top and
bottom edges: `height_range`), `contact` (`bottom`, the ground contact row for
`ground_plane_range`), `height_px` (`bottom - top`, for `known_size_range`) and `u` (the column of
the target's centre line).

`hsv_mask` is S3's colour segmentation (an HSV threshold with OpenCV, as S3 segments its green
column); it takes an image array, never a path.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from . import _checks
from ._custom_types import Array, Float

__all__ = ["S3_GREEN_HSV", "TargetMeasurements", "bbox_measurements", "hsv_mask",
           "mask_measurements"]

# Hue in OpenCV's 0-179 scale: green is about 60; generous saturation and value floors.
S3_GREEN_HSV = ((35, 80, 40), (85, 255, 255))

BOX_FORMATS = ("xyxy", "xywh", "cxcywh")


class TargetMeasurements(eqx.Module):
    """Rows (and the centre column) of a target in OpenCV pixel coordinates."""

    top: Float[Array, "*batch"]
    bottom: Float[Array, "*batch"]
    u: Float[Array, "*batch"]

    @property
    def contact(self) -> Float[Array, "*batch"]:
        """The ground contact row (the bottom edge)."""
        return self.bottom

    @property
    def height_px(self) -> Float[Array, "*batch"]:
        """Pixel height, `bottom - top`."""
        return self.bottom - self.top


def bbox_measurements(box, *, fmt: str = "xyxy", origin: str = "corner") -> TargetMeasurements:
    """Measurements from detector boxes `(..., 4)`.

    **Arguments:**

    - `box`: `(..., 4)` boxes.
    - `fmt`: `"xyxy"` (x1, y1, x2, y2), `"xywh"` (x1, y1, w, h) or `"cxcywh"` (YOLO's centre form).
    - `origin`: `"corner"` if pixel `i` spans `[i, i + 1)` (YOLO, torchvision), `"center"` if the box
      is already in OpenCV's pixel-centre coordinates.

    **Returns:** a `TargetMeasurements`.
    """
    if fmt not in BOX_FORMATS:
        raise ValueError(f"fmt must be one of {BOX_FORMATS}, got {fmt!r}")
    if origin not in ("corner", "center"):
        raise ValueError(f"origin must be 'corner' or 'center', got {origin!r}")
    b = _checks.check_finite(_checks.as_float_array(box, "box"), "box")
    _checks.points_last_axis(b, 4, "box")
    if fmt == "xyxy":
        x1, y1, x2, y2 = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    elif fmt == "xywh":
        x1, y1 = b[..., 0], b[..., 1]
        x2, y2 = x1 + b[..., 2], y1 + b[..., 3]
    else:
        x1, y1 = b[..., 0] - b[..., 2] / 2, b[..., 1] - b[..., 3] / 2
        x2, y2 = b[..., 0] + b[..., 2] / 2, b[..., 1] + b[..., 3] / 2
    if _checks.is_concrete(b) and not (np.all(np.asarray(x2) > np.asarray(x1))
                                       and np.all(np.asarray(y2) > np.asarray(y1))):
        raise ValueError(f"boxes must have positive width and height in format {fmt!r}, got {b}")
    shift = 0.5 if origin == "corner" else 0.0
    return TargetMeasurements(top=y1 - shift, bottom=y2 - shift, u=(x1 + x2) / 2 - shift)


def mask_measurements(mask) -> TargetMeasurements:
    """Measurements from a `(H, W)` mask: boolean, 0/255 (OpenCV), or soft coverage in `[0, 1]`.

    The top edge is the first row with any mask, minus half a pixel; with a soft mask (the fraction
    of each pixel the target covers, e.g. from an anti-aliased render or a matting network) the edge
    moves into that row by the uncovered fraction of its most-covered pixel, which is exact for a
    horizontal edge. Same for the bottom. `u` is the mask's centroid column.
    """
    m = jnp.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"mask must have shape (H, W), got {tuple(m.shape)}")
    if m.dtype == jnp.bool_:
        c = m.astype(jnp.result_type(float))
    elif m.dtype == jnp.uint8:
        c = (m > 0).astype(jnp.result_type(float))
    else:
        c = _checks.check_finite(_checks.as_float_array(m, "mask"), "mask")
        if _checks.is_concrete(c) and not (np.all(np.asarray(c) >= 0) and np.all(np.asarray(c) <= 1)):
            raise ValueError("a float mask must hold coverage fractions in [0, 1]")
    row = jnp.max(c, axis=1)
    if _checks.is_concrete(row) and not np.any(np.asarray(row) > 0):
        raise ValueError("mask is empty: no target pixels to measure")
    rows = jnp.arange(c.shape[0], dtype=c.dtype)
    present = row > 0
    first = jnp.argmax(present)
    last = c.shape[0] - 1 - jnp.argmax(present[::-1])
    top = rows[first] - 0.5 + (1.0 - row[first])
    bottom = rows[last] + 0.5 - (1.0 - row[last])
    cols = jnp.arange(c.shape[1], dtype=c.dtype)
    u = jnp.sum(c * cols[None, :]) / jnp.sum(c)
    return TargetMeasurements(top=top, bottom=bottom, u=u)


def hsv_mask(image, lower=S3_GREEN_HSV[0], upper=S3_GREEN_HSV[1], *, color: str = "bgr",
             largest_component: bool = True) -> np.ndarray:
    """Colour segmentation by an HSV threshold (OpenCV), as S3 segments its green column.

    **Arguments:**

    - `image`: `(H, W, 3)` uint8 array (not a path).
    - `lower`, `upper`: inclusive HSV bounds in OpenCV's scale (H 0-179, S and V 0-255).
    - `color`: channel order of `image`, `"bgr"` (OpenCV) or `"rgb"`.
    - `largest_component`: keep only the largest 8-connected blob (drops speckle of the same hue).

    **Returns:** a boolean `(H, W)` numpy mask.
    """
    import cv2

    img = np.asarray(image)
    if img.ndim != 3 or img.shape[-1] != 3:
        raise ValueError(f"image must have shape (H, W, 3), got {img.shape}")
    if img.dtype != np.uint8:
        raise TypeError(f"image must be uint8, got {img.dtype}")
    if color not in ("bgr", "rgb"):
        raise ValueError(f"color must be 'bgr' or 'rgb', got {color!r}")
    code = cv2.COLOR_BGR2HSV if color == "bgr" else cv2.COLOR_RGB2HSV
    hsv = cv2.cvtColor(np.ascontiguousarray(img), code)
    m = cv2.inRange(hsv, np.asarray(lower, np.uint8), np.asarray(upper, np.uint8)) > 0
    if largest_component and m.any():
        n, labels, stats, _ = cv2.connectedComponentsWithStats(m.astype(np.uint8), connectivity=8)
        if n > 2:
            keep = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
            m = labels == keep
    return m
