"""calibrate_camera vs cv2.calibrateCamera on identical synthetic corners (9x6 board, opencv5 model).

Prints, per view count, the median warm time of each over repeats (wall clock and process CPU time,
interleaved so that both see the same machine load, with a pause before each call so that neither
runs while the other's threads are still spinning), their ratios, |rms - OpenCV's rms|, the largest
difference between the camera matrices (px) and the iteration counts; then the first call in a fresh
Python process (a subprocess, compilation included, imports excluded, the persistent compilation cache
off), also in wall and CPU time. diffcam runs with its defaults, OpenCV with tight stopping criteria
(COUNT+EPS, 1000, 1e-15), so that OpenCV reaches the minimum; diffcam's default `sigma_tol` stops
within 5e-4 of each parameter's sigma of it (|dK| about 1e-4 px; `sigma_tol=0` gives 2e-5 px and one
more iteration at 15, 50 and 1000 views).

On a shared machine the wall-clock numbers depend on the load (printed); the CPU times much less.

Then the same calls back to back: each library calibrates the same views n times in a row (after one
untimed call; n = max(2, 300 // views): 20 / 6 / 2 / 2), the blocks alternating with a pause between
them, and the median over `--repeats` rounds (at most 3 above 200 views) of the time per call. After
a pause every call starts cold (the caches, and the VM's CPU after idling), which on the development
VM costs a short call more than a long one (a trivial jitted `x + 1` takes 0.05 ms hot and 0.4 ms
after a 50 ms pause); back to back is the rate at which calibrations follow each other (bootstrap
resampling, a calibration per batch of frames). OpenCV gains from it too: at 15 views 19-28 ms back
to back against 26-42 ms after the pause (five runs on 2026-12-19).

`--cpus 0` runs the whole benchmark (both solvers, and the first-call subprocess) on CPU 0 only, for
comparing the solvers' own cost without the cost of handing work between cores. On the 2-core
development machine (a VM), XLA's runtime passes the calibration's small kernels between its threads,
and each hand-over between cores is expensive there: pinned to one core, the compiled
Levenberg-Marquardt alone took 1.3-1.6 ms at 15 views against 2.1-2.5 ms unpinned (same program,
alternating processes). OpenCV's threads then share that core too. The default, unpinned run is
the reference for the project's claims.

`--phases` prints instead where diffcam's warm time goes, in the same protocol: the marginal cost of
the initialisation (Zhang's closed form and the poses, numpy), of the compiled solver (dispatch,
Levenberg-Marquardt, transfer back) and of the result (sigmas and the result object, numpy), each
measured as the time saved when that step returns its output from a cache (the median over repeats
of the difference to the full call of the same repeat), interleaved with full calls and with OpenCV.
The rest (full call minus the three) is the input checks and padding, but the three costs do not add
up exactly: a step that is skipped also changes how warm the caches and the clock are for the next
one, so the rest can come out negative (at 15 views, by up to 0.7 ms in the runs so far). With all
four sizes it takes about 3 minutes.

    python benchmarks/bench_calibrate.py [--views 15 50 200 1000] [--repeats 7] [--first-calls 3]
                                         [--cpus 0] [--phases]

With the defaults (all four sizes) a run takes 1.5-2.5 minutes on the 2-core development machine.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import cv2
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))
from calib_helpers import SIZE, TIGHT, f32, synthetic_views  # noqa: E402

# Run in a fresh interpreter: everything is imported before the clock starts.
FIRST_CALL = r"""
import json, os, sys, time
sys.path.insert(0, {tests!r})
import jax
jax.config.update("jax_enable_compilation_cache", False)
from calib_helpers import SIZE, synthetic_views
from fitting.calibrate import calibrate_camera
obj, img = synthetic_views({views}, seed={views})
t0, c0 = time.perf_counter(), time.process_time()
res = calibrate_camera(obj, img, SIZE)
print(json.dumps(dict(wall=time.perf_counter() - t0, cpu=time.process_time() - c0,
                      converged=bool(res.converged))))
