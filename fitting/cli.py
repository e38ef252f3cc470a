"""The `diffcam` command.

    diffcam calibrate IMAGES... --pattern 9x6 --square 30 [-o camera.yaml] [--json] [--plot res.png]
    diffcam calibrate-stereo --left IMAGES... --right IMAGES... --pattern 9x6 --square 30 [-o rig.yaml]
    diffcam example NAME [ARGS...]      (the seed systems in examples/: s1_servo, joint_calibration, ...)

Subcommands are registered in `COMMANDS` (name -> (add_arguments, run)); `main` dispatches through it,
so another module adds a subcommand by adding an entry. The human summary goes to stdout, or to stderr
with `--json`, whose single JSON object is then the only thing on stdout.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys

import numpy as np

STD_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2",
             "s3", "s4", "tau_x", "tau_y")
FISHEYE_STD_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4")


def _enable_cache():
    """Persistent XLA compilation cache: later runs skip the solver's compilation."""
    import jax

    if os.environ.get("DIFFCAM_NO_CACHE"):
        return
    path = os.environ.get("DIFFCAM_CACHE_DIR",
                          os.path.join(os.path.expanduser("~"), ".cache", "diffcam", "jax"))
    try:
        os.makedirs(path, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", path)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    except Exception:  # noqa: BLE001 - a cache is an optimisation; never fail the run for it
        pass


def _common(p: argparse.ArgumentParser):
    from .calibrate import DISTORTIONS, FIX_GROUPS, LOSSES, OPENCV_NAMES
    from .corners import SUBPIX_WINDOW_MAX_SPACING

    p.add_argument("--pattern", required=True, help="inner corners WxH, e.g. 9x6")
    p.add_argument("--square", required=True, type=float, help="square size (sets the units of T)")
    p.add_argument("--window", type=int, default=5,
                   help="cornerSubPix half window in px (Bouguet's wintx; default 5; 0: none); the "
                   "search window is 2*window+1 px, and a warning names the images where it is wider "
                   f"than {SUBPIX_WINDOW_MAX_SPACING:g} x the smallest spacing between neighbouring "
                   "corners (the refined corners can be pulled toward their neighbours) and suggests "
                   "a smaller window")
    p.add_argument("--distortion", default="opencv5", choices=list(DISTORTIONS),
                   help="lens model (default opencv5: k1 k2 p1 p2 k3)")
    names = ["cx", "cy", "aspect_ratio", *FIX_GROUPS, "distortion", *OPENCV_NAMES]
    names.remove("focal_length")  # (the command line gives no initial camera matrix to hold)
    p.add_argument("--fix", nargs="+", default=[], metavar="NAME",
                   help="parameters held fixed (at 0, the image centre or an aspect ratio of 1): "
                   + ", ".join(names))
    p.add_argument("--free-skew", action="store_true", help="estimate the skew K[0,1]")
    p.add_argument("--loss", default="l2", choices=list(LOSSES),
                   help="l2 (default, OpenCV's) or a robust loss on each corner's error")
    p.add_argument("--loss-scale", type=float, default=1.0,
                   help="robust loss scale in px (default 1)")
    p.add_argument("--reject-outliers", type=float, metavar="K",
                   help="remove corners beyond K robust sigmas and re-solve (3 is usual)")
    p.add_argument("-o", "--output", help="write OpenCV FileStorage YAML here")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")


def _add_calibrate(p: argparse.ArgumentParser):
    p.add_argument("images", nargs="+", help="image files, folders or glob patterns")
    _common(p)
    p.add_argument("--plot", metavar="FILE", help="save residual and per-view RMS plots to this image "
                   "file (PNG unless its name has another extension; needs matplotlib)")


def _add_stereo(p: argparse.ArgumentParser):
    p.add_argument("--left", nargs="+", required=True, help="left images (files, folders, globs)")
    p.add_argument("--right", nargs="+", required=True, help="right images, same order")
    _common(p)


def _check_args(args) -> tuple[int, int]:
    """The command line's mistakes, before any image is read: the pattern, the square, the window,
    the fixed names, the output files and the plot extra. Returns the pattern."""
    from .calibrate import FIX_GROUPS, _layout, holds_focal
    from .corners import parse_pattern

    pattern = parse_pattern(args.pattern)
    if not (np.isfinite(args.square) and args.square > 0):
        raise ValueError(f"--square must be a positive size, got {args.square}")
    if args.window < 0:
        raise ValueError(f"--window must be >= 0 (0: no sub-pixel refinement), got {args.window}")
    _, names, _, fixed, tied = _layout(args.distortion, **_fix_free(args))
    if holds_focal(fixed, tied):
        raise ValueError("--fix cannot hold the focal length (fx, fy, focal_length): the command "
                         "line gives no initial camera matrix; --fix aspect_ratio holds fy / fx")
    for name in args.fix:
        if name not in ("aspect_ratio", "distortion") and not set(FIX_GROUPS.get(name, (name,))) & set(
                names):
            print(f"note: the {args.distortion} model has no {name}: --fix {name} changes nothing",
                  file=sys.stderr)
    plot = getattr(args, "plot", None)
    if args.output and (os.path.isdir(args.output) or args.output.endswith(os.sep)):
        raise ValueError(f"-o {args.output} is a folder: give a file name (camera.yaml)")
    for path in (args.output, plot):
        if path and not os.path.isdir(path) and not path.endswith(os.sep):
            # The writers create missing folders (-o out/camera.yaml on a fresh clone): the nearest
            # one that exists must be a writable folder.
            folder = os.path.dirname(os.path.abspath(path))
            while not os.path.exists(folder):
                folder = os.path.dirname(folder)
            if not (os.path.isdir(folder) and os.access(folder, os.W_OK)):
                raise ValueError(f"cannot write {path}: {folder} is not a writable folder")
    if plot:
        from .plots import _pyplot

        try:
            _pyplot()
        except ImportError as e:  # before the work, not after it
            raise ValueError(f"--plot: {e}") from e
    return pattern


def _detect(images, args, out):
    import warnings

    from .corners import SubpixWindowWarning, find_chessboard_corners

    progress = False if args.no_progress else None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", SubpixWindowWarning)
        det = find_chessboard_corners(images, args.pattern, window=args.window, progress=progress)
    for path, why in det.skipped:
        print(f"  skipped {path}: {why}", file=out)
    for w in caught:  # a too-wide --window as a line on stderr, not as a Python warning
        if issubclass(w.category, SubpixWindowWarning):
            print(f"warning: {w.message}", file=sys.stderr)
        else:  # (any other warning goes on as it came)
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return det


def _nothing_found(det) -> str:
    from .corners import UNREADABLE

    if all(why == UNREADABLE for _, why in det.skipped):
        return f"none of the {len(det.skipped)} files could be read as an image"
    return "no board found in any image (check --pattern: inner corners, WxH)"


def _fmt_std(names, values, std, out, fixed=frozenset(), tied=False):
    """One line per parameter: its value and 1σ, or "(fixed)" for one held at its initial value;
    with `tied`, fy's line says that fy / fx is held."""
    for nm, v, s in zip(names, values, std, strict=True):
        if tied and nm == "fy" and "fx" not in fixed:
            print(f"  {nm:>6} = {v:12.6g}  ± {s:.3g} (1σ; fy / fx fixed)", file=out)
        elif nm in fixed:
            print(f"  {nm:>6} = {v:12.6g}  (fixed)", file=out)
        else:
            print(f"  {nm:>6} = {v:12.6g}  ± {s:.3g} (1σ)", file=out)


def _fix_free(args) -> dict:
    """`fix=` and `free=` of the calibration, from the command line."""
    return dict(fix=tuple(args.fix), free=("skew",) if args.free_skew else ())


def _camera_lines(K, D, std, args, out, skew_std=0.0):
    from .calibrate import _layout

    _, _, _, fixed, tied = _layout(args.distortion, **_fix_free(args))
    names = FISHEYE_STD_NAMES if args.distortion == "fisheye" else STD_NAMES
    vals = [K[0, 0], K[1, 1], K[0, 2], K[1, 2], *D]
    n = 4 + len(D)
    _fmt_std(names[:n], vals, std[:n], out, fixed, tied)
    if K[0, 1] != 0 or skew_std:
        _fmt_std(("skew",), (K[0, 1],), (skew_std,), out, fixed)


def _status(converged: bool, reason: str) -> str:
    """The solver's verdict and its reason, without saying "converged" twice."""
    if converged:
        return reason if reason.startswith("converged") else f"converged ({reason})"
    for head in ("not converged: ", "not determined: "):
        if reason.startswith(head):
            return head.upper() + reason[len(head):]
    return f"NOT CONVERGED ({reason})"


def _run_calibrate(args) -> int:
    from .calibrate import calibrate_camera
    from .corners import board_points

    out = sys.stderr if args.json else sys.stdout
    pattern = _check_args(args)
    det = _detect(args.images, args, out)
    n = len(det.used)
    size = f", image {det.image_size[0]}x{det.image_size[1]}" if n else ""
    print(f"diffcam calibrate: {n} of {n + len(det.skipped)} images with a {args.pattern} board"
          f"{size}", file=out)
    if n == 0:
        print(f"error: {_nothing_found(det)}", file=sys.stderr)
        return 2
    obj = [board_points(pattern, args.square)] * n
    res = calibrate_camera(obj, det.image_points, det.image_size, distortion=args.distortion,
                           **_fix_free(args),
                           loss=args.loss, loss_scale=args.loss_scale,
                           reject_outliers=args.reject_outliers)
    fixed = ", ".join(args.fix) if args.fix else "none"
    print(f"model {args.distortion} (fixed: {fixed}), loss {args.loss}; init: {res.init_method}",
          file=out)
    print(f"rms {res.rms:.4f} px over {sum(int(i.sum()) for i in res.inliers)} corners; "
          f"{_status(res.converged, res.reason)}; {res.iterations} iterations", file=out)
    _camera_lines(res.camera_matrix, res.dist_coeffs, res.std_intrinsics, args, out, res.std_skew)
    worst = int(np.argmax(res.per_view_errors))
    print(f"per-view rms {res.per_view_errors.min():.3f} .. {res.per_view_errors.max():.3f} px "
          f"(worst: {os.path.basename(det.used[worst])})", file=out)
    if res.rejected:
        print(f"rejected {len(res.rejected)} corners as outliers", file=out)
    if args.output:
        from .io import write_camera_yaml

        write_camera_yaml(args.output, res)
        print(f"wrote {args.output}", file=out)
    if args.plot:
        from .plots import plot_residuals

        path = args.plot
        if os.path.isdir(path) or path.endswith(os.sep):
            path = os.path.join(path, "residuals.png")
        elif len(os.path.splitext(path)[1]) <= 1:  # no extension ("res" or "res."): PNG
            path = path.rstrip(".") + ".png"
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)  # as -o does
        plot_residuals(res, det.image_points, path)
        print(f"wrote {path}", file=out)
    if args.json:
        obj = {
            "rms": res.rms, "converged": res.converged, "reason": res.reason,
            "camera_matrix": res.camera_matrix.tolist(), "dist_coeffs": res.dist_coeffs.tolist(),
            "distortion": args.distortion, "std_intrinsics": res.std_intrinsics.tolist(),
            "std_skew": res.std_skew, "per_view_errors": res.per_view_errors.tolist(),
            "image_size": list(det.image_size), "views_used": det.used,
            "views_skipped": [p for p, _ in det.skipped], "rvecs": res.rvecs.tolist(),
            "tvecs": res.tvecs.tolist(), "rejected": res.rejected, "iterations": res.iterations,
        }
        print(json.dumps(obj))
    return 0 if res.converged else 1


