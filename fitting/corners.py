"""Chessboard corner detection from image files (OpenCV), and the board's object points.

Detection is `cv2.findChessboardCornersSB` (the sector-based detector, robust to blur and lighting),
refined by `cv2.cornerSubPix` with a `(2 window + 1)`-pixel search window: `window` is the half-size,
the meaning of Bouguet's `wintx`/`winty` and of OpenCV's `winSize`. Images where the whole board is
not found are skipped and listed, never half-used. A search window too wide for the corner spacing
(see `SUBPIX_WINDOW_MAX_SPACING`) draws a `SubpixWindowWarning` that names the images.
"""

from __future__ import annotations

import dataclasses
import glob
import os
import sys
import warnings

import numpy as np

from ._args import is_count


def board_points(pattern_size: tuple[int, int], square_size: float) -> np.ndarray:
    """`(W*H, 3)` object points of a chessboard's inner corners, in OpenCV's detection order.

    `pattern_size = (W, H)` inner corners per row and per column (OpenCV's patternSize); the points are
    `(i * square, j * square, 0)` with i along a row, row-major, as in OpenCV's samples.
    """
    w, h = (int(x) for x in pattern_size)
    if w < 2 or h < 2:
        raise ValueError(f"pattern_size must be at least (2, 2) inner corners, got {pattern_size}")
    if not square_size > 0:
        raise ValueError(f"square_size must be positive, got {square_size}")
    g = np.mgrid[0:w, 0:h].T.reshape(-1, 2).astype(float) * float(square_size)
    return np.concatenate([g, np.zeros((len(g), 1))], axis=1)


def parse_pattern(text: str) -> tuple[int, int]:
    """`"9x6"` -> `(9, 6)`."""
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError as e:
        raise ValueError(f"pattern must be WxH inner corners, like 9x6, got {text!r}") from e
    return check_pattern((w, h))


def check_pattern(pattern_size) -> tuple[int, int]:
    """`(W, H)` inner corners as OpenCV's detector takes them: at least 3 x 3."""
    w, h = (int(x) for x in pattern_size)
    if w < 3 or h < 3:
        raise ValueError(f"the pattern must have at least 3 x 3 inner corners (OpenCV's detector), "
                         f"got {w}x{h}")
    return w, h


def expand_images(images) -> list[str]:
    """A glob pattern, a folder, a path, or a list of those -> sorted list of files."""
    if isinstance(images, (str, os.PathLike)):
        images = [images]
    out: list[str] = []
    for item in images:
        item = os.fspath(item)
        if os.path.isdir(item):
            found = sorted(
                os.path.join(item, f) for f in os.listdir(item)
                if f.lower().endswith((".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".gif",
                                       ".pgm", ".ppm")))
        elif any(c in item for c in "*?["):
            found = sorted(glob.glob(item))
        else:
            found = [item]
        out.extend(found)
    if not out:
        raise ValueError(f"no images found in {images}")
    return out


@dataclasses.dataclass(frozen=True)
class Detections:
    """Corners found in a set of images.

    - `image_points`: per used image, `(W*H, 2)` float64 pixels.
    - `used`: the used images' paths, in the order of `image_points`.
    - `skipped`: `(path, reason)` of the images not used: unreadable, without a (complete) board, or
      of another size than most.
    - `image_size`: `(width, height)` shared by the used images.
    """

    image_points: list
    used: list
    skipped: list
    image_size: tuple
    pattern_size: tuple


def _progress(i, n, name, stream):
    if stream is None:
        return
    width = 30
    done = int(width * i / n)
    stream.write(f"\r[{'#' * done}{'.' * (width - done)}] {i}/{n} {os.path.basename(name)[:40]:<40}")
    if i == n:
        stream.write("\n")
    stream.flush()


UNREADABLE = "could not read the image"

# The widest cornerSubPix search window, `2 window + 1` px, as a fraction of the smallest distance
# between neighbouring corners (along a row or a column of the detected grid) in an image. A wider
# window takes in the neighbouring corner's gradients and pulls the refined corner toward it, which
# biases the calibration. Measured on Bouguet's stereo images (smallest spacing 21.6 px left, 20.9 px
# right) and on copies scaled by 0.5 and 0.75: the calibration leaves its small-window value (fx
# moves by about its standard deviation or more, the rms grows) once the window exceeds about 0.9 of
# that spacing, e.g. window 10 (21 px) on the left images: fx 534.3 +- 0.7, 536.5 at window 11, against
# 533.1 at windows 5 to 8.
SUBPIX_WINDOW_MAX_SPACING = 0.9


class SubpixWindowWarning(UserWarning):
    """The cornerSubPix search window is wider than the corner spacing allows (the refined corners
    may be pulled toward their neighbours); the refinement still runs."""


def neighbour_spacing(corners, pattern_size) -> float:
    """The smallest distance in pixels between corners adjacent along a row or a column of the
    `(W, H)` grid, for `(W*H, 2)` corners in OpenCV's detection order (row-major, W per row)."""
    w, h = (int(x) for x in pattern_size)
    g = np.asarray(corners, float).reshape(h, w, 2)
    along_rows = np.linalg.norm(np.diff(g, axis=1), axis=-1)
    along_cols = np.linalg.norm(np.diff(g, axis=0), axis=-1)
    return float(min(along_rows.min(), along_cols.min()))


