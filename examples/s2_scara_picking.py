"""S2's pick test, simulated: a SCARA arm picks objects at 5, 10 and 15 cm, located by mono or stereo.

Set-up (S2 sec 2): the 3-DOF SCARA of S2 Table 1 (prismatic `d1`, revolute `theta2`, `theta3`, all
twists zero; `diffcam.kinematics.scara_forward` / `scara_inverse`), its base at the origin, z up.
S2 does not print its link lengths: `--links 15,15` cm (assumed) reaches S2's 5-20 cm placement grid
(Table 5). The objects' tops are the targets: Table 5's 3 x 3 grid of (x, y) at heights z = 5, 10,
15 cm, each placement repeated `--repeats` times with fresh noise.

Cameras: S2's 720p webcam 35 cm above the work-area centre (12.5, 12.5), looking straight down; S2
gives no lens data, a 90 deg diagonal field of view is assumed, no distortion. The camera-to-object
distance is `d = 35 - z`.

(a) Monocular, S2's chain without the image (see `s2_relative_depth.py` for the rendered one). A
    MiDaS-like reading: **simulated, not a network** -- affine in inverse depth, normalised to
    [1, 10] between a near (19 cm, the parked arm) and a far (35 cm, the table) surface,
    `X = 1 + 9 (1/d - 1/35) / (1/19 - 1/35)`, plus a static per-trial error (`--bias`) and a
    per-frame one (`--noise`), both Gaussian with standard deviations given as fractions of the
    [1, 10] span. `--frames` readings go through `diffcam.filters.moving_average(--window)`; the
    last filtered value is converted to a distance by `fitting.fit_depth_curve(model=
    "relative-quadratic", height=35)` (S2 eq 3), calibrated on the same chain at the known
    distances 20, 21, 23, 26, 28, 31 cm (S2 Algorithm 1 uses 21, 23, 26, 31). x, y: the object's
    pixel centroid (with `--centroid-noise` px) back-projected at that distance.
(b) Stereo: two such cameras `--baseline` apart along x; the object is projected into both
    (`diffcam.project_points`), `--stereo-noise` px of Gaussian noise is added to each coordinate
    (S2's MIL-tracker centroid), and the pair is triangulated (`diffcam.stereo.triangulate_points`,
    DLT with the two projection matrices in the base frame).

Picking: `q = scara_inverse(p_est)` (elbow +1), the gripper at `FK(q)` (the same link lengths: the
controller's model is the arm), gripper error `|FK(q) - p_true|` (S2's Table 5 formula). When the
estimate is reachable, FK o IK is exact and the gripper error equals the 3-D estimation error.

The default noise levels are chosen so that the errors come out near S2's sizes; they are not
measured MiDaS or tracker statistics. Stereo depth noise is `d^2 sqrt(2) sigma_px / (f B)` to first
order (the table prints this prediction).

Writes `s2_picking_trials.csv` (every trial), `s2_picking_table.csv` and `s2_picking_table.md`
(per height and method: max / min / RMSE of the height error, mean / max gripper error, beside S2's
Table 3 and Table 6) into `--out`.
"""

from __future__ import annotations

import argparse
import math
import pathlib
import sys

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from _systems import markdown_table, write_csv  # noqa: E402

from diffcam import filters, mono  # noqa: E402
from diffcam.kinematics import scara_forward, scara_inverse  # noqa: E402
from diffcam.projection import project_points  # noqa: E402
from diffcam.stereo import triangulate_points  # noqa: E402
from fitting.depth_curve import fit_depth_curve  # noqa: E402