def _run_stereo(args) -> int:
    from .corners import board_points
    from .stereo_calibrate import stereo_calibrate

    out = sys.stderr if args.json else sys.stdout
    pattern = _check_args(args)
    from .corners import expand_images

    left, right = expand_images(args.left), expand_images(args.right)
    if len(left) != len(right):
        print(f"error: {len(left)} left images but {len(right)} right images", file=sys.stderr)
        return 2
    dl = _detect(left, args, out)
    dr = _detect(right, args, out)
    sl, sr = set(dl.used), set(dr.used)
    pairs = [(a, b) for a, b in zip(left, right, strict=True) if a in sl and b in sr]
    skipped = [(a, b) for a, b in zip(left, right, strict=True) if not (a in sl and b in sr)]
    print(f"diffcam calibrate-stereo: {len(pairs)} of {len(left)} pairs with a {args.pattern} "
          "board in both images", file=out)
    if len(pairs) == 0:
        unread = [d for d in (dl, dr) if not d.used and d.skipped]
        why = _nothing_found(unread[0]) if unread else "no pair has the board in both images"
        print(f"error: {why}", file=sys.stderr)
        return 2
    if dl.image_size != dr.image_size:
        print(f"error: the left images are {dl.image_size[0]}x{dl.image_size[1]} and the right "
              f"ones {dr.image_size[0]}x{dr.image_size[1]}: calibrate-stereo takes one image size "
              "for both cameras", file=sys.stderr)
        return 2
    il = [dl.image_points[dl.used.index(a)] for a, _ in pairs]
    ir = [dr.image_points[dr.used.index(b)] for _, b in pairs]
    obj = [board_points(pattern, args.square)] * len(pairs)
    res = stereo_calibrate(obj, il, ir, dl.image_size, distortion=args.distortion,
                           **_fix_free(args), loss=args.loss, loss_scale=args.loss_scale,
                           reject_outliers=args.reject_outliers)
    print(f"rms {res.rms:.4f} px (both cameras); {_status(res.converged, res.reason)}", file=out)
    if res.rejected:
        print(f"rejected {len(res.rejected)} corners as outliers", file=out)
    print("left camera:", file=out)
    _camera_lines(res.camera_matrix_left, res.dist_coeffs_left, res.std_intrinsics_left, args,
                  out, res.std_skew_left)
    print("right camera:", file=out)
    _camera_lines(res.camera_matrix_right, res.dist_coeffs_right, res.std_intrinsics_right, args,
                  out, res.std_skew_right)
    print("rig (X_right = R X_left + T):", file=out)
    _fmt_std(("om_x", "om_y", "om_z", "T_x", "T_y", "T_z"), [*res.om, *res.T],
             [*res.std_om, *res.std_T], out)
    print(f"baseline {np.linalg.norm(res.T):.4g} (units of --square)", file=out)
    if args.output:
        from .io import write_stereo_yaml

        write_stereo_yaml(args.output, res)
        print(f"wrote {args.output}", file=out)
    if args.json:
        obj = {
            "rms": res.rms, "converged": res.converged, "reason": res.reason,
            "camera_matrix_left": res.camera_matrix_left.tolist(),
            "dist_coeffs_left": res.dist_coeffs_left.tolist(),
            "camera_matrix_right": res.camera_matrix_right.tolist(),
            "dist_coeffs_right": res.dist_coeffs_right.tolist(),
            "std_intrinsics_left": res.std_intrinsics_left.tolist(),
            "std_intrinsics_right": res.std_intrinsics_right.tolist(),
            "std_skew_left": res.std_skew_left, "std_skew_right": res.std_skew_right,
            "R": res.R.tolist(), "T": res.T.tolist(), "om": res.om.tolist(),
            "std_om": res.std_om.tolist(), "std_T": res.std_T.tolist(), "E": res.E.tolist(),
            "F": res.F.tolist(), "per_view_errors": res.per_view_errors.tolist(),
            "image_size": list(dl.image_size), "views_used": [list(p) for p in pairs],
            "views_skipped": [list(p) for p in skipped], "distortion": args.distortion,
            "iterations": res.iterations, "rejected": [list(r) for r in res.rejected],
        }
        print(json.dumps(obj))
    return 0 if res.converged else 1


