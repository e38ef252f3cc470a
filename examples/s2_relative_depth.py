"""S2's monocular relative-depth ranging on synthetic images: the quadratic conversion at 5-15 cm.

S2 (monocular SCARA picking) puts a 720p webcam 35 cm above the table, corrects the perspective
from four points at the edge of the work area (cv2.warpPerspective), runs MiDaS-small on the
corrected frame, normalises the depth map to [1, 10] (cv2.normalize), reads it at the tracked
object's centre, smooths the reading over frames with a moving average, and converts it to a
distance with S2 eq 3, `Y = (c0 + c1 X + c2 X^2) h` (h = 35 cm), fitted by least squares on six
calibration images. The object's height is 35 cm minus that distance; S2 reports max / min / RMSE
errors of that height for objects 15, 13, 10 and 5 cm tall (Table 3: RMSE 0.46-0.64 cm).

This script runs the same chain on rendered scenes:

- Camera: S2's 1280 x 720 webcam at 35 cm (`--scale` renders it smaller). S2 gives no lens data;
  a 90 deg diagonal field of view (a wide-angle webcam: S2 mentions its "fisheye" look) and a
  small tilt off vertical (`--tilt`) are assumptions, without lens distortion.
- Scene: cylinders of radius 1.5 cm with a green top (S2's circular test objects) on the table, and
  the SCARA forearm parked across the edge of the view at 24-25 cm. Min-max normalisation needs a
  near and a far surface that stay in view: with the object alone, the object would always
  normalise to 10. Here the arm is the near one and the table the far one.
- Perspective correction: the four work-area corners (projected, plus `--click-noise` px of
  clicking error) give `diffcam.mono.perspective_transform`; `warp_perspective` rectifies the
  colour image and the true inverse depth to a top-down `--px-per-cm` view.
- MiDaS stand-in: MiDaS predicts *relative inverse depth*, defined only up to an unknown scale and
  shift that change from frame to frame. Each frame's map is `s_k (1/z + e) + t_k` with random
  `s_k > 0`, `t_k`, `z` the true z-depth, and `e` = a static error field (`--bias`, per scene: the
  network's error on that image) plus a per-frame one (`--noise`: flicker), both smooth random
  fields with a standard deviation given as a fraction of the scene's inverse-depth span.
  The default noise levels are chosen to give errors of the size S2 reports; they are not
  measured MiDaS statistics.
- Read-out: green-top segmentation (`diffcam.targets.hsv_mask`) gives the object's centre; the
  normalised map is sampled there bilinearly (S2 interpolates MiDaS' output to the frame); the
  readings of `--frames` frames go through `diffcam.filters.moving_average(window)` and the last
  filtered value is the trial's X.
- Conversion: `fitting.fit_depth_curve(X, d, model="relative-quadratic", height=35)` (S2 eq 3) and
  the MiDaS-native alignment `model="scale-shift"` (`1/d = s X + t`, Ranftl et al.), fitted on six
  calibration scenes (the object at the work-area centre, at S2 Algorithm 1's distances 21, 23, 26,
  31 cm plus 20 and 28 cm), tested on 10 placements per height on a 3 x 3 grid (`--spread`) plus
  the centre.

Because normalisation maps inverse depth affinely onto X, `1/d = s X + t` is exact for noise-free
data with an untilted camera (the test checks that to ~1e-10 cm); S2's quadratic in X is an
approximation of that hyperbola (model error below 0.1 cm over 20-31 cm).

Writes `s2_trials.csv` (every scene), `s2_summary.csv` and `s2_summary.md` (max / min / RMSE of the
height error per height and model beside S2's Table 3) and, with matplotlib, `s2_errors.png`.
"""

from __future__ import annotations

import argparse
import csv
import math
import pathlib
import sys

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from _render import render_tabletop, smooth_field  # noqa: E402