def _max_window(spacing: float) -> int:
    """The largest half window whose search window fits the spacing (`SUBPIX_WINDOW_MAX_SPACING`)."""
    return max(0, int(np.floor((SUBPIX_WINDOW_MAX_SPACING * spacing - 1) / 2)))


def _warn_window(window: int, spacings) -> None:
    """Warn when the search window is too wide for the corner spacing of some images.

    `spacings`: `(path, smallest neighbour spacing)` of the used images."""
    size = 2 * window + 1
    tight = sorted(((d, path) for path, d in spacings if size > SUBPIX_WINDOW_MAX_SPACING * d))
    if not tight:
        return
    shown = ", ".join(f"{os.path.basename(path)} {d:.1f} px" for d, path in tight[:5])  # (closest first)
    more = f" and {len(tight) - 5} more" if len(tight) > 5 else ""
    suggest = _max_window(tight[0][0])
    hint = (f"use window {suggest} or less (--window {suggest})" if suggest > 0 else
            "use window 0 (no refinement) or images where the board is larger")
    warnings.warn(
        f"the cornerSubPix search window ({size} px: window {window}, 2 * {window} + 1) is wider than "
        f"{SUBPIX_WINDOW_MAX_SPACING:g} x the smallest spacing between neighbouring corners in "
        f"{len(tight)} of {len(spacings)} images ({shown}{more}): the refined corners can be pulled "
        f"toward their neighbours and bias the calibration; {hint}", SubpixWindowWarning, stacklevel=3)


def _load_gray(path):
    import cv2

    img = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
    if img is None and path.lower().endswith(".gif"):  # cv2.imread may not read GIF
        cap = cv2.VideoCapture(path)
        ok, frame = cap.read()
        cap.release()
        if ok:
            img = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY) if frame.ndim == 3 else frame
    return img


def find_chessboard_corners(
    images,
    pattern_size: tuple[int, int],
    *,
    window: int = 5,
    progress: bool | None = None,
    detector: str = "sb",
) -> Detections:
    """Detect chessboard corners in image files.

    **Arguments:**

    - `images`: a glob pattern, a folder, a file, or a list of them.
    - `pattern_size`: `(W, H)` inner corners (OpenCV's patternSize; `"9x6"` works too).
    - `window`: `cornerSubPix` half window in pixels (search window `2 window + 1`); 0 skips refinement.
      A `SubpixWindowWarning` names the images where the search window is wider than
      `SUBPIX_WINDOW_MAX_SPACING` (0.9) times the smallest spacing between neighbouring detected
      corners (measured before refinement), and suggests a window; the refinement still runs.
    - `progress`: print a progress bar on stderr (default: when stderr is a terminal).
    - `detector`: `"sb"` (`findChessboardCornersSB`) or `"classic"` (`findChessboardCorners`).

    **Returns:** `Detections`. The image size is the one most boards were found at; boards in images
    of another size are skipped (and listed).
    """
    import cv2

    if isinstance(pattern_size, str):
        pattern_size = parse_pattern(pattern_size)
    pattern_size = check_pattern(pattern_size)
    if not is_count(window):
        raise ValueError(f"window must be an integer >= 0 (the cornerSubPix half window in px; 0: "
                         f"no refinement), got {window!r}")
    window = int(window)
    if detector not in ("sb", "classic"):
        raise ValueError(f"detector must be 'sb' or 'classic', got {detector!r}")
    files = expand_images(images)
    stream = sys.stderr if (progress if progress is not None else sys.stderr.isatty()) else None
    found, skipped = [], []  # (path, size, corners, corner spacing) of every complete board
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
    for i, path in enumerate(files):
        _progress(i, len(files), path, stream)
        img = _load_gray(path)
        if img is None:
            skipped.append((path, UNREADABLE))
            continue
        hw = (img.shape[1], img.shape[0])
        if detector == "sb":
            ok, c = cv2.findChessboardCornersSB(img, pattern_size, flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
        elif detector == "classic":
            ok, c = cv2.findChessboardCorners(
                img, pattern_size, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
        if not ok or c is None or len(c) != pattern_size[0] * pattern_size[1]:
            skipped.append((path, "no complete board found"))
            continue
        c = c.astype(np.float32)
        spacing = neighbour_spacing(c.reshape(-1, 2), pattern_size)  # (before the refinement)
        if window > 0:
            c = cv2.cornerSubPix(img, c, (window, window), (-1, -1), crit)
        found.append((path, hw, c.reshape(-1, 2).astype(float), spacing))
    _progress(len(files), len(files), "done", stream)
    sizes = [hw for _, hw, _, _ in found]
    size = max(sizes, key=sizes.count) if sizes else (0, 0)  # (the first of the most common)
    skipped += [(path, f"image size {hw} differs from the other images' {size}")
                for path, hw, _, _ in found if hw != size]
    order = {path: i for i, path in enumerate(files)}
    skipped.sort(key=lambda item: order[item[0]])
    kept = [(path, c) for path, hw, c, _ in found if hw == size]
    if window > 0:  # (only the used images: a skipped one biases nothing)
        _warn_window(window, [(path, d) for path, hw, _, d in found if hw == size])
    return Detections(image_points=[c for _, c in kept], used=[p for p, _ in kept], skipped=skipped,
                      image_size=size, pattern_size=pattern_size)
