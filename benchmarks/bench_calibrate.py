"""calibrate_camera vs cv2.calibrateCamera on identical synthetic corners (9x6 board).

Prints, per view count, the median warm time of each over repeats, the ratio measured in the same run,
and |rms - OpenCV's rms|; and, once, the first call in this process (compilation included). Both solvers
get tight stopping criteria so that both converge (OpenCV: COUNT+EPS, 1000, 1e-15).

    python benchmarks/bench_calibrate.py [--views 15 50 200 1000] [--repeats 5]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import cv2
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))
from calib_helpers import SIZE, TIGHT, f32, synthetic_views  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--views", type=int, nargs="+", default=[15, 50, 200, 1000])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    from fitting.calibrate import calibrate_camera

    print(f"{'views':>6} {'diffcam warm (s)':>17} {'cv2 (s)':>10} {'speed-up':>9} "
          f"{'|drms| px':>10} {'first call (s)':>15}")
    for i, v in enumerate(args.views):
        obj, img = synthetic_views(v, seed=v)
        t0 = time.perf_counter()
        res = calibrate_camera(obj, img, SIZE)
        first = time.perf_counter() - t0
        ours, ref = [], []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            res = calibrate_camera(obj, img, SIZE)
            ours.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            rms = cv2.calibrateCamera(f32(obj), f32(img), SIZE, None, None, criteria=TIGHT)[0]
            ref.append(time.perf_counter() - t0)
        mo, mr = float(np.median(ours)), float(np.median(ref))
        note = f"{first:15.3f}" + ("" if i == 0 else " (new shape)")
        print(f"{v:6d} {mo:17.4f} {mr:10.4f} {mr / mo:8.1f}x {abs(res.rms - rms):10.2e} {note}"
              + ("" if res.converged else f"  NOT CONVERGED: {res.reason}"), flush=True)


if __name__ == "__main__":
    main()
