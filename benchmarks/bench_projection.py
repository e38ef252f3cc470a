"""Throughput of diffcam.project_points / undistort_points beside OpenCV, measured in the same run.

    python benchmarks/bench_projection.py [--sizes 10000 1000000] [--repeats 7] [--float32]

diffcam is timed warm (compiled once beforehand) on arrays already on the device, which is how it is
used inside a JAX program; a second column includes the numpy -> device copy of the inputs. OpenCV gets
numpy arrays in its preferred (N, 1, 3) float64 layout. Medians of `--repeats` runs; the ratio is
OpenCV's median time over diffcam's.
"""

from __future__ import annotations

import argparse
import time

import cv2
import jax
import numpy as np


def median_time(fn, repeats):
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--sizes", type=int, nargs="+", default=[10_000, 1_000_000])
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--float32", action="store_true", help="run diffcam in float32 (default float64)")
    args = p.parse_args(argv)
    if not args.float32:
        jax.config.update("jax_enable_x64", True)
    import diffcam

    dt = np.float32 if args.float32 else np.float64
    rng = np.random.default_rng(0)
    K = np.array([[900.0, 0, 640], [0, 905.0, 360], [0, 0, 1]])
    D5 = np.array([-0.28, 0.09, 1e-3, -5e-4, -0.01])
    rvec = np.array([0.1, -0.2, 0.05])
    tvec = np.array([0.05, -0.02, 0.3])
    rows = []
    for n in args.sizes:
        X = rng.uniform([-1, -0.6, 2], [1, 0.6, 4], size=(n, 3))
        Xj = jax.device_put(X.astype(dt))
        args_j = [jax.device_put(a.astype(dt)) for a in (rvec, tvec, K, D5)]
        f = lambda: diffcam.project_points(Xj, *args_j).block_until_ready()
        g = lambda: diffcam.project_points(X.astype(dt), *args_j).block_until_ready()
        f()
        t_dc = median_time(f, args.repeats)
        t_dc_np = median_time(g, args.repeats)
        Xcv = X.reshape(-1, 1, 3)
        t_cv = median_time(lambda: cv2.projectPoints(Xcv, rvec, tvec, K, D5), args.repeats)
        rows.append(("project_points (5 coef, pose)", n, t_cv, t_dc, t_dc_np))

        uv = np.asarray(diffcam.project_points(X, rvec, tvec, K, D5))
        uvj = jax.device_put(uv.astype(dt))
        Kj, Dj = jax.device_put(K.astype(dt)), jax.device_put(D5.astype(dt))
        f = lambda: diffcam.undistort_points(uvj, Kj, Dj).block_until_ready()
        g = lambda: diffcam.undistort_points(uv.astype(dt), Kj, Dj).block_until_ready()
        f()
        t_dc = median_time(f, args.repeats)
        t_dc_np = median_time(g, args.repeats)
        uvcv = uv.reshape(-1, 1, 2)
        t_cv = median_time(lambda: cv2.undistortPoints(uvcv, K, D5), args.repeats)
        rows.append(("undistort_points (5 coef)", n, t_cv, t_dc, t_dc_np))

        # accuracy of each, as re-projection error in pixels
        xy_cv = cv2.undistortPoints(uvcv, K, D5)[:, 0]
        xy_dc = np.asarray(diffcam.undistort_points(uv, K, D5))
        for name, xy in (("opencv", xy_cv), ("diffcam", xy_dc)):
            back = np.asarray(diffcam.project_points(
                np.concatenate([xy, np.ones((n, 1))], 1), np.zeros(3), np.zeros(3), K, D5))
            err = np.max(np.linalg.norm(back - uv, axis=1))
            rows.append((f"  round-trip max error, {name}", n, err, None, None))

    print(f"diffcam on {jax.devices()[0].platform}, dtype {np.dtype(dt).name}; OpenCV "
          f"{cv2.__version__}; medians of {args.repeats}")
    print(f"| {'operation':32s} | {'N':>9s} | {'OpenCV':>10s} | {'diffcam':>10s} | "
          f"{'+copy-in':>10s} | {'Mpts/s':>8s} | {'ratio':>7s} |")
    print("|" + "|".join("-" * w for w in (34, 11, 12, 12, 12, 10, 9)) + "|")
    for name, n, a, b, c in rows:
        if b is None:
            print(f"| {name:32s} | {n:9d} | {a:8.2e}px | {'':>10s} | {'':>10s} | {'':>8s} | "
                  f"{'':>7s} |")
            continue
        print(f"| {name:32s} | {n:9d} | {a * 1e3:8.3f}ms | {b * 1e3:8.3f}ms | {c * 1e3:8.3f}ms | "
              f"{n / b / 1e6:8.1f} | {a / b:6.1f}x |")


if __name__ == "__main__":
    main()
