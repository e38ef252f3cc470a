"""Stereo ranging on J.-Y. Bouguet's stereo calibration pairs: load -> rectify -> match -> range.

Loads Bouguet's published rig calibration (data/calib/bouguet_stereo/reference_results.json, after the
global stereo optimisation), rectifies a pair with `diffcam.stereo_rectify` and OpenCV's remap,
finds the chessboard in both rectified views (the target), triangulates its corners, and measures the
distance to the board centre twice: from the triangulated corners, and from the dense disparity of
`diffcam.disparity` in a square region around the target (seed S1's ROI mode), with its sigma from
the disparity uncertainty and the calibration's published uncertainty (Bouguet's +- are ~3 sigma).

The chessboard is a periodic texture: a matcher can lock onto the neighbouring period (one square,
~30-40 px of disparity here). Each pair's dense range is therefore checked against the corners' and
flagged (`dense_agrees`) when they differ by more than 5 %; with the defaults (census-sgm, ROI 64,
192 disparities) 11 of the 13 pairs agree (pairs 03 and 13 lock onto the wrong period).

    python examples/stereo_ranging_bouguet.py --out results/ [--pairs 01,02] [--roi 160]
"""

import argparse
import json
import pathlib
import time

import cv2
import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from diffcam.matching import disparity  # noqa: E402
from diffcam.projection import init_undistort_rectify_map  # noqa: E402
from diffcam.rotation import rodrigues  # noqa: E402
from diffcam.stereo import (  # noqa: E402
    depth_from_disparity,
    depth_sigma,
    stereo_rectify,
    triangulate_points,  # noqa: E402
)

DATA = pathlib.Path(__file__).resolve().parents[1] / "data" / "calib" / "bouguet_stereo"


def load_rig():
    ref = json.loads((DATA / "reference_results.json").read_text())
    g = ref["published_bouguet_14_pairs"]["after_global_stereo_optimisation (7 iterations)"]

    def cam(c):
        K = np.array([[c["fc"][0], 0, c["cc"][0]], [0, c["fc"][1], c["cc"][1]], [0, 0, 1.0]])
        return K, np.array(c["kc"], float)

    K1, d1 = cam(g["left"])
    K2, d2 = cam(g["right"])
    R = np.asarray(rodrigues(np.array(g["om"], float)))
    T = np.array(g["T_mm"], float)  # X_right = R X_left + T, mm
    # published +- are ~3 sigma; the rectified focal is the mean of the two fy
    s_f = np.hypot(g["left"]["fc_pm"][1], g["right"]["fc_pm"][1]) / 2 / 3
    s_b = g["T_pm"][0] / 3
    return K1, d1, K2, d2, R, T, np.diag([s_f**2, s_b**2])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", required=True, help="output folder (created)")
    ap.add_argument("--pairs", default="01,02,03,04,05,06,07,08,09,11,12,13,14")
    ap.add_argument("--roi", type=int, default=160, help="side of the matching region, px")
    ap.add_argument("--max-disparity", type=int, default=192)
    ap.add_argument("--method", default="census-sgm")
    ap.add_argument("--disparity-sigma", type=float, default=0.25, help="px, for the depth sigma")
    args = ap.parse_args()
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    K1, d1, K2, d2, R, T, cov = load_rig()
    size = (640, 480)
    R1, R2, P1, P2, Q = stereo_rectify(K1, d1, K2, d2, size, R, T)
    P1, P2 = np.asarray(P1), np.asarray(P2)
    maps = [init_undistort_rectify_map(K, d, Rk, Pk[:, :3], size)
            for K, d, Rk, Pk in ((K1, d1, R1, P1), (K2, d2, R2, P2))]
    f, B = P1[0, 0], -P2[0, 3] / P2[0, 0]
    results = []
    for pair in args.pairs.split(","):
        imgs = [cv2.imread(str(DATA / f"{side}{pair}.jpg"), cv2.IMREAD_GRAYSCALE)
                for side in ("left", "right")]
        rect = [cv2.remap(im, np.asarray(mx), np.asarray(my), cv2.INTER_LINEAR)
                for im, (mx, my) in zip(imgs, maps)]
        corners = []
        for im in rect:
            ok, c = cv2.findChessboardCorners(im, (9, 6))
            if ok:
                c = cv2.cornerSubPix(im, c, (7, 7), (-1, -1),
                                     (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-3))
            corners.append(c.reshape(-1, 2) if ok else None)
        if corners[0] is None or corners[1] is None:
            results.append({"pair": pair, "status": "board not found in a rectified view"})
            continue
        X = np.asarray(triangulate_points(P1, P2, corners[0], corners[1]))
        centre = X.mean(axis=0)
        cx, cy = corners[0].mean(axis=0)
        t0 = time.perf_counter()
        disp = np.asarray(disparity(rect[0], rect[1], max_disparity=args.max_disparity,
                                    method=args.method, roi=(int(cx), int(cy), args.roi)))
        t_match = time.perf_counter() - t0
        d_med = float(np.nanmedian(disp[int(cy) - 5:int(cy) + 6, int(cx) - 5:int(cx) + 6]))
        z_dense = float(depth_from_disparity(d_med, f, B))
        z_sigma = float(depth_sigma(d_med, f, B, args.disparity_sigma, cov_focal_baseline=cov))
        y_spread = float(np.median(np.abs(corners[0][:, 1] - corners[1][:, 1])))
        results.append({
            "pair": pair, "status": "ok",
            "board_centre_mm": centre.tolist(),
            "distance_triangulated_mm": float(np.linalg.norm(centre)),
            "z_triangulated_mm": float(centre[2]),
            "disparity_px": d_med, "z_dense_mm": z_dense, "z_sigma_mm": z_sigma,
            "square_mm_mean": float(np.mean(np.linalg.norm(np.diff(X.reshape(6, 9, 3), axis=1),
                                                            axis=-1))),
            "rectified_row_error_px": y_spread, "match_seconds": t_match,
            "dense_agrees": bool(abs(z_dense - centre[2]) <= 0.05 * centre[2]),
        })
        vis = np.nan_to_num(disp, nan=0.0) * (255.0 / args.max_disparity)
        cv2.imwrite(str(out / f"disparity_{pair}.png"), vis.astype(np.uint8))
        r = results[-1]
        print(f"pair {pair}: z = {r['z_triangulated_mm']:.1f} mm (corners), "
              f"{z_dense:.1f} +- {z_sigma:.1f} mm (ROI disparity {d_med:.2f} px, "
              f"{1e3 * t_match:.0f} ms); square {r['square_mm_mean']:.2f} mm"
              + ("" if r["dense_agrees"] else "  <- dense range disagrees (periodic board)"),
              flush=True)
    summary = {"focal_px": float(f), "baseline_mm": float(B), "P1": P1.tolist(), "P2": P2.tolist(),
               "Q": np.asarray(Q).tolist(), "pairs": results}
    (out / "ranging.json").write_text(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