from diffcam import filters, mono, targets  # noqa: E402
from diffcam.projection import project_points  # noqa: E402
from diffcam.rotation import rodrigues  # noqa: E402
from fitting.depth_curve import fit_depth_curve  # noqa: E402

CAMERA_HEIGHT = 35.0  # cm (S2 sec 2.2.2)
WORK_CENTRE = (12.5, 12.5)  # cm: the middle of S2's 5-20 cm placement grid (Table 5)
RADIUS = 1.5  # cm
AREA_HALF = 14.0  # cm: the rectified area around the camera's foot (tall tops appear far out)
ARM = (WORK_CENTRE[0] - 8.0, WORK_CENTRE[0] + 8.0, WORK_CENTRE[1] - 3.9, WORK_CENTRE[1] - 3.3,
       24.0, 25.0)  # the parked forearm: a bar 24-25 cm above the table
CAL_DISTANCES = (20.0, 21.0, 23.0, 26.0, 28.0, 31.0)  # S2 Algorithm 1: 21, 23, 26, 31 (+ 20, 28)
TEST_HEIGHTS = (15.0, 13.0, 10.0, 5.0)  # S2 Tables 2-3
# S2 Table 3, monocular: (max, min, RMSE) in cm.
S2_TABLE3 = {15.0: (0.888, 0.022, 0.4600), 13.0: (1.087, 0.054, 0.5407),
             10.0: (0.978, 0.124, 0.6430), 5.0: (0.805, 0.104, 0.5179)}
# S2 Table 2, monocular errors (cm); the 11th "15 cm" row (estimate 13.133) belongs to 13 cm.
S2_TABLE2 = {
    15.0: (0.191, 0.146, 0.240, 0.357, 0.566, 0.888, 0.022, 0.775, 0.393, 0.094),
    13.0: (0.133, 0.484, 1.087, 0.224, 0.765, 0.389, 0.209, 0.031, 0.804, 0.114),
    10.0: (0.654, 0.666, 0.412, 0.688, 0.101, 0.838, 0.928, 0.263, 0.978, 0.145),
    5.0: (0.316, 0.755, 0.583, 0.086, 0.557, 0.782, 0.805, 0.077, 0.034, 0.298),
}
MODELS = {"quadratic": dict(model="relative-quadratic", height=CAMERA_HEIGHT),
          "scale-shift": dict(model="scale-shift")}


def camera(scale, fov_deg, tilt_deg):
    """S2's webcam looking down from 35 cm above the work-area centre, tilted about its x axis."""
    w, h = round(1280 * scale), round(720 * scale)
    f = float(_focal(math.radians(fov_deg), jnp.array([w, h], float)))
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    # Top-down: camera x = world X, camera y = -world Y, camera z = -world Z; then tilted about
    # the camera's x axis (the view centre moves by 35 cm * tan(tilt) along world Y).
    R_down = np.diag([1.0, -1.0, -1.0])
    R = np.asarray(_rodrigues(jnp.array([math.radians(tilt_deg), 0.0, 0.0]))) @ R_down
    C = np.array([WORK_CENTRE[0], WORK_CENTRE[1], CAMERA_HEIGHT])
    return K, R, C, (h, w)


def placements(spread, trials):
    grid = [(WORK_CENTRE[0] + i * spread, WORK_CENTRE[1] + j * spread)
            for j in (-1, 0, 1) for i in (-1, 0, 1)] + [WORK_CENTRE]
    return [grid[k % len(grid)] for k in range(trials)]


@jax.jit
def _readings(p, centre):
    """S2's per-frame read-out: normalise each `(T, h, w)` map to [1, 10] (cv2.normalize,
    NORM_MINMAX) and sample it bilinearly at `centre = (u, v)`."""
    lo = jnp.min(p, axis=(1, 2))
    hi = jnp.max(p, axis=(1, 2))
    at = jax.vmap(lambda m: jax.scipy.ndimage.map_coordinates(m, [centre[1:2], centre[0:1]],
                                                              order=1)[0])(p)
    return 1.0 + 9.0 * (at - lo) / (hi - lo)