def _examples_dir():
    import pathlib

    # The examples ship in the repository beside the packages (an editable install finds them).
    here = pathlib.Path(__file__).resolve().parents[1] / "examples"
    return here if here.is_dir() else None


def _add_example(p):
    d = _examples_dir()
    names = sorted(f.stem for f in d.glob("*.py") if not f.stem.startswith("_")) if d else []
    p.add_argument("name", choices=names, metavar="NAME",
                   help="one of: " + ", ".join(names) if names else "no examples/ folder found")
    p.add_argument("args", nargs=argparse.REMAINDER, help="arguments for the example (see its --help)")


@functools.cache
def load_example(name: str):
    """Import `examples/NAME.py` as a module (once); the CLI and the tests run examples through it."""
    import importlib.util

    d = _examples_dir()
    if d is None:
        raise OSError("the examples/ folder is not installed: run from a clone of the repository")
    if str(d) not in sys.path:
        sys.path.insert(0, str(d))  # examples import their shared helpers (_render, _systems)
    mod_name = f"_example_{name}"
    spec = importlib.util.spec_from_file_location(mod_name, d / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[mod_name] = mod  # eqx.Module dataclasses look their module up here
    spec.loader.exec_module(mod)
    return mod


def _run_example(args):
    rc = load_example(args.name).main(args.args)
    return rc if isinstance(rc, int) else 0  # examples may return their results instead


COMMANDS = {
    "calibrate": ("calibrate a camera from chessboard images", _add_calibrate, _run_calibrate),
    "calibrate-stereo": ("calibrate a stereo rig from left/right chessboard images", _add_stereo,
                         _run_stereo),
    "example": ("run a seed-system example (S1 servo, joint calibration, S2/S3/S4 pipelines, ...)",
                _add_example, _run_example),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="diffcam", description="diffcam: camera calibration "
                                     "and differentiable camera models")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (help_, add, _) in COMMANDS.items():
        add(sub.add_parser(name, help=help_, description=help_))
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    _enable_cache()
    try:
        return COMMANDS[args.command][2](args)
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