"""


def _timed(f):
    # A pause before each timed call: OpenCV's worker threads keep spinning for a while after a
    # call returns, and on a 2-core machine they would steal the CPU from whatever is timed next
    # (in consecutive runs, diffcam's wall time at 15 views was 12.0 ms without the pause and 8.8 ms
    # with it, its CPU time 7-9 ms in both).
    time.sleep(0.05)
    t0, c0 = time.perf_counter(), time.process_time()
    out = f()
    return out, time.perf_counter() - t0, time.process_time() - c0


def back_to_back(calls: dict, n: int, rounds: int) -> dict:
    """Median time per call (ms) of each of `calls` (name -> function) run `n` times in a row after
    one untimed call, the blocks of the different calls alternating after a pause."""
    times = {k: [] for k in calls}
    for _ in range(rounds):
        for k, f in calls.items():
            time.sleep(0.1)  # (OpenCV's spinning worker threads, see `_timed`)
            f()
            t0 = time.perf_counter()
            for _ in range(n):
                f()
            times[k].append((time.perf_counter() - t0) / n)
    return {k: float(np.median(v)) * 1e3 for k, v in times.items()}


def first_call(views: int) -> dict:
    env = dict(os.environ, JAX_ENABLE_COMPILATION_CACHE="false")
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    code = FIRST_CALL.format(tests=os.path.join(HERE, "..", "tests"), views=views)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         cwd=os.path.join(HERE, ".."), check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def phases(views, repeats):
    """Median wall times (ms) of OpenCV, of a full calibrate_camera and of its steps' marginal costs."""
    from fitting import calibrate, lm

    steps = {"init": (calibrate, "_initial_shared"), "solver": (lm, "structured_lm"),
             "result": (calibrate, "_mono_result")}
    originals = {k: getattr(mod, name) for k, (mod, name) in steps.items()}

    def cached(f):  # f's first output, for every later call (the inputs do not change)
        out = []

        def g(*a, **k):
            if not out:
                out.append(f(*a, **k))
            return out[0]

        return g

    obj, img = synthetic_views(views, seed=views)
    o32, i32 = f32(obj), f32(img)
    variants = {"full": None, **{k: k for k in steps}}
    times = {k: [] for k in ["cv2", *variants]}
    try:
        for _ in range(repeats):
            _, w, _ = _timed(lambda: cv2.calibrateCamera(o32, i32, SIZE, None, None, criteria=TIGHT))
            times["cv2"].append(w)
            for label, skip in variants.items():
                for k, (mod, name) in steps.items():
                    setattr(mod, name, cached(originals[k]) if k == skip else originals[k])
                calibrate.calibrate_camera(obj, img, SIZE)  # fills the cache (and compiles)
                _, w, _ = _timed(lambda: calibrate.calibrate_camera(obj, img, SIZE))
                times[label].append(w)
    finally:
        for k, (mod, name) in steps.items():
            setattr(mod, name, originals[k])
    t = {k: np.asarray(v) * 1e3 for k, v in times.items()}
    # Medians of the differences within each repeat: steadier than differences of medians.
    cost = {k: float(np.median(t["full"] - t[k])) for k in steps}
    return float(np.median(t["cv2"])), float(np.median(t["full"])), cost


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--views", type=int, nargs="+", default=[15, 50, 200, 1000])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--first-calls", type=int, default=3, help="fresh processes for the first call")
    ap.add_argument("--cpus", type=int, nargs="+", help="run on these CPUs only (Linux affinity)")
    ap.add_argument("--phases", action="store_true", help="where diffcam's warm time goes")
    args = ap.parse_args(argv)
    if args.cpus:  # every thread started so far (numpy's, OpenCV's), and those started later
        if not hasattr(os, "sched_setaffinity"):
            ap.error("--cpus needs Linux (os.sched_setaffinity)")
        try:
            for task in os.listdir("/proc/self/task"):
                os.sched_setaffinity(int(task), set(args.cpus))
        except OSError as e:
            ap.error(f"--cpus {' '.join(map(str, args.cpus))}: {e}")
    from fitting.calibrate import calibrate_camera

    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else "all"
    print(f"load average at start: {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs; running on "
          f"CPUs {cpus}")
    print("times in ms")
    if args.phases:
        print(f"{'views':>6} {'cv2':>8} {'diffcam':>8} {'ratio':>6} {'init':>7} {'solver':>7} "
              f"{'result':>7} {'rest':>6} {'5x needs':>9}")
        for v in args.views:
            ref, full, cost = phases(v, max(args.repeats, 21))
            print(f"{v:6d} {ref:8.2f} {full:8.2f} {ref / full:5.1f}x {cost['init']:7.2f} "
                  f"{cost['solver']:7.2f} {cost['result']:7.2f} {full - sum(cost.values()):6.2f} "
                  f"{ref / 5:9.2f}", flush=True)
        return
    print(f"{'views':>6} {'cv2 wall':>9} {'ours wall':>9} {'ratio':>6} {'cv2 cpu':>8} "
          f"{'ours cpu':>8} {'ratio':>6} {'|drms| px':>10} {'|dK| px':>8} {'iters':>6}")
    for v in args.views:
        obj, img = synthetic_views(v, seed=v)
        o32, i32 = f32(obj), f32(img)
        calibrate_camera(obj, img, SIZE)  # compile for this shape
        ours, ref = [], []
        for _ in range(args.repeats):
            res, w, c = _timed(lambda: calibrate_camera(obj, img, SIZE))
            ours.append((w, c))
            out, w, c = _timed(lambda: cv2.calibrateCamera(o32, i32, SIZE, None, None,
                                                          criteria=TIGHT))
            ref.append((w, c))
        mo, mr = np.median(ours, axis=0) * 1e3, np.median(ref, axis=0) * 1e3
        print(f"{v:6d} {mr[0]:9.2f} {mo[0]:9.2f} {mr[0] / mo[0]:5.1f}x {mr[1]:8.2f} {mo[1]:8.2f} "
              f"{mr[1] / mo[1]:5.1f}x {abs(res.rms - out[0]):10.2e} "
              f"{np.max(np.abs(res.camera_matrix - out[1])):8.1e} {res.iterations:>6d}"
              + ("" if res.converged else f"  NOT CONVERGED: {res.reason}"), flush=True)
    print("back to back: n calls in a row, median time per call (ms)")
    print(f"{'views':>6} {'n':>4} {'cv2':>9} {'ours':>9} {'ratio':>6}")
    for v in args.views:
        obj, img = synthetic_views(v, seed=v)
        o32, i32 = f32(obj), f32(img)
        n = max(2, 300 // v)
        t = back_to_back({"cv2": lambda: cv2.calibrateCamera(o32, i32, SIZE, None, None,
                                                             criteria=TIGHT),
                          "ours": lambda: calibrate_camera(obj, img, SIZE)},
                         n, args.repeats if v <= 200 else min(args.repeats, 3))
        print(f"{v:6d} {n:4d} {t['cv2']:9.2f} {t['ours']:9.2f} {t['cv2'] / t['ours']:5.1f}x",
              flush=True)
    for v in sorted({args.views[0], 15}):
        runs = [first_call(v) for _ in range(args.first_calls)]
        wall = np.median([r["wall"] for r in runs])
        cpu = np.median([r["cpu"] for r in runs])
        print(f"first call in a fresh process, {v} views (median of {len(runs)}): wall "
              f"{wall:.2f} s, CPU {cpu:.2f} s; converged: {all(r['converged'] for r in runs)}; "
              f"load average now {os.getloadavg()[0]:.1f}", flush=True)


if __name__ == "__main__":
    main()