CAMERA_HEIGHT = 35.0  # cm (S2 sec 2.2.2)
WORK_CENTRE = (12.5, 12.5)  # cm: the middle of S2 Table 5's 5-20 cm grid
GRID = (5.0, 12.5, 20.0)  # cm: S2 Table 5's x and y values
HEIGHTS = (5.0, 10.0, 15.0)  # cm: S2 Table 5 / 6
NEAR, FAR = 19.0, 35.0  # cm: the surfaces that fix MiDaS' min-max normalisation (arm, table)
CAL_DISTANCES = (20.0, 21.0, 23.0, 26.0, 28.0, 31.0)
IMAGE_SIZE = (1280, 720)
# Camera axes for a top-down view: x_cam = X, y_cam = -Y, z_cam = -Z (a half turn about x).
R_DOWN = np.diag([1.0, -1.0, -1.0])
# S2 Table 3 (max, min, RMSE in cm), monocular and stereo; Table 6 gripper (min, max, mean).
S2_TABLE3 = {"mono": {15.0: (0.888, 0.022, 0.4600), 13.0: (1.087, 0.054, 0.5407),
                      10.0: (0.978, 0.124, 0.6430), 5.0: (0.805, 0.104, 0.5179)},
             "stereo": {15.0: (0.831, 0.079, 0.4925), 13.0: (1.012, 0.054, 0.6189),
                        10.0: (1.019, 0.124, 0.6607), 5.0: (1.109, 0.104, 0.6577)}}
S2_TABLE6 = {5.0: (0.1759, 0.8675, 0.5378), 10.0: (0.1563, 1.0651, 0.6782),
             15.0: (0.1253, 0.9907, 0.4798)}


def camera_matrix(fov_deg):
    w, h = IMAGE_SIZE
    f = float(mono.focal_px_from_fov(math.radians(fov_deg), jnp.array([w, h], float)))
    return np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])


def projection_matrix(K, C):
    """`K [R | -R C]` of a top-down camera centred at `C` (base frame)."""
    return K @ np.hstack([R_DOWN, (-R_DOWN @ C)[:, None]])


def normalised_reading(d):
    """The noise-free normalised relative depth of a surface at distance `d` (cm)."""
    return 1.0 + 9.0 * (1.0 / d - 1.0 / FAR) / (1.0 / NEAR - 1.0 / FAR)


@jax.jit
def _project(P, R, t, K):
    return project_points(P, R, t, K)


@jax.jit
def _triangulate(P1, P2, x1, x2):
    return triangulate_points(P1, P2, x1, x2)


def _ma_last_impl(readings, window):
    return jax.vmap(lambda r: filters.moving_average(r, window)[-1])(readings)


_ma_last = jax.jit(_ma_last_impl, static_argnums=1)


def _moving_last(readings, window):
    """Last moving-average output of each trial's reading stream, `(n, T) -> (n,)`."""
    return np.asarray(_ma_last(jnp.asarray(readings), window))


@jax.jit
def _pick(p_est, p_true, L2, L3):
    q, ok = scara_inverse(p_est, L2, L3, elbow=1)
    grip = scara_forward(q, L2, L3)[..., :3, 3]
    return q, ok, grip, jnp.linalg.norm(grip - p_true, axis=-1)


def mono_readings(d, args, rng):
    """`(n, frames)` simulated MiDaS readings for true distances `d` `(n,)`."""
    n = d.shape[0]
    static = args.bias * 9.0 * rng.normal(size=(n, 1))
    flicker = args.noise * 9.0 * rng.normal(size=(n, args.frames))
    return normalised_reading(d)[:, None] + static + flicker


def placements(repeats):
    pts = [(x, y, z) for z in HEIGHTS for y in GRID for x in GRID]
    return np.array([p for p in pts for _ in range(repeats)])


