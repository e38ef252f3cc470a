"""S1's disparity -> distance calibration curve on synthetic stereo images.

S1's camera (fx = 236.44, fy = 234.87, principal point (151.7, 121.1), 320 x 240 px) with a 6 cm
baseline looks at a textured fronto-parallel plane from 1 to 120 cm in 1 cm steps, 10 noisy image
pairs each (S1 sec 4.1). Disparity is measured in the image centre by SAD block matching with
parabolic sub-pixel refinement, reported in 1/16 px like SGBM; close distances fall outside the
128 px search range (S1's blind region, z < fB / 126) and are dropped. Linear, degree-7
polynomial (S1 eq 11) and inverse (`a / (d - d0) + c`) models are fitted on even samples and
tested on odd samples.

Writes `s1_errors.csv` (relative error by distance and model), `s1_summary.md` (fit parameters,
cross-validation) and, with matplotlib, `s1_curve.png` into `--out`.
"""

from __future__ import annotations

import argparse
import csv
import pathlib
import sys

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from _render import block_match_disparity, render_stereo_plane  # noqa: E402

from fitting.depth_curve import cross_validate, fit_depth_curve  # noqa: E402

SPECS = {"linear": dict(model="poly", degree=1), "poly7": dict(model="poly", degree=7),
         "inverse": dict(model="inverse")}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--step", type=float, default=1.0, help="distance step (cm)")
    ap.add_argument("--samples", type=int, default=10, help="image pairs per distance")
    ap.add_argument("--baseline", type=float, default=6.0, help="cm (S1: 4.2 to 17)")
    ap.add_argument("--noise", type=float, default=3.0, help="image noise (grey levels)")
    args = ap.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    fx, fy, cx, cy = 236.44, 234.87, 151.69, 121.06
    dist, disp, rep = [], [], []
    max_disp = 128
    for z in np.arange(1.0, 120.0 + 1e-9, args.step):
        if fx * args.baseline / z > max_disp - 2:
            continue  # S1's blind region: the disparity is beyond the search range
        for k in range(args.samples):
            L, R = render_stereo_plane(depth=z, baseline=args.baseline, fx=fx, fy=fy, cx=cx, cy=cy,
                                       size=(240, 320), noise=args.noise, seed=k,
                                       tex_seed=int(z * 7) % 97, rows=(110, 133))
            d = block_match_disparity(L, R, center=(121, 240), max_disp=max_disp)
            if np.isfinite(d):
                dist.append(z)
                disp.append(d)
                rep.append(k)
    dist, disp, rep = np.array(dist), np.array(disp), np.array(rep)
    train, test = rep % 2 == 0, rep % 2 == 1
    # Test samples get zero weight rather than being cut out: the fits keep the full length, the
    # one cross_validate uses below, so each model compiles once.
    curves = {n: fit_depth_curve(disp, dist, weights=train.astype(np.float64), **kw)
              for n, kw in SPECS.items()}
    rows = []
    for z in np.unique(dist[test]):
        sel = test & (dist == z)
        row = {"distance_cm": z, "n": int(sel.sum()), "disparity_px": float(disp[sel].mean())}
        for n, c in curves.items():
            e = np.abs(np.asarray(c(disp[sel])) - z) / z
            row[f"{n}_rel_error_pct"] = 100 * float(e.mean())
        row["inverse_sigma_cm"] = float(np.mean(curves["inverse"].predict_sigma(disp[sel])))
        rows.append(row)
    with open(out / "s1_errors.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    cv = cross_validate(disp, dist, SPECS, folds=5, groups=dist)
    lines = ["# S1 disparity calibration (synthetic)", "",
             f"{dist.size} samples with a valid disparity, {dist.min():g}-{dist.max():g} cm; "
             f"baseline {args.baseline} cm, fB = {fx * args.baseline:.1f} px cm", "",
             "| model | train RMSE (cm) | 5-fold CV RMSE (cm) | parameters |", "|---|---|---|---|"]
    for n, c in curves.items():
        lines.append(f"| {n} | {float(c.rmse):.4g} | {cv[n]['rmse']:.4g} | "
                     f"{np.array2string(c.coefficients(), precision=4)} |")
    s = np.sqrt(np.diag(np.asarray(curves["inverse"].covariance)))
    lines += ["", f"inverse: a = {curves['inverse'].coefficients()[0]:.2f} +- {s[0]:.2f} "
              f"(true fB = {fx * args.baseline:.2f})"]
    (out / "s1_summary.md").write_text("\n".join(lines) + "\n")
    try:
        from fitting.depth_curve_plot import plot_depth_curves

        plot_depth_curves(curves, disp, dist, out / "s1_curve.png", xlabel="disparity (px)")
    except ImportError as e:
        print(f"no plot: {e}")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
