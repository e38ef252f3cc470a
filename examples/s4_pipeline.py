"""S4's ranging step on a rendered stereo pair: a detector's box -> median disparity -> distance, sigma.

S4's rig (sec 4): the HBV-2V11 binocular module, OV4689 sensors with a 3.0 mm lens and a 60 mm
baseline, 640 x 480 per eye (1280 x 480 side by side). S4 gives no pixel pitch at that mode; an
effective 8.4 um pixel (the 2 um pixel binned from 2688 to 640 columns) is assumed, f = 357 px.
The pair is rectified by construction (both cameras along +z, the right one `--baseline` along +x),
rendered at `--scale` of 640 x 480 (2 x 2 supersampling, grey noise `--noise`).

Scene (cm): a textured background plane at `--background` and the target, a green-tinted textured
fronto-parallel box face of `--size` centred on the optical axis (offset `--offset`) at
`--distance` (S4 Table 3: 0.6-1.0 m).

Pipeline: the target's box comes from a detector (S4: YOLOv5) as `--bbox x1,y1,x2,y2` (corner
origin, as YOLO's), or, without `--bbox`, from a colour mask of the left image
(`diffcam.targets.hsv_mask`, green). `diffcam.matching.disparity` (`--method`, default S4's
SAD-Census fusion, winner-take-all with sub-pixel refinement) runs only on a square `roi` around
the box centre, of side the box's smaller side minus a margin (the matching windows must not reach
the background); the distance is `depth_from_disparity(median)`, and sigma is
`depth_sigma(median, f, B, s_d)` with `s_d = 1.4826 MAD` of the disparities in the roi (the spread
of one pixel's estimate: conservative for the median).

Writes `s4_pipeline.csv`, `s4_pipeline.md` and `s4_annotated.png` (the left image with the box, the
roi and "z = ... +- ... cm") into `--out`.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from _render import texture  # noqa: E402
from _systems import markdown_table, write_csv  # noqa: E402

from diffcam import targets  # noqa: E402
from diffcam.matching import disparity  # noqa: E402
from diffcam.stereo import depth_from_disparity, depth_sigma  # noqa: E402

FULL_SIZE = (640, 480)  # per eye (width, height)
FOCAL_PX = 3.0e-3 / 8.4e-6  # 3.0 mm lens, assumed 8.4 um effective pixel
TINT = np.array([0.35, 1.0, 0.4])  # BGR gain of the target's face: green, so hsv_mask finds it
GREY = np.array([1.0, 1.0, 1.0])


def render_pair(*, f, size, baseline, distance, box_size, offset, background, noise, seed=0):
    """Left and right BGR uint8 images of the box face in front of the background plane."""
    w, h = size
    cx, cy = (w - 1) / 2, (h - 1) / 2
    rng = np.random.default_rng(seed)
    images = []
    for shift in (0.0, baseline):
        acc = np.zeros((h, w, 3))
        for du in (-0.25, 0.25):
            for dv in (-0.25, 0.25):
                xn = (np.arange(w)[None, :] + du - cx) / f
                yn = (np.arange(h)[:, None] + dv - cy) / f
                # World (left-camera) coordinates of the ray's hits on the two planes.
                Xb, Yb = xn * distance + shift, yn * distance
                inside = ((np.abs(Xb - offset[0]) <= box_size[0] / 2)
                          & (np.abs(Yb - offset[1]) <= box_size[1] / 2))
                Xg, Yg = xn * background + shift, yn * background
                t_box = texture(Xb, Yb, seed=1)
                t_bg = texture(Xg, Yg, seed=0)
                val = np.where(inside[..., None], t_box[..., None] * TINT,
                               t_bg[..., None] * GREY)
                acc += val / 4
        if noise > 0:
            acc = acc + rng.normal(0, noise, acc.shape)
        images.append(np.clip(np.rint(acc), 0, 255).astype(np.uint8))
    return images


def box_from_mask(mask):
    """`(x1, y1, x2, y2)` in corner-origin coordinates (YOLO's) of a boolean mask."""
    rows, cols = np.nonzero(mask)
    if rows.size == 0:
        raise ValueError("the colour mask is empty: no target found (give --bbox)")
    return float(cols.min()), float(rows.min()), float(cols.max() + 1), float(rows.max() + 1)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--scale", type=float, default=1.0, help="resolution scale of 640 x 480")
    ap.add_argument("--baseline", type=float, default=6.0, help="cm (S4: 60 mm)")
    ap.add_argument("--distance", type=float, default=80.0, help="target distance, cm")
    ap.add_argument("--size", type=lambda s: tuple(float(v) for v in s.split(",")),
                    default=(16.0, 12.0), help="target face width,height, cm")
    ap.add_argument("--offset", type=lambda s: tuple(float(v) for v in s.split(",")),
                    default=(2.0, -1.0), help="target centre x,y off the left optical axis, cm")
    ap.add_argument("--background", type=float, default=200.0, help="background plane, cm")
    ap.add_argument("--noise", type=float, default=2.0, help="image noise (grey levels)")
    ap.add_argument("--bbox", type=lambda s: tuple(float(v) for v in s.split(",")), default=None,
                    help="detector box x1,y1,x2,y2 (left image, corner origin); default: colour mask")
    ap.add_argument("--method", default="sad-census", help="diffcam.matching.disparity method")
    ap.add_argument("--max-disparity", type=int, default=None,
                    help="disparities searched (default: 2 x the background's, at least 16)")
    ap.add_argument("--margin", type=int, default=4, help="px kept between the roi and the box edge")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if not (args.scale > 0 and args.distance > 0 and args.background > args.distance):
        raise ValueError("need --scale > 0 and 0 < --distance < --background")
    import cv2

    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    w, h = round(FULL_SIZE[0] * args.scale), round(FULL_SIZE[1] * args.scale)
    f = FOCAL_PX * w / FULL_SIZE[0]
    B, z = args.baseline, args.distance
    left, right = render_pair(f=f, size=(w, h), baseline=B, distance=z, box_size=args.size,
                              offset=args.offset, background=args.background, noise=args.noise,
                              seed=args.seed)
    box = args.bbox if args.bbox is not None else box_from_mask(targets.hsv_mask(left))
    if len(box) != 4:
        raise ValueError(f"--bbox needs 4 numbers x1,y1,x2,y2, got {box}")
    meas = targets.bbox_measurements(np.asarray(box))  # OpenCV pixel-centre coordinates
    uc, vc = float(meas.u), float((meas.top + meas.bottom) / 2)
    side = int(min(box[2] - box[0], box[3] - box[1])) - 2 * args.margin
    if side < 3:
        raise ValueError(f"the box {box} is too small for a roi with margin {args.margin} px")
    D = args.max_disparity or max(16, int(2 * f * B / z) + 1)
    if D >= w:
        raise ValueError(f"max disparity {D} does not fit the {w} px image")
    disp = np.asarray(disparity(left, right, max_disparity=D, method=args.method,
                                roi=(round(uc), round(vc), side)), np.float64)
    vals = disp[np.isfinite(disp)]
    if vals.size == 0:
        raise ValueError("no valid disparity inside the roi")
    d_med = float(np.median(vals))
    s_d = float(1.4826 * np.median(np.abs(vals - d_med)))
    z_est = float(depth_from_disparity(d_med, f, B))
    sigma = float(depth_sigma(d_med, f, B, s_d))
    row = dict(true_distance_cm=z, distance_cm=z_est, error_cm=z_est - z,
               rel_error_pct=100 * abs(z_est - z) / z, sigma_cm=sigma, disparity_px=d_med,
               true_disparity_px=f * B / z, disparity_sigma_px=s_d, valid_px=int(vals.size),
               roi_side_px=side, box_x1=box[0], box_y1=box[1], box_x2=box[2], box_y2=box[3],
               box_source="argument" if args.bbox is not None else "colour mask",
               focal_px=f, baseline_cm=B, width=w, height=h, method=args.method)
    write_csv(out / "s4_pipeline.csv", [row])

    ann = left.copy()
    th = max(1, round(w / 320))
    cv2.rectangle(ann, (round(box[0]), round(box[1])), (round(box[2]) - 1, round(box[3]) - 1),
                  (0, 0, 255), th)
    x0, y0 = round(uc) - side // 2, round(vc) - side // 2
    cv2.rectangle(ann, (x0, y0), (x0 + side - 1, y0 + side - 1), (255, 255, 0), 1)
    fs = 0.5 * w / 320
    cv2.putText(ann, f"z = {z_est:.1f} +- {sigma:.1f} cm", (round(box[0]), max(12, round(box[1]) - 4)),
                cv2.FONT_HERSHEY_SIMPLEX, fs, (0, 0, 255), max(1, round(fs * 2)), cv2.LINE_AA)
    cv2.imwrite(str(out / "s4_annotated.png"), ann)
    lines = [f"# S4 box ranging: {w} x {h} px, f = {f:.1f} px, B = {B} cm, {args.method}", "",
             markdown_table(["true (cm)", "estimate (cm)", "error %", "sigma (cm)", "disparity (px)",
                             "true disparity (px)", "box from"],
                            [[z, z_est, row["rel_error_pct"], sigma, d_med, f * B / z,
                              row["box_source"]]]),
             "", "S4 reports a relative error within 1 % at 0.5 m or less (Table 3)."]
    (out / "s4_pipeline.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return row


if __name__ == "__main__":
    main()
