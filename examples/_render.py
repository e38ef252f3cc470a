"""Synthetic image rendering for the mono examples (numpy; supersampled pixel coverage)."""

from __future__ import annotations

import numpy as np

GREEN_BGR = np.array([40, 180, 50], np.float64)
WALL_BGR = np.array([150, 150, 160], np.float64)
FLOOR_BGR = np.array([60, 90, 140], np.float64)


def render_column(*, camera_height, target_height, distance, pitch, focal_px, cx, cy, rows,
                  cols, column_width, supersample=4, noise=0.0, seed=0):
    """BGR uint8 view of a green vertical column (S3's target) facing a pitched camera.

    Renders the pixel window `rows = (r0, r1)`, `cols = (c0, c1)` of the full image (rows and columns
    keep their full-image coordinates, so a narrow crop around the column is enough). World: X
    forward, Y left, Z up, camera at (0, 0, h1) pitched down by `pitch`; the column's face is the
    plane X = distance, |Y| <= column_width / 2, 0 <= Z <= target_height.
    """
    s = supersample
    r = np.arange(rows[0], rows[1])[:, None] + (np.arange(s) + 0.5) / s - 0.5
    c = np.arange(cols[0], cols[1])[:, None] + (np.arange(s) + 0.5) / s - 0.5
    yd = ((r.reshape(-1) - cy) / focal_px)[:, None]
    xr = ((c.reshape(-1) - cx) / focal_px)[None, :]
    sn, cs = np.sin(pitch), np.cos(pitch)
    # ray = xr * right + yd * down + forward, right = (0, -1, 0), down = (-sin, 0, -cos),
    # forward = (cos, 0, -sin).
    ray_x = cs - yd * sn
    ray_z = -yd * cs - sn
    with np.errstate(divide="ignore", invalid="ignore"):
        t = distance / ray_x
        Y = -xr * t
        Z = camera_height + t * ray_z
    hit = (t > 0) & (np.abs(Y) <= column_width / 2) & (Z >= 0) & (Z <= target_height)
    cov = hit.reshape(rows[1] - rows[0], s, cols[1] - cols[0], s).mean(axis=(1, 3))
    # Background: floor below the horizon, a grey wall above it (neither is green).
    floor = np.broadcast_to(ray_z < 0, hit.shape)
    fl = floor.reshape(rows[1] - rows[0], s, cols[1] - cols[0], s).mean(axis=(1, 3))
    bg = fl[..., None] * FLOOR_BGR + (1 - fl[..., None]) * WALL_BGR
    img = cov[..., None] * GREEN_BGR + (1 - cov[..., None]) * bg
    if noise > 0:
        img = img + np.random.default_rng(seed).normal(0, noise, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8), cov


def texture(x, y, seed=0):
    """A smooth random texture on a plane (sum of sinusoids), values in about [0, 255]."""
    rng = np.random.default_rng(seed)
    out = np.zeros(np.broadcast(x, y).shape)
    for _ in range(12):
        k = rng.uniform(0.08, 0.45, 2) * rng.choice([-1, 1], 2)  # cycles per cm: no aliasing at 120 cm
        ph = rng.uniform(0, 2 * np.pi)
        out += np.sin(2 * np.pi * (k[0] * x + k[1] * y) + ph)
    return 128 + 30 * out / np.sqrt(12 / 2)


def render_stereo_plane(*, depth, baseline, fx, fy, cx, cy, size, noise=0.0, seed=0, tex_seed=0,
                        rows=None):
    """Rectified left/right grey images (float) of a textured fronto-parallel plane at `depth`.

    The right camera sits `baseline` to the right of the left one, so a point at `X` appears at
    `u_R = u_L - fx * baseline / depth`. Pixel values are the texture integrated over 2x2 samples.
    """
    h, w = size
    r0, r1 = rows if rows is not None else (0, h)  # render only these rows (the ROI band)
    rng = np.random.default_rng(seed)
    out = []
    for shift in (0.0, baseline):
        acc = np.zeros((h, w))
        band = np.zeros((r1 - r0, w))
        for du in (-0.25, 0.25):
            for dv in (-0.25, 0.25):
                u = np.arange(w)[None, :] + du
                v = np.arange(r0, r1)[:, None] + dv
                X = (u - cx) * depth / fx + shift
                Y = (v - cy) * depth / fy
                band += texture(X, Y, tex_seed) / 4
        acc[r0:r1] = band
        out.append(acc + rng.normal(0, noise, acc.shape) if noise > 0 else acc)
    return out