def run(args):
    rng = np.random.default_rng(args.seed)
    L2, L3 = args.links
    K = camera_matrix(args.fov)
    f = K[0, 0]
    C = np.array([*WORK_CENTRE, CAMERA_HEIGHT])
    P_true = placements(args.repeats)
    n = P_true.shape[0]

    # (a) monocular: calibrate the conversion on known distances, then measure.
    d_cal = np.repeat(np.array(CAL_DISTANCES), args.cal_repeats)
    x_cal = _moving_last(mono_readings(d_cal, args, rng), args.window)
    curve = fit_depth_curve(jnp.asarray(x_cal), jnp.asarray(d_cal), model="relative-quadratic",
                            height=CAMERA_HEIGHT)
    d_true = CAMERA_HEIGHT - P_true[:, 2]
    x_meas = _moving_last(mono_readings(d_true, args, rng), args.window)
    d_mono = np.asarray(curve(jnp.asarray(x_meas)))
    px = np.asarray(_project(jnp.asarray(P_true), jnp.asarray(R_DOWN), jnp.asarray(-R_DOWN @ C),
                             jnp.asarray(K)))
    px_noisy = px + args.centroid_noise * rng.normal(size=px.shape)
    rays = np.linalg.solve(K, np.hstack([px_noisy, np.ones((n, 1))]).T).T  # unit z in the camera
    P_mono = C + (d_mono[:, None] * rays) @ R_DOWN  # rows: X = C + R^T X_cam

    # (b) stereo: left camera at -B/2, right at +B/2 along x.
    CL, CR = C - [args.baseline / 2, 0, 0], C + [args.baseline / 2, 0, 0]
    PL, PR = projection_matrix(K, CL), projection_matrix(K, CR)
    left = np.asarray(_project(jnp.asarray(P_true), jnp.asarray(R_DOWN),
                               jnp.asarray(-R_DOWN @ CL), jnp.asarray(K)))
    right = np.asarray(_project(jnp.asarray(P_true), jnp.asarray(R_DOWN),
                                jnp.asarray(-R_DOWN @ CR), jnp.asarray(K)))
    left = left + args.stereo_noise * rng.normal(size=left.shape)
    right = right + args.stereo_noise * rng.normal(size=right.shape)
    P_stereo = np.asarray(_triangulate(jnp.asarray(PL), jnp.asarray(PR), jnp.asarray(left),
                                       jnp.asarray(right)))

    rows = []
    for method, P_est in (("mono", P_mono), ("stereo", P_stereo)):
        q, ok, grip, err = (np.asarray(v) for v in _pick(jnp.asarray(P_est), jnp.asarray(P_true),
                                                         L2, L3))
        for i in range(n):
            rows.append(dict(method=method, x_cm=P_true[i, 0], y_cm=P_true[i, 1],
                             z_cm=P_true[i, 2], est_x_cm=float(P_est[i, 0]),
                             est_y_cm=float(P_est[i, 1]), est_z_cm=float(P_est[i, 2]),
                             height_error_cm=float(abs(P_est[i, 2] - P_true[i, 2])),
                             position_error_cm=float(np.linalg.norm(P_est[i] - P_true[i])),
                             d1_cm=float(q[i, 0]), theta2_rad=float(q[i, 1]),
                             theta3_rad=float(q[i, 2]), reachable=int(ok[i]),
                             grip_x_cm=float(grip[i, 0]), grip_y_cm=float(grip[i, 1]),
                             grip_z_cm=float(grip[i, 2]), gripper_error_cm=float(err[i])))
    return rows, dict(curve=curve, f=f, x_cal=x_cal, d_cal=d_cal)


