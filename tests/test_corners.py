"""Corner detection: the warning for a cornerSubPix window too wide for the corner spacing."""

import argparse
import io
import os
import warnings

import pytest
from calib_helpers import BOUGUET

from fitting.corners import (
    SUBPIX_WINDOW_MAX_SPACING,
    SubpixWindowWarning,
    board_points,
    find_chessboard_corners,
    neighbour_spacing,
)

# left02 has the closest corners of Bouguet's left images (21.6 px, along its columns), left01 is at
# 28.1 px: two images keep the test fast.
FILES = [os.path.join(BOUGUET, f) for f in ("left01.jpg", "left02.jpg")]


def test_neighbour_spacing_follows_the_grid():
    # Rows (W = 9 corners each) 10 px apart along x, columns 3 px apart along y: the smallest
    # spacing is 3, which a (W, H) <-> (H, W) mix-up would not give.
    g = board_points((9, 6), 1.0)[:, :2] * [10.0, 3.0]
    assert neighbour_spacing(g, (9, 6)) == pytest.approx(3.0)
    assert neighbour_spacing(g[:, ::-1], (9, 6)) == pytest.approx(3.0)


def test_too_wide_window_warns_with_the_spacing():
    # Window 11 (a 23 px search window) on images with corners 21.6 px apart: fx 536.5 against 533.1.
    with pytest.warns(SubpixWindowWarning) as rec:
        det = find_chessboard_corners(FILES, (9, 6), window=11, progress=False)
    assert len(det.used) == 2  # the refinement still ran on every image
    assert len(rec) == 1
    msg = str(rec[0].message)
    assert "23 px" in msg and "1 of 2 images (left02.jpg 21.6 px)" in msg, msg
    assert "left01" not in msg and "use window 9 or less" in msg, msg
    assert rec[0].filename == __file__  # (it points at the caller)
    # The suggested window fits: it draws no warning.
    with warnings.catch_warnings():
        warnings.simplefilter("error", SubpixWindowWarning)
        find_chessboard_corners(FILES, (9, 6), window=9, progress=False)


def test_toolbox_window_does_not_warn():
    with warnings.catch_warnings():
        warnings.simplefilter("error", SubpixWindowWarning)
        det7 = find_chessboard_corners(FILES, (9, 6), window=7, progress=False)
        det0 = find_chessboard_corners(FILES, (9, 6), window=0, progress=False)  # no refinement
    assert len(det7.used) == 2
    # The warning's bound, on the unrefined corners: window 7 (15 px) is inside it, 11 (23 px) is not.
    d = min(neighbour_spacing(c, (9, 6)) for c in det0.image_points)
    assert d == pytest.approx(21.6, abs=0.1)
    assert 15 <= SUBPIX_WINDOW_MAX_SPACING * d < 23


def test_cli_prints_the_warning_on_stderr(capsys):
    from fitting.cli import _detect

    out = io.StringIO()
    with warnings.catch_warnings():
        warnings.simplefilter("error", SubpixWindowWarning)  # a line on stderr, not a Python warning
        _detect(FILES, argparse.Namespace(pattern="9x6", window=11, no_progress=True), out)
    err = capsys.readouterr().err
    assert err.startswith("warning: the cornerSubPix search window (23 px") and "21.6 px" in err, err
    assert "(--window 9)" in err and out.getvalue() == ""
    _detect(FILES, argparse.Namespace(pattern="9x6", window=7, no_progress=True), out)
    assert capsys.readouterr().err == ""
