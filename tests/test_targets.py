"""Target measurements from boxes and masks, and the HSV segmentation."""

import cv2
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from diffcam import targets


def test_box_formats_agree_and_origin_shift():
    xyxy = np.array([[10.0, 20.0, 30.0, 80.0], [0.0, 0.0, 4.0, 2.0]])
    xywh = np.c_[xyxy[:, :2], xyxy[:, 2:] - xyxy[:, :2]]
    cxcywh = np.c_[(xyxy[:, :2] + xyxy[:, 2:]) / 2, xyxy[:, 2:] - xyxy[:, :2]]
    ms = [targets.bbox_measurements(b, fmt=f) for b, f in
          ((xyxy, "xyxy"), (xywh, "xywh"), (cxcywh, "cxcywh"))]
    for m in ms[1:]:
        np.testing.assert_allclose(m.top, ms[0].top)
        np.testing.assert_allclose(m.bottom, ms[0].bottom)
        np.testing.assert_allclose(m.u, ms[0].u)
    # A YOLO box [20, 80) in rows covers pixel rows 20..79, whose outer edges are at 19.5 and 79.5
    # in OpenCV's pixel-centre coordinates.
    np.testing.assert_allclose(ms[0].top[0], 19.5)
    np.testing.assert_allclose(ms[0].contact[0], 79.5)
    np.testing.assert_allclose(ms[0].height_px[0], 60.0)
    c = targets.bbox_measurements(xyxy, origin="center")
    np.testing.assert_allclose(c.top[0], 20.0)
    with pytest.raises(ValueError, match="positive width"):
        targets.bbox_measurements([10.0, 20.0, 5.0, 80.0])
    with pytest.raises(ValueError, match="fmt"):
        targets.bbox_measurements(xyxy, fmt="yolo")


@given(top=st.floats(3.0, 40.0), height=st.floats(5.0, 50.0))
def test_soft_mask_edges_are_exact(top, height):
    # Exact pixel coverage of a rectangle spanning rows [top, top + height] in pixel-centre
    # coordinates (pixel r covers [r - 0.5, r + 0.5]).
    rows = np.arange(100.0)
    cov = np.clip(np.minimum(rows + 0.5, top + height) - np.maximum(rows - 0.5, top), 0.0, 1.0)
    mask = np.zeros((100, 12))
    mask[:, 4:8] = cov[:, None]
    m = targets.mask_measurements(mask)
    assert abs(float(m.top) - top) < 1e-9
    assert abs(float(m.bottom) - (top + height)) < 1e-9
    assert abs(float(m.u) - 5.5) < 1e-9
    # The binary version (coverage > 1/2) is within half a pixel.
    mb = targets.mask_measurements(mask > 0.5)
    assert abs(float(mb.top) - top) <= 0.5 + 1e-9
    assert abs(float(mb.height_px) - height) <= 1.0 + 1e-9


def test_mask_and_bbox_agree_and_bad_masks():
    mask = np.zeros((50, 40), np.uint8)
    mask[10:31, 5:16] = 255
    m = targets.mask_measurements(mask)
    x, y, w, h = cv2.boundingRect(mask)  # oracle: OpenCV's box of the mask, pixel-corner origin
    b = targets.bbox_measurements([x, y, w, h], fmt="xywh")
    for k in ("top", "bottom", "u"):
        assert abs(float(getattr(m, k)) - float(getattr(b, k))) < 1e-12, k
    with pytest.raises(ValueError, match="empty"):
        targets.mask_measurements(np.zeros((5, 5), bool))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        targets.mask_measurements(np.full((5, 5), 2.0))
    with pytest.raises(ValueError, match="shape"):
        targets.mask_measurements(np.zeros((5, 5, 3), bool))


def test_hsv_mask_segments_a_green_column():
    img = np.full((80, 60, 3), (40, 60, 160), np.uint8)  # reddish-brown background (BGR)
    img[15:70, 25:35] = (40, 180, 50)  # green column
    img[2:4, 2:4] = (40, 180, 50)  # a green speck, dropped as a smaller component
    mask = targets.hsv_mask(img)
    assert mask.dtype == bool and mask.sum() == 55 * 10
    m = targets.mask_measurements(jnp.asarray(mask))
    assert float(m.top) == 14.5 and float(m.bottom) == 69.5
    rgb = img[..., ::-1]
    assert np.array_equal(targets.hsv_mask(rgb, color="rgb"), mask)
    with pytest.raises(TypeError, match="uint8"):
        targets.hsv_mask(img.astype(np.float32))
    with pytest.raises(ValueError, match="shape"):
        targets.hsv_mask(img[..., 0])