def summarise(rows, args, f):
    table = []
    for method in ("mono", "stereo"):
        for z in HEIGHTS:
            sel = [r for r in rows if r["method"] == method and r["z_cm"] == z]
            e = np.array([r["height_error_cm"] for r in sel])
            g = np.array([r["gripper_error_cm"] for r in sel])
            d = CAMERA_HEIGHT - z
            s2 = S2_TABLE3[method][z]
            row = dict(method=method, height_cm=z, distance_cm=d, trials=len(sel),
                       error_max_cm=float(e.max()), error_min_cm=float(e.min()),
                       rmse_cm=float(np.sqrt(np.mean(e ** 2))),
                       gripper_mean_cm=float(g.mean()), gripper_max_cm=float(g.max()),
                       unreachable=sum(1 - r["reachable"] for r in sel),
                       s2_error_max_cm=s2[0], s2_error_min_cm=s2[1], s2_rmse_cm=s2[2],
                       s2_gripper_mean_cm=S2_TABLE6[z][2] if method == "mono" else float("nan"))
            # First-order stereo depth noise: sigma_z = d^2 sqrt(2) sigma_px / (f B).
            row["predicted_sigma_cm"] = (d * d * math.sqrt(2) * args.stereo_noise
                                         / (f * args.baseline) if method == "stereo"
                                         else float("nan"))
            table.append(row)
    return table


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--links", type=lambda s: tuple(float(v) for v in s.split(",")),
                    default=(15.0, 15.0), help="L2,L3 in cm (assumed; S2 prints no values)")
    ap.add_argument("--repeats", type=int, default=2, help="trials per placement (9 placements)")
    ap.add_argument("--fov", type=float, default=90.0, help="diagonal FOV, degrees (assumed)")
    ap.add_argument("--frames", type=int, default=15, help="MiDaS frames per trial")
    ap.add_argument("--window", type=int, default=10, help="moving-average window (frames)")
    ap.add_argument("--noise", type=float, default=0.05,
                    help="per-frame MiDaS error, fraction of the normalised span")
    ap.add_argument("--bias", type=float, default=0.025,
                    help="static per-trial MiDaS error, fraction of the normalised span")
    ap.add_argument("--cal-repeats", type=int, default=2, help="readings per calibration distance")
    ap.add_argument("--centroid-noise", type=float, default=1.0,
                    help="monocular centroid noise, px per coordinate")
    ap.add_argument("--baseline", type=float, default=6.0, help="stereo baseline, cm (assumed)")
    ap.add_argument("--stereo-noise", type=float, default=2.5,
                    help="stereo centroid noise, px per coordinate and camera")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if len(args.links) != 2 or min(args.links) <= 0:
        raise ValueError(f"--links must be two positive lengths L2,L3, got {args.links}")
    if args.window < 1 or args.frames < args.window:
        raise ValueError("need 1 <= --window <= --frames")
    if args.repeats < 1:
        raise ValueError("--repeats must be at least 1")
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows, info = run(args)
    table = summarise(rows, args, info["f"])
    write_csv(out / "s2_picking_trials.csv", rows)
    write_csv(out / "s2_picking_table.csv", table)
    c = info["curve"].coefficients()
    lines = [f"# S2 picking (simulated): SCARA L2 = {args.links[0]} cm, L3 = {args.links[1]} cm", "",
             f"Mono: simulated MiDaS (affine in inverse depth), noise {args.noise} / bias "
             f"{args.bias} of the span, moving average {args.window} of {args.frames} frames, S2 eq 3 "
             f"fit c = ({c[0]:.4g}, {c[1]:.4g}, {c[2]:.4g}), calibration RMSE "
             f"{float(info['curve'].rmse):.3g} cm. Stereo: baseline {args.baseline} cm, "
             f"{args.stereo_noise} px noise, f = {info['f']:.1f} px.", ""]
    lines.append(markdown_table(
        ["method", "height (cm)", "max (cm)", "min (cm)", "RMSE (cm)", "S2 max / min / RMSE",
         "gripper mean (cm)", "S2 gripper mean", "predicted sigma_z"],
        [[r["method"], r["height_cm"], r["error_max_cm"], r["error_min_cm"], r["rmse_cm"],
          f"{r['s2_error_max_cm']} / {r['s2_error_min_cm']} / {r['s2_rmse_cm']}",
          r["gripper_mean_cm"],
          "-" if math.isnan(r["s2_gripper_mean_cm"]) else r["s2_gripper_mean_cm"],
          "-" if math.isnan(r["predicted_sigma_cm"]) else r["predicted_sigma_cm"]]
         for r in table]))
    lines += ["", "S2 reports RMSE 0.46-0.64 cm (mono; Table 3 at 15, 13, 10, 5 cm) and gripper errors "
              "0.48-0.68 cm on average (Table 6, mono)."]
    (out / "s2_picking_table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return dict(table=table, trials=rows)


if __name__ == "__main__":
    main()
