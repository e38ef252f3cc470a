"""S3's pipeline on one rendered image: segment the green column, measure its rows, range it.

S3's set-up (Table 1): a 69 cm green column, a NIKON D7100 (23.5 x 15.6 mm sensor, 6000 x 4000 px,
held in portrait so that the column fits) with a 50 mm lens, the camera `--camera-height` above
the floor and `--distance` from the column, its optical axis aimed at `--aim` x 69 cm on the
column's line (aim 1: the top at the image centre, S3 sec 2; aim < 1: above it, sec 3.1). The
image is rendered at `--scale` of the full resolution (pixel-coverage anti-aliasing, Gaussian grey
noise `--noise`) by `examples/_render.py`.

Pipeline: `diffcam.targets.hsv_mask` (S3's colour threshold) -> `mask_measurements` (top and
bottom rows, half-pixel edges) -> `diffcam.mono.height_range` with `method="exact"` (S3's system
solved by Newton), `"far"` (S3 eqs 6 / 9) and `"near"` (eqs 7 / 10), focal length from the
diagonal FOV (`diagonal_fov`, `focal_px_from_fov`), `cy` the image centre.

The segmented rows are quantised: each edge is off by at most one pixel (half a pixel of
quantisation plus an edge pixel that the threshold may take or leave). The table's `row_bound_cm`
propagates one pixel on each edge through the exact solve (`jax.grad` of `height_range`), a
first-order bound on the exact method's error from the image.

Writes `s3_pipeline.csv`, `s3_pipeline.md` and `s3_annotated.png` (the image with the mask's box,
the centre row and the distances) into `--out`.
"""

from __future__ import annotations

import argparse
import math
import pathlib
import sys

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from _render import render_column  # noqa: E402
from _systems import markdown_table, write_csv  # noqa: E402

from diffcam import mono, targets  # noqa: E402

METHODS = ("exact", "far", "near")
TARGET_HEIGHT = 69.0  # cm
COLUMN_WIDTH = 8.0  # cm
FULL_SIZE = (4000, 6000)  # portrait (width, height), px
SENSOR_MM = (23.5, 15.6)
FOCAL_MM = 50.0


def camera(scale):
    W, H = round(FULL_SIZE[0] * scale), round(FULL_SIZE[1] * scale)
    fov = mono.diagonal_fov(FOCAL_MM, SENSOR_MM)
    f = float(mono.focal_px_from_fov(fov, (W, H)))
    return W, H, f, (W - 1) / 2, (H - 1) / 2, float(fov)


def _exact(vt, vb, h1, f, cy):
    return mono.height_range(vt, vb, camera_height=h1, target_height=TARGET_HEIGHT, focal_px=f,
                             cy=cy, method="exact")


# d m / d (v_top, v_bottom) of the exact solve: the sensitivity to the rows' quantisation.
_row_gradient = jax.jit(jax.grad(_exact, argnums=(0, 1)))


def annotate(img, mask, results, truth):
    """Draw the mask's bounding box, the centre row and the estimates on a copy of `img` (BGR)."""
    import cv2

    out = img.copy()
    rows, cols = np.nonzero(mask)
    H, W = mask.shape
    th = max(1, round(W / 300))
    cv2.rectangle(out, (int(cols.min()), int(rows.min())), (int(cols.max()), int(rows.max())),
                  (0, 0, 255), th)
    cv2.line(out, (0, H // 2), (W - 1, H // 2), (255, 255, 255), max(1, th // 2))
    scale = W / 600
    y = round(30 * scale)
    for text in [f"true {truth:.1f} cm"] + [f"{m}: {d:.1f} cm" for m, d in results]:
        cv2.putText(out, text, (round(10 * scale), y), cv2.FONT_HERSHEY_SIMPLEX, 0.7 * scale,
                    (0, 0, 0), max(1, round(2 * scale)), cv2.LINE_AA)
        y += round(30 * scale)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--scale", type=float, default=0.2,
                    help="resolution scale of the 4000 x 6000 portrait image (0.1 for a quick run)")
    ap.add_argument("--camera-height", type=float, default=81.0, help="cm (S3: 81, 71)")
    ap.add_argument("--distance", type=float, default=200.0, help="cm (S3: 150, 200, 250)")
    ap.add_argument("--aim", type=float, default=0.5,
                    help="height of the aim point / 69 cm (1: top at the centre; must be > 0)")
    ap.add_argument("--noise", type=float, default=2.0, help="image noise (grey levels)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if not args.scale > 0 or not args.aim > 0:
        raise ValueError("--scale and --aim must be positive")
    import cv2

    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    W, H, f, cx, cy, fov = camera(args.scale)
    h1, m = args.camera_height, args.distance
    pitch = math.atan2(h1 - args.aim * TARGET_HEIGHT, m)
    vt_true, vb_true = (float(v) for v in mono.project_target_rows(m, h1, TARGET_HEIGHT, pitch,
                                                                     f, cy))
    if not (vt_true > 1.5 and vb_true < H - 2.5):
        raise ValueError(f"the column (rows {vt_true:.1f}..{vb_true:.1f}) leaves the {W} x {H} "
                         "image: raise --aim towards 1 or move further away")
    img, _ = render_column(camera_height=h1, target_height=TARGET_HEIGHT, distance=m, pitch=pitch,
                           focal_px=f, cx=cx, cy=cy, rows=(0, H), cols=(0, W),
                           column_width=COLUMN_WIDTH, noise=args.noise, seed=args.seed)
    mask = targets.hsv_mask(img)
    meas = targets.mask_measurements(mask)
    vt, vb = float(meas.top), float(meas.bottom)
    g_t, g_b = (float(v) for v in _row_gradient(vt, vb, h1, f, cy))
    bound = abs(g_t) + abs(g_b)  # one pixel on each edge
    rows, results = [], []
    for method in METHODS:
        est, ok = mono.height_range(vt, vb, camera_height=h1, target_height=TARGET_HEIGHT,
                                    focal_px=f, cy=cy, method=method, return_converged=True)
        est = float(est) if bool(ok) else float("nan")
        results.append((method, est))
        rows.append(dict(method=method, true_distance_cm=m, estimate_cm=est,
                         error_cm=est - m, rel_error_pct=100 * abs(est - m) / m,
                         v_top=vt, v_bottom=vb, v_top_true=vt_true, v_bottom_true=vb_true,
                         row_bound_cm=bound if method == "exact" else float("nan"),
                         width=W, height=H, focal_px=f))
    write_csv(out / "s3_pipeline.csv", rows)
    cv2.imwrite(str(out / "s3_annotated.png"), annotate(img, mask, results, m))
    lines = [f"# S3 pipeline: D7100 + 50 mm, {W} x {H} px, f = {f:.1f} px (FOV {fov:.5f} rad)", "",
             f"camera {h1} cm high, column at {m} cm, aim {args.aim} x 69 cm; rows top {vt:.2f} "
             f"(true {vt_true:.2f}), bottom {vb:.2f} (true {vb_true:.2f}); one-pixel bound on the "
             f"exact method: {bound:.3g} cm", ""]
    lines.append(markdown_table(["method", "estimate (cm)", "error (cm)", "error %"],
                                [[r["method"], r["estimate_cm"], r["error_cm"], r["rel_error_pct"]]
                                 for r in rows]))
    (out / "s3_pipeline.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return rows


if __name__ == "__main__":
    main()
