"""Dense stereo matching on rectified images: SAD and Census costs, SGM aggregation, in JAX.

Convention: the disparity of a left pixel `(x, y)` is `d >= 0` with the match at `(x - d, y)` in the
right image (OpenCV's, Middlebury's); disparities `0 .. max_disparity - 1` are searched, as OpenCV's
`numDisparities`. The result is float32, NaN where no disparity is trusted (no candidate inside the
right image, failed left-right check, ambiguous minimum).

Pipeline (one jitted function per image shape and setting):

1. Matching cost volume `C[y, x, d]` in `[0, 1]`, stored as uint16 on a `0 .. 1023` scale (half the
   memory traffic of float32, which is what bounds this on a CPU):
   - `"sad"`: mean absolute difference over a square window;
   - `"census"`: Hamming distance of Census transforms (Zabih & Woodfill 1994) over a 9x7 window,
     bits packed in uint32 words and counted with `lax.population_count`;
   - `"census-mean"`: seed S4's variant: each neighbour is compared with the window *mean* instead of
     the centre pixel (robust to a noisy centre), with an *adaptive* window: the large window in
     low-texture regions (local standard deviation below a threshold), the small one elsewhere;
   - `"sad-census"`: seed S4's weighted fusion `alpha * SAD + (1 - alpha) * Census`, both first
     normalised by `1 - exp(-c / lambda)` (Mei et al., AD-Census, 2011) so that neither dominates.
2. Optional semi-global aggregation (`"...-sgm"`, Hirschmueller 2008) along 8 (or 4) paths,
   `L_r(p, d) = C(p, d) + min(L_r(p - r, d), L_r(p - r, d +- 1) + P1, min_k L_r(p - r, k) + P2)
   - min_k L_r(p - r, k)`, each path a `lax.scan` over rows or columns that is vectorised over the
   other axis and all disparities; the three downward (and three upward) paths share one scan.
3. Winner-take-all, a parabola through the minimum and its neighbours for sub-pixel disparity, an
   optional uniqueness test, a 3x3 median filter, and the left-right consistency check, whose right
   disparities come from the same volume (`C_R[y, x, d] = C[y, x + d, d]`, as in OpenCV's SGBM).

`roi=(x, y, size)` computes only a square around a target (seed S1): the images are cropped with a
margin for the windows, the aggregation and the disparity range, and the same function runs on the
crop. Its time falls with the crop's area.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ._custom_types import Array, Float

__all__ = ["METHODS", "cost_volume", "disparity", "sgm_aggregate"]

COST_METHODS = ("sad", "census", "census-mean", "sad-census")
METHODS = COST_METHODS + tuple(m + "-sgm" for m in COST_METHODS)

_SCALE = 1023  # cost quantisation: [0, 1] -> 0 .. 1023 (uint16 with room for 8 SGM paths + P2)
_BIG = 1 << 14  # out-of-range candidates: worse than any real cost, and still safe to add P1 to


# --------------------------------------------------------------------------------------------------
# small image helpers (all static-shaped, all jittable)


def _box_mean(img, r_y, r_x):
    """Mean over a (2 r_y + 1) x (2 r_x + 1) window, edges replicated (separable box sums)."""
    p = jnp.pad(img, ((r_y, r_y), (r_x, r_x)) + ((0, 0),) * (img.ndim - 2), mode="edge")
    c = jnp.cumsum(p, axis=0)
    c = jnp.concatenate([jnp.zeros_like(c[:1]), c], axis=0)
    s = c[2 * r_y + 1:] - c[: -2 * r_y - 1]
    c = jnp.cumsum(s, axis=1)
    c = jnp.concatenate([jnp.zeros_like(c[:, :1]), c], axis=1)
    s = c[:, 2 * r_x + 1:] - c[:, : -2 * r_x - 1]
    return s / ((2 * r_y + 1) * (2 * r_x + 1))


def _shifts_right(img, D, fill):
    """`[out_d for d < D]`, `out_d[:, x] = img[:, x - d]`: static slices of one padded copy, which
    XLA fuses into the consumer (per-d concatenations would each materialise)."""
    W = img.shape[1]
    pad = jnp.full(img.shape[:1] + (D,) + img.shape[2:], fill, img.dtype)
    p = jnp.concatenate([pad, img], axis=1)
    return [p[:, D - d:D - d + W] for d in range(D)]


def _shifts_left(img, D, fill):
    """`[out_d for d < D]`, `out_d[:, x] = img[:, x + d]`."""
    W = img.shape[1]
    pad = jnp.full(img.shape[:1] + (D,) + img.shape[2:], fill, img.dtype)
    p = jnp.concatenate([img, pad], axis=1)
    return [p[:, d:d + W] for d in range(D)]


def _census_bits(img, ref, r_y, r_x):
    """Census bit planes `img[p + o] > ref[p]` for all offsets o != 0 in the window, packed.

    **Returns:** `(H, W, words)` uint32 and the number of bits.
    """
    H, W = img.shape
    p = jnp.pad(img, ((r_y, r_y), (r_x, r_x)), mode="edge")
    words, acc, nbit, total = [], jnp.zeros((H, W), jnp.uint32), 0, 0
    for dy in range(-r_y, r_y + 1):
        for dx in range(-r_x, r_x + 1):
            if dy == 0 and dx == 0:
                continue
            nb = lax.dynamic_slice(p, (r_y + dy, r_x + dx), (H, W))
            acc = acc | ((nb > ref).astype(jnp.uint32) << nbit)
            nbit += 1
            total += 1
            if nbit == 32:
                words.append(acc)
                acc, nbit = jnp.zeros((H, W), jnp.uint32), 0
    if nbit:
        words.append(acc)
    return jnp.stack(words, axis=-1), total


def _hamming_volume(cl, cr, D):
    """`C[y, x, d] = popcount(cl[y, x] ^ cr[y, x - d])`, uint16, `_BIG` where `x - d < 0`."""
    vols = []
    for crd in _shifts_right(cr, D, 0):
        x = cl ^ crd
        h = lax.population_count(x[..., 0]).astype(jnp.uint16)
        for k in range(1, x.shape[-1]):
            h = h + lax.population_count(x[..., k]).astype(jnp.uint16)
        vols.append(h)
    return jnp.where(_valid_x(cl.shape[1], D)[None], jnp.stack(vols, axis=-1), jnp.uint16(_BIG))


def _valid_x(W, D):
    x = jnp.arange(W)[:, None]
    return x >= jnp.arange(D)[None, :]  # (W, D): candidate x - d inside the right image


# --------------------------------------------------------------------------------------------------
# matching costs, normalised to [0, 1] (invalid candidates: _BIG after quantisation)


def _cost_census(L, R, D, window):
    wy, wx = window
    cl, n = _census_bits(L, L, wy // 2, wx // 2)
    cr, _ = _census_bits(R, R, wy // 2, wx // 2)
    return _hamming_volume(cl, cr, D).astype(jnp.float32) / n


def _cost_census_mean(L, R, D, window, small_window, texture):
    # Seed S4: compare with the window mean rather than the centre pixel, and use the large window
    # only where the image is flat (std below `texture` grey levels) - a bigger support there, a
    # smaller one (better at depth edges) where there is texture to match.
    def one(win):
        wy, wx = win
        ml, mr = _box_mean(L, wy // 2, wx // 2), _box_mean(R, wy // 2, wx // 2)
        cl, n = _census_bits(L, ml, wy // 2, wx // 2)
        cr, _ = _census_bits(R, mr, wy // 2, wx // 2)
        # the centre pixel against the mean is information too (it is no longer the reference)
        cl = jnp.concatenate([cl, (L > ml).astype(jnp.uint32)[..., None]], -1)
        cr = jnp.concatenate([cr, (R > mr).astype(jnp.uint32)[..., None]], -1)
        return _hamming_volume(cl, cr, D).astype(jnp.float32) / (n + 1)

    big, small = one(window), one(small_window)
    r = small_window[0] // 2
    var = _box_mean(L * L, r, r) - _box_mean(L, r, r) ** 2
    flat = var < texture**2
    return jnp.where(flat[..., None], big, small)


def _cost_sad(L, R, D, sad_window):
    r = sad_window // 2
    ad = jnp.stack([jnp.abs(L - Rd) for Rd in _shifts_right(R, D, 0.0)], axis=-1)
    return _box_mean(ad, r, r) / 255.0


def cost_volume(left, right, max_disparity: int, method: str = "census", *, window=(7, 9),
                small_window=(5, 5), sad_window: int = 5, alpha: float = 0.3,
                lambda_sad: float = 10.0, lambda_census: float = 15.0, texture: float = 6.0):
    """The matching cost `C[y, x, d]` in `[0, 1]` (float32, 1 where `x - d < 0`); see the module.

    `left`, `right` are (H, W) float grey images; `window` is the Census `(rows, cols)`,
    `small_window` the small window of `"census-mean"`, `alpha` the SAD weight of `"sad-census"`.
    """
    D = int(max_disparity)
    L = left.astype(jnp.float32)
    R = right.astype(jnp.float32)
    if method == "sad":
        c = _cost_sad(L, R, D, sad_window)
    elif method == "census":
        c = _cost_census(L, R, D, window)
    elif method == "census-mean":
        c = _cost_census_mean(L, R, D, window, small_window, texture)
    elif method == "sad-census":
        s = _cost_sad(L, R, D, sad_window) * 255.0
        h = _cost_census(L, R, D, window) * (window[0] * window[1] - 1)
        c = alpha * (1 - jnp.exp(-s / lambda_sad)) + (1 - alpha) * (1 - jnp.exp(-h / lambda_census))
    else:
        raise ValueError(f"unknown cost {method!r}; choose from {COST_METHODS}")
    return jnp.where(_valid_x(L.shape[1], D)[None], jnp.clip(c, 0.0, 1.0), 1.0)


# --------------------------------------------------------------------------------------------------
# semi-global aggregation


def _path_step(prev, c, p1, p2):
    """One SGM recursion step for a batch of pixels: prev, c (N, D) uint16 -> L (N, D)."""
    m = jnp.min(prev, axis=-1, keepdims=True)
    big = jnp.full_like(prev[:, :1], _BIG)
    up = jnp.concatenate([prev[:, 1:], big], axis=-1)  # L(d + 1)
    dn = jnp.concatenate([big, prev[:, :-1]], axis=-1)  # L(d - 1)
    best = jnp.minimum(jnp.minimum(prev, jnp.minimum(up, dn) + p1), m + p2)
    return c + (best - m)


def _shift_cols(a, s):
    """Shift a (W, D) row of path costs by s columns, zeros entering (a path starting afresh)."""
    z = jnp.zeros_like(a[:1])
    if s == 1:
        return jnp.concatenate([z, a[:-1]], axis=0)  # from x - 1
    return jnp.concatenate([a[1:], z], axis=0)  # from x + 1


def sgm_aggregate(C, p1: int, p2: int, paths: int = 8):
    """Sum of the SGM path costs of a uint16 cost volume `C` (H, W, D); `paths` is 4 or 8."""
    p1 = jnp.uint16(p1)
    p2 = jnp.uint16(p2)

    def horizontal(reverse):
        def step(prev, c):
            L = _path_step(prev, c, p1, p2)
            return L, L

        Ct = jnp.swapaxes(C, 0, 1)  # (W, H, D): scan over columns
        _, out = lax.scan(step, jnp.zeros_like(Ct[0]), Ct, reverse=reverse)
        return out

    def vertical(reverse):
        diag = paths == 8

        def step(prev, c):
            Lv = _path_step(prev[0], c, p1, p2)
            if not diag:
                return (Lv,), Lv
            # Downward scans: diagonals come from (x - 1, y - 1) and (x + 1, y - 1); upward scans
            # from the row below, the same shifts.
            La = _path_step(_shift_cols(prev[1], 1), c, p1, p2)
            Lb = _path_step(_shift_cols(prev[2], -1), c, p1, p2)
            return (Lv, La, Lb), Lv + La + Lb

        init = tuple(jnp.zeros_like(C[0]) for _ in range(3 if diag else 1))
        _, out = lax.scan(step, init, C, reverse=reverse)
        return out

    h = horizontal(False) + horizontal(True)
    return jnp.swapaxes(h, 0, 1) + vertical(False) + vertical(True)


# --------------------------------------------------------------------------------------------------
# disparity selection and refinement


def _median3(d):
    """3x3 median (edges replicated) by a 19-exchange sorting network: min/max only, vectorised."""
    p = jnp.pad(d, 1, mode="edge")
    H, W = d.shape
    v = [p[i:i + H, j:j + W] for i in range(3) for j in range(3)]

    def sort2(a, b):
        v[a], v[b] = jnp.minimum(v[a], v[b]), jnp.maximum(v[a], v[b])

    # Paeth / Devillard's opt_med9 network.
    for a, b in ((1, 2), (4, 5), (7, 8), (0, 1), (3, 4), (6, 7), (1, 2), (4, 5), (7, 8), (0, 3),
                 (5, 8), (4, 7), (3, 6), (1, 4), (2, 5), (4, 7), (4, 2), (6, 4), (4, 2)):
        sort2(a, b)
    return v[4]


def _argmin_last(S):
    """(argmin, min) over the last axis of a uint16 array, first index on ties.

    Packing `cost << 8 | d` into uint32 turns the variadic argmin reduction (slow on XLA's CPU
    backend) into a plain min, which vectorises.
    """
    D = S.shape[-1]
    key = (S.astype(jnp.uint32) << 8) | jnp.arange(D, dtype=jnp.uint32)
    k = jnp.min(key, axis=-1)
    return (k & 0xFF).astype(jnp.int32), (k >> 8)


def _select(S, *, subpixel, uniqueness, lr_check, median):
    """WTA (+ parabola, uniqueness, median, left-right check) on an aggregated cost (H, W, D)."""
    H, W, D = S.shape
    d0, c0i = _argmin_last(S)
    c0 = c0i.astype(jnp.float32)
    disp = d0.astype(jnp.float32)
    if subpixel:
        # neighbours of the minimum by masked min-reductions (gathers are slow on XLA's CPU)
        k = jnp.arange(D, dtype=jnp.int32)
        top = jnp.iinfo(S.dtype).max
        cm = jnp.min(jnp.where(k == (d0 - 1)[..., None], S, top), -1).astype(jnp.float32)
        cp = jnp.min(jnp.where(k == (d0 + 1)[..., None], S, top), -1).astype(jnp.float32)
        den = cm - 2 * c0 + cp
        inner = (d0 > 0) & (d0 < D - 1) & (den > 0)
        off = jnp.where(inner, (cm - cp) / (2 * jnp.where(inner, den, 1.0)), 0.0)
        disp = disp + jnp.clip(off, -0.5, 0.5)
    valid = (jnp.arange(W)[None, :] >= d0) & (c0 < _BIG)
    if uniqueness > 0:
        # OpenCV's uniquenessRatio: the best must beat every disparity beyond +-1 by this margin.
        k = jnp.arange(D)
        far = jnp.abs(k[None, None, :] - d0[..., None]) > 1
        second = jnp.min(jnp.where(far, S, jnp.iinfo(S.dtype).max), axis=-1).astype(jnp.float32)
        valid = valid & (second * (1 - uniqueness) > c0)
    if median:
        disp = _median3(disp)
    if lr_check is not None:
        # Right view's disparities from the same volume: C_R[y, xr, d] = C[y, xr + d, d].
        top = jnp.iinfo(S.dtype).max
        Sp = jnp.concatenate([S, jnp.full((H, D, D), top, S.dtype)], axis=1)
        SR = jnp.stack([Sp[:, d:d + W, d] for d in range(D)], -1)
        dR = _argmin_last(SR)[0].astype(jnp.float32)
        xr = jnp.clip(jnp.arange(W)[None, :] - jnp.round(disp).astype(jnp.int32), 0, W - 1)
        dRl = jnp.take_along_axis(dR, xr, axis=1)
        valid = valid & (jnp.abs(dRl - disp) <= lr_check)
    return jnp.where(valid, disp, jnp.nan)


@functools.partial(jax.jit, static_argnames=(
    "max_disparity", "method", "window", "small_window", "sad_window", "paths", "subpixel",
    "median", "lr_check", "uniqueness"))
def _disparity(left, right, p1, p2, alpha, lambda_sad, lambda_census, texture, *,
               max_disparity, method, window, small_window, sad_window, paths, subpixel, median,
               lr_check, uniqueness):
    sgm = method.endswith("-sgm")
    cost = method[:-4] if sgm else method
    C = cost_volume(left, right, max_disparity, cost, window=window, small_window=small_window,
                    sad_window=sad_window, alpha=alpha, lambda_sad=lambda_sad,
                    lambda_census=lambda_census, texture=texture)
    valid = _valid_x(left.shape[1], max_disparity)[None]
    Cq = jnp.where(valid, jnp.round(C * _SCALE), _BIG).astype(jnp.uint16)
    if sgm:
        # Invalid candidates enter the recursion as a full-scale cost, not _BIG: 8 paths of _BIG
        # would overflow uint16. They are masked out again before the selection.
        S = sgm_aggregate(jnp.minimum(Cq, _SCALE), jnp.round(p1 * _SCALE), jnp.round(p2 * _SCALE),
                          paths)
        S = jnp.where(valid, S, jnp.iinfo(jnp.uint16).max)
    else:
        S = Cq
    return _select(S, subpixel=subpixel, uniqueness=uniqueness, lr_check=lr_check,
                   median=median)


def _as_gray(img, name):
    a = np.asarray(img) if not isinstance(img, jax.Array) else img
    if a.dtype == bool or not (np.issubdtype(a.dtype, np.integer)
                               or np.issubdtype(a.dtype, np.floating)):
        raise TypeError(f"{name} must be an image of numbers, got dtype {a.dtype}")
    if a.ndim == 3 and a.shape[-1] in (3, 4):
        # OpenCV's grey conversion of a BGR image (cv2.imread's channel order)
        a = a[..., 0] * 0.114 + a[..., 1] * 0.587 + a[..., 2] * 0.299
    elif a.ndim != 2:
        raise ValueError(f"{name} must be an (H, W) grey or (H, W, 3) BGR image, got shape "
                         f"{tuple(a.shape)}")
    return jnp.asarray(a, jnp.float32)


def disparity(
    left,
    right,
    *,
    max_disparity: int,
    method: str = "census-sgm",
    roi=None,
    window: tuple[int, int] = (7, 9),
    small_window: tuple[int, int] = (5, 5),
    sad_window: int = 5,
    alpha: float = 0.3,
    p1: float | None = None,
    p2: float | None = None,
    paths: int = 8,
    subpixel: bool = True,
    uniqueness: float = 0.0,
    lr_check: float | None = None,
    median: bool = True,
    texture: float = 6.0,
    lambda_sad: float = 10.0,
    lambda_census: float = 15.0,
) -> Float[Array, "H W"]:
    """Dense disparity of the left view of a rectified pair.

    **Arguments:**

    - `left`, `right`: rectified images of the same shape and dtype, (H, W) grey or (H, W, 3) BGR.
    - `max_disparity`: number of disparities searched, `0 .. max_disparity - 1` (OpenCV's
      `numDisparities`); `0 < max_disparity < W`.
    - `method`: one of `METHODS`: a cost (`"sad"`, `"census"`, `"census-mean"` (seed S4's mean-centred
      Census with adaptive window), `"sad-census"` (S4's fusion)), with winner-take-all, or the same
      with `"-sgm"` for semi-global aggregation.
    - `roi`: `(x, y, size)`: compute only the `size x size` square centred on pixel `(x, y)`; the
      rest of the map is NaN.
    - `window`: Census window (rows, cols); `small_window`, `texture`: the adaptive window of
      `"census-mean"`; `sad_window`: SAD window side; `alpha`, `lambda_sad`, `lambda_census`: the
      fusion weight and normalisations of `"sad-census"`.
    - `p1`, `p2`: SGM penalties on the normalised cost scale (None: tuned defaults per cost).
    - `paths`: 8 or 4 SGM paths. `subpixel`: parabola fit. `uniqueness`: OpenCV's uniqueness ratio as
      a fraction (0 disables). `lr_check`: maximum left-right disagreement in pixels (None, the
      default, disables it: under the Middlebury protocol an invalidated pixel costs as much as a
      wrong one, and the check removes more right answers than wrong ones there).
      `median`: 3x3 median filter.

    **Returns:** (H, W) float32 disparities, NaN where invalid.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if paths not in (4, 8):
        raise ValueError(f"paths must be 4 or 8, got {paths}")
    la, ra = np.asarray(left) if not isinstance(left, jax.Array) else left, (
        np.asarray(right) if not isinstance(right, jax.Array) else right)
    if la.shape != ra.shape:
        raise ValueError(f"left and right must have the same shape, got {tuple(la.shape)} and "
                         f"{tuple(ra.shape)}")
    if la.dtype != ra.dtype:
        raise TypeError(f"left and right must have the same dtype, got {la.dtype} and {ra.dtype}")
    L, R = _as_gray(la, "left"), _as_gray(ra, "right")
    H, W = L.shape
    D = int(max_disparity)
    if D != max_disparity or not 0 < D < W:
        raise ValueError(f"max_disparity must be an integer with 0 < max_disparity < width = {W}, "
                         f"got {max_disparity}")
    if not (np.all(np.isfinite(np.asarray(L))) and np.all(np.isfinite(np.asarray(R)))):
        raise ValueError("left and right must not contain NaN or infinity")
    base = method[:-4] if method.endswith("-sgm") else method
    dp1, dp2 = _DEFAULT_PENALTIES[base]
    kw = dict(method=method, window=tuple(window), small_window=tuple(small_window),
              sad_window=int(sad_window), paths=int(paths), subpixel=bool(subpixel),
              median=bool(median), lr_check=None if lr_check is None else float(lr_check),
              uniqueness=float(uniqueness))
    scal = (dp1 if p1 is None else p1, dp2 if p2 is None else p2, alpha, lambda_sad, lambda_census,
            texture)
    scal = tuple(jnp.float32(s) for s in scal)
    if roi is None:
        return _disparity(L, R, *scal, max_disparity=D, **kw)
    x, y, size = (int(v) for v in roi)
    if size <= 0 or not (0 <= x < W and 0 <= y < H):
        raise ValueError(f"roi=(x, y, size) must have its centre inside the image and size > 0, "
                         f"got {roi}")
    # Margin: the windows, plus context for the SGM paths (their influence decays over a few tens
    # of pixels), plus the disparity range to the left, which the right image needs.
    m = max(window) + max(small_window) + sad_window + (32 if method.endswith("-sgm") else 0)
    x0, x1 = x - size // 2, x - size // 2 + size
    y0, y1 = y - size // 2, y - size // 2 + size
    cx0, cx1 = max(0, x0 - m - D), min(W, x1 + m)
    cy0, cy1 = max(0, y0 - m), min(H, y1 + m)
    if cx1 - cx0 <= D:
        cx0 = max(0, cx1 - D - 1)
    sub = _disparity(L[cy0:cy1, cx0:cx1], R[cy0:cy1, cx0:cx1], *scal, max_disparity=D, **kw)
    out = jnp.full((H, W), jnp.nan, jnp.float32)
    rx0, ry0 = max(0, x0), max(0, y0)
    rx1, ry1 = min(W, x1), min(H, y1)
    return out.at[ry0:ry1, rx0:rx1].set(sub[ry0 - cy0:ry1 - cy0, rx0 - cx0:rx1 - cx0])


# SGM penalties (P1, P2) on the normalised [0, 1] cost scale, per cost.
_DEFAULT_PENALTIES = {
    "sad": (0.02, 0.12),
    "census": (0.15, 1.5),
    "census-mean": (0.15, 1.5),
    "sad-census": (0.04, 0.3),
}
