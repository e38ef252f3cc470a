"""Triangulation throughput: diffcam.triangulate_points (dlt) against cv2.triangulatePoints.

    python benchmarks/bench_triangulate.py [--n 1000000] [--repeats 5]
"""

import argparse
import time

import cv2
import jax

jax.config.update("jax_enable_x64", True)  # cv2.triangulatePoints works in float64

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from diffcam.stereo import triangulate_points  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    P1 = K @ np.hstack([np.eye(3), np.zeros((3, 1))])
    P2 = K @ np.hstack([cv2.Rodrigues(np.array([0.02, 0.1, -0.01]))[0], [[-100.0], [2], [3]]])
    X = np.column_stack([rng.uniform(-500, 500, args.n), rng.uniform(-400, 400, args.n),
                         rng.uniform(500, 5000, args.n), np.ones(args.n)])
    x1 = (X @ P1.T)[:, :2] / (X @ P1.T)[:, 2:] + rng.normal(0, 0.5, (args.n, 2))
    x2 = (X @ P2.T)[:, :2] / (X @ P2.T)[:, 2:] + rng.normal(0, 0.5, (args.n, 2))
    a, b = jnp.asarray(x1), jnp.asarray(x2)
    res = {}
    for label, f in (("cv2.triangulatePoints", lambda: cv2.triangulatePoints(P1, P2, x1.T, x2.T)),
                     ("diffcam dlt", lambda: triangulate_points(P1, P2, a, b).block_until_ready()),
                     ("diffcam optimal", lambda: triangulate_points(
                         P1, P2, a, b, method="optimal").block_until_ready())):
        f()
        ts = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            f()
            ts.append(time.perf_counter() - t0)
        res[label] = float(np.median(ts))
    ref = res["cv2.triangulatePoints"]
    print(f"{'method':24s} {'s':>8s} {'Mpts/s':>8s} {'x cv2':>7s}")
    for k, t in res.items():
        print(f"{k:24s} {t:8.3f} {args.n / t / 1e6:8.2f} {ref / t:7.2f}")


if __name__ == "__main__":
    main()