def block_match_disparity(left, right, *, center, window=21, max_disp=64):
    """SAD block matching at one pixel with parabolic sub-pixel refinement (SGBM-like, 1/16 px).

    Returns NaN when the best match is at the search limit (the target is too close: S1's blind
    region).
    """
    r, c = center
    k = window // 2
    ref = left[r - k: r + k + 1, c - k: c + k + 1]
    costs = np.array([np.abs(ref - right[r - k: r + k + 1, c - k - d: c + k + 1 - d]).sum()
                      for d in range(max_disp)])
    d = int(np.argmin(costs))
    if d == 0 or d == max_disp - 1:
        return np.nan
    c0, c1, c2 = costs[d - 1], costs[d], costs[d + 1]
    den = c0 - 2 * c1 + c2
    sub = 0.5 * (c0 - c2) / den if den > 0 else 0.0
    return np.round((d + sub) * 16) / 16  # SGBM reports disparity in 1/16 px


TOP_BGR = GREEN_BGR  # the green disc on top of each test object (what the HSV tracker segments)
SIDE_BGR = np.array([120, 120, 120], np.float64)
ARM_BGR = np.array([200, 200, 205], np.float64)


def render_tabletop(*, K, R, center, size, cylinders=(), boxes=()):
    """Ray-cast a table-top scene: BGR uint8 image and the z-depth map (along the optical axis).

    World: the table is the plane Z = 0 (Z up), units cm. The camera has intrinsics `K`, rotation
    `R` (world -> camera, OpenCV axes) and centre `center` (world), image `size = (h, w)`; one ray
    per pixel centre (no anti-aliasing). `cylinders`: `(x, y, radius, height)` standing on the table,
    grey sides with a green top; `boxes`: `(x0, x1, y0, y1, z0, z1)` axis-aligned (the robot arm).
    """
    h, w = size
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    # Ray directions with unit camera z, so that the ray parameter t of a hit is its z-depth.
    rays_c = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    d = rays_c @ R  # rows of R^T applied: camera -> world directions
    C = np.asarray(center, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_best = np.where(d[..., 2] < 0, -C[2] / d[..., 2], np.inf)  # the table, Z = 0
        colour = np.broadcast_to(FLOOR_BGR, (h, w, 3)).copy()
        for cx, cy, r, H in cylinders:
            t_top = (H - C[2]) / d[..., 2]
            px, py = C[0] + t_top * d[..., 0] - cx, C[1] + t_top * d[..., 1] - cy
            hit_top = (t_top > 0) & (px * px + py * py <= r * r)
            # Side wall: |C_xy + t d_xy - c|^2 = r^2, the nearer root, between the table and the top.
            ox, oy = C[0] - cx, C[1] - cy
            a = d[..., 0] ** 2 + d[..., 1] ** 2
            b = 2 * (ox * d[..., 0] + oy * d[..., 1])
            disc = b * b - 4 * a * (ox * ox + oy * oy - r * r)
            t_side = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
            z_side = C[2] + t_side * d[..., 2]
            hit_side = (disc >= 0) & (t_side > 0) & (z_side >= 0) & (z_side <= H)
            for hit, t, col in ((hit_top, t_top, TOP_BGR), (hit_side, t_side, SIDE_BGR)):
                near = hit & (t < t_best)
                t_best = np.where(near, t, t_best)
                colour[near] = col
        for x0, x1, y0, y1, z0, z1 in boxes:
            lo, hi = np.array([x0, y0, z0]), np.array([x1, y1, z1])
            ta, tb = (lo - C) / d, (hi - C) / d
            t_in = np.max(np.minimum(ta, tb), axis=-1)
            t_out = np.min(np.maximum(ta, tb), axis=-1)
            near = (t_out >= t_in) & (t_in > 0) & (t_in < t_best)
            t_best = np.where(near, t_in, t_best)
            colour[near] = ARM_BGR
    if not np.all(np.isfinite(t_best)):
        raise ValueError("render_tabletop: some pixels see no surface (the view reaches the horizon)")
    return np.clip(np.rint(colour), 0, 255).astype(np.uint8), t_best


def smooth_field(shape, px_per_unit, rng, *, wavelengths=(3.0, 15.0), terms=8):
    """A smooth random field of unit standard deviation (sum of random plane waves), `(h, w)`.

    Wavelengths are in world units (`px_per_unit` pixels per unit); a stand-in for the spatially
    correlated error of a monocular depth network.
    """
    h, w = shape
    y, x = np.mgrid[0:h, 0:w] / px_per_unit
    out = np.zeros(shape)
    for _ in range(terms):
        lam = np.exp(rng.uniform(np.log(wavelengths[0]), np.log(wavelengths[1])))
        ang, ph = rng.uniform(0, 2 * np.pi, 2)
        out += np.sin(2 * np.pi * (np.cos(ang) * x + np.sin(ang) * y) / lam + ph)
    return out / np.sqrt(terms / 2)