# Jitted once at module level: every scene has the same shapes, so each compiles once per run (and
# once per process when the tests call main() repeatedly).
_warp = jax.jit(mono.warp_perspective, static_argnames=("dsize",))
_perspective = jax.jit(mono.perspective_transform)
_moving_average = jax.jit(filters.moving_average, static_argnames=("window",))
_focal = jax.jit(mono.focal_px_from_fov)
_rodrigues = jax.jit(rodrigues)


def run_scene(obj, args, cam, H, dsize, rng):
    """Render one placement, run S2's chain over `args.frames` frames: `(X_filtered, X_raw_last)`."""
    K, R, C, size = cam
    img, z = render_tabletop(K=K, R=R, center=C, size=size, cylinders=[obj], boxes=[ARM])
    stack = np.concatenate([img.astype(np.float64), 1.0 / z[..., None]], axis=-1)
    rect = np.asarray(_warp(jnp.asarray(stack), jnp.asarray(H), dsize))
    colour, q = np.clip(np.rint(rect[..., :3]), 0, 255).astype(np.uint8), rect[..., 3]
    mask = targets.hsv_mask(colour)
    if mask.sum() < 5:
        raise ValueError(f"object at {obj[:2]} is not visible in the rectified view")
    rows, cols = np.nonzero(mask)
    centre = jnp.array([cols.mean(), rows.mean()])  # centre of mass (S2: cv2.moments)
    span = q.max() - q.min()
    ppc = args.px_per_cm
    static = args.bias * span * smooth_field(q.shape, ppc, rng)
    frames = []
    for _ in range(args.frames):
        flicker = args.noise * span * smooth_field(q.shape, ppc, rng) if args.noise > 0 else 0.0
        s_k, t_k = math.exp(rng.normal(0, 0.3)), rng.normal(0, 2.0)  # MiDaS' unknown scale, shift
        frames.append(s_k * (q + static + flicker) + t_k)
    x = _readings(jnp.asarray(np.stack(frames)), centre)
    xf = _moving_average(x, window=args.window)
    return float(xf[-1]), float(x[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--scale", type=float, default=1.0, help="resolution scale of the 1280 x 720 "
                    "webcam (0.25 for a quick run)")
    ap.add_argument("--fov", type=float, default=90.0, help="diagonal FOV, degrees (assumed)")
    ap.add_argument("--tilt", type=float, default=3.0, help="camera tilt off vertical, degrees")
    ap.add_argument("--px-per-cm", type=float, default=6.0, help="resolution of the rectified view")
    ap.add_argument("--frames", type=int, default=15, help="frames per scene (30 fps)")
    ap.add_argument("--window", type=int, default=10, help="moving-average window (frames)")
    ap.add_argument("--trials", type=int, default=10, help="placements per test height")
    ap.add_argument("--spread", type=float, default=5.0, help="grid spacing of the placements, cm")
    ap.add_argument("--noise", type=float, default=0.02,
                    help="per-frame error, fraction of the inverse-depth span")
    ap.add_argument("--bias", type=float, default=0.01,
                    help="static per-scene error, fraction of the inverse-depth span")
    ap.add_argument("--click-noise", type=float, default=0.5, help="error of the 4 clicked points, px")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-plot", action="store_true", help="skip the plot")
    args = ap.parse_args(argv)
    if args.window < 1 or args.frames < args.window:
        raise ValueError("need 1 <= --window <= --frames")
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(args.seed)

    # Perspective correction from the four corners of the work area, as the user clicks them.
    cam = K, R, C, (h, w) = camera(args.scale, args.fov, args.tilt)
    x0, x1 = WORK_CENTRE[0] - AREA_HALF, WORK_CENTRE[0] + AREA_HALF
    y0, y1 = WORK_CENTRE[1] - AREA_HALF, WORK_CENTRE[1] + AREA_HALF
    corners = np.array([[x0, y1, 0], [x1, y1, 0], [x1, y0, 0], [x0, y0, 0]])
    src = np.asarray(project_points(corners, R, -R @ C, K))
    if not (np.all(src > 0.5) and np.all(src < [w - 1.5, h - 1.5])):
        raise ValueError(f"the work area leaves the {w} x {h} image; lower --tilt or widen --fov")
    src = src + rng.normal(0, args.click_noise, src.shape) if args.click_noise > 0 else src
    side = round(2 * AREA_HALF * args.px_per_cm)
    dst = np.array([[-0.5, -0.5], [side - 0.5, -0.5], [side - 0.5, side - 0.5], [-0.5, side - 0.5]])
    Hm = _perspective(jnp.asarray(src), jnp.asarray(dst))

    rows = []
    for d in CAL_DISTANCES:
        obj = (*WORK_CENTRE, RADIUS, CAMERA_HEIGHT - d)
        xf, xr = run_scene(obj, args, cam, Hm, (side, side), rng)
        rows.append(dict(phase="calibration", height_cm=CAMERA_HEIGHT - d, distance_cm=d,
                         x_cm=obj[0], y_cm=obj[1], X=xf, X_last_frame=xr))
    for hgt in TEST_HEIGHTS:
        for px, py in placements(args.spread, args.trials):
            xf, xr = run_scene((px, py, RADIUS, hgt), args, cam, Hm, (side, side), rng)
            rows.append(dict(phase="test", height_cm=hgt, distance_cm=CAMERA_HEIGHT - hgt,
                             x_cm=px, y_cm=py, X=xf, X_last_frame=xr))

    cal = [r for r in rows if r["phase"] == "calibration"]
    Xc, dc = np.array([r["X"] for r in cal]), np.array([r["distance_cm"] for r in cal])
    curves = {n: fit_depth_curve(Xc, dc, **kw) for n, kw in MODELS.items()}
    X = np.array([r["X"] for r in rows])
    Xl = np.array([r["X_last_frame"] for r in rows])
    for n, c in curves.items():
        est, est_l = CAMERA_HEIGHT - np.asarray(c(X)), CAMERA_HEIGHT - np.asarray(c(Xl))
        for r, e, el in zip(rows, est, est_l):
            r[f"height_{n}_cm"] = float(e)
            r[f"error_{n}_cm"] = abs(float(e) - r["height_cm"])
            r[f"error_{n}_unfiltered_cm"] = abs(float(el) - r["height_cm"])
    with open(out / "s2_trials.csv", "w", newline="") as fh:
        wr = csv.DictWriter(fh, fieldnames=list(rows[0]))
        wr.writeheader()
        wr.writerows(rows)

    summary = []
    for hgt in TEST_HEIGHTS:
        sel = [r for r in rows if r["phase"] == "test" and r["height_cm"] == hgt]
        t2 = np.array(S2_TABLE2[hgt])
        for n in MODELS:
            e = np.array([r[f"error_{n}_cm"] for r in sel])
            eu = np.array([r[f"error_{n}_unfiltered_cm"] for r in sel])
            summary.append(dict(
                height_cm=hgt, model=n, n=len(sel),
                mean_estimate_cm=float(np.mean([r[f"height_{n}_cm"] for r in sel])),
                max_error_cm=float(e.max()), min_error_cm=float(e.min()),
                rmse_cm=float(np.sqrt(np.mean(e**2))),
                rmse_unfiltered_cm=float(np.sqrt(np.mean(eu**2))),
                s2_table3_max_cm=S2_TABLE3[hgt][0], s2_table3_min_cm=S2_TABLE3[hgt][1],
                s2_table3_rmse_cm=S2_TABLE3[hgt][2], s2_table2_min_cm=float(t2.min()),
                s2_table2_rmse_cm=float(np.sqrt(np.mean(t2**2)))))
    with open(out / "s2_summary.csv", "w", newline="") as fh:
        wr = csv.DictWriter(fh, fieldnames=list(summary[0]))
        wr.writeheader()
        wr.writerows(summary)

    lines = ["# S2 relative-depth ranging (synthetic)", "",
             f"Camera {w} x {h} px, f = {K[0, 0]:.1f} px ({args.fov:g} deg diagonal, assumed), "
             f"{CAMERA_HEIGHT:g} cm above the table, tilt {args.tilt:g} deg; rectified view "
             f"{side} x {side} px ({args.px_per_cm:g} px/cm). MiDaS stand-in: static error "
             f"{args.bias:g}, per-frame error {args.noise:g} (fractions of the inverse-depth span); "
             f"moving average of {args.window} over {args.frames} frames.", "",
             "Calibration (six scenes, object at the work-area centre):", ""]
    for n, c in curves.items():
        lines.append(f"- {n}: coefficients {np.array2string(c.coefficients(), precision=6)}, "
                     f"calibration RMSE {float(c.rmse):.3g} cm")
    lines += ["", "Height error |estimate - truth| (cm) over the test placements; S2 = Table 3 "
              "(monocular).", "",
              "| height (cm) | model | n | mean estimate | max | min | RMSE | RMSE unfiltered "
              "| S2 max | S2 min | S2 RMSE |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in summary:
        lines.append(f"| {s['height_cm']:g} | {s['model']} | {s['n']} | "
                     f"{s['mean_estimate_cm']:.3f} | {s['max_error_cm']:.3f} | "
                     f"{s['min_error_cm']:.3f} | {s['rmse_cm']:.3f} | "
                     f"{s['rmse_unfiltered_cm']:.3f} | {s['s2_table3_max_cm']:.3f} | "
                     f"{s['s2_table3_min_cm']:.3f} | {s['s2_table3_rmse_cm']:.4f} |")
    lines += ["", "S2's Table 3 minimum errors at 13, 10 and 5 cm (0.054, 0.124, 0.104) are the "
              "stereo column's; its Table 2 gives 0.031, 0.101 and 0.034. Its RMSEs agree with "
              "Table 2."]
    (out / "s2_summary.md").write_text("\n".join(lines) + "\n")
    if not args.no_plot:
        _plot(rows, curves, out / "s2_errors.png")
    print("\n".join(lines))


def _plot(rows, curves, path):
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: no plot (pip install diffcam[plot])")
        return
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(11, 4))
    for phase, mk in (("calibration", "o"), ("test", ".")):
        sel = [r for r in rows if r["phase"] == phase]
        a0.plot([r["X"] for r in sel], [r["distance_cm"] for r in sel], mk, color="0.3",
                label=phase)
    X = np.array([r["X"] for r in rows])
    xs = np.linspace(X.min() - 0.1, X.max() + 0.1, 200)
    for n, c in curves.items():
        a0.plot(xs, np.asarray(c(xs)), label=n)
    a0.set_xlabel("normalised relative depth X")
    a0.set_ylabel("distance to camera (cm)")
    a0.legend()
    for k, n in enumerate(curves):
        for hgt in TEST_HEIGHTS:
            e = [r[f"error_{n}_cm"] for r in rows if r["phase"] == "test" and r["height_cm"] == hgt]
            a1.plot(np.full(len(e), hgt + 0.3 * (k - 0.5)), e, ".", color=f"C{k}",
                    label=n if hgt == TEST_HEIGHTS[0] else None)
    a1.plot(list(S2_TABLE3), [v[2] for v in S2_TABLE3.values()], "k_", ms=20, mew=2,
            label="S2 RMSE (Table 3)")
    a1.set_xlabel("object height (cm)")
    a1.set_ylabel("|height error| (cm)")
    a1.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
