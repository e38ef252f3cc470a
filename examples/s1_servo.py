"""S1's three visual-servoing experiments, simulated: a stereo camera on the tip of a CC soft arm.

Each control step (S1 Fig. 3):

1. the target point is projected into both cameras (`diffcam.project_points`, with lens distortion)
   and Gaussian pixel noise `--noise-px` is added to each coordinate in each image;
2. the pixels are undistorted and triangulated (`diffcam.stereo.triangulate_points`, DLT) in the left
   camera frame, then taken to the base through the arm pose from the commanded configuration
   (`cc_chain_forward`) and the hand-eye transform (`diffcam.frames.camera_to_base`, S1 eq 7 inverted);
3. the desired configuration puts the target on the left camera's optical axis at the stand-off
   distance `--standoff` (60 cm): `T_cam_base(q*) X_target = (0, 0, d*)`, three equations in the
   three CC unknowns of one segment (or six of two: the minimum-norm LM step picks the nearest
   solution), solved by `fitting.ik.solve_ik` from the current configuration;
4. the arm is commanded `q <- q + gain (q* - q)` (a first-order servo: the gain trades settling speed
   against the measurement noise that reaches the arm, `sqrt(gain / (2 - gain))` of it in steady state).

Experiments (S1 sec 5.1): `hold` starts at 60 cm, the arm is pushed away at step `--push-step`
(length -8 cm, bending +0.25 rad) and servos back; `track` follows a target moving on a circle
across the view at `--speed` m per step (the steady lag of a first-order servo is `speed / gain`,
i.e. `f speed / (gain d*)` px); `approach` starts off-centre (40, -25) px at 80 cm, first centres
the target at the distance it measured, then approaches to the stand-off.

Truth (noise-free) distance and pixel error are recorded per step. Writes `s1_servo.csv`,
`s1_summary.md`, `s1_summary.json` and (with matplotlib) `s1_servo.png` into `--out`.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from _systems import StereoRig, markdown_table, try_pyplot, write_csv  # noqa: E402

from diffcam.frames import camera_to_base  # noqa: E402
from diffcam.kinematics import CCLimits, cc_chain_forward  # noqa: E402
from fitting.ik import solve_ik  # noqa: E402

EXPERIMENTS = ("hold", "track", "approach")
# Arm limits per segment (a 6-bellows arm of S1's size; not printed in S1).
LIMITS = {1: CCLimits(l_min=0.25, l_max=0.60, alpha_max=1.6),
          2: CCLimits(l_min=0.15, l_max=0.32, alpha_max=1.2)}
# Reference configurations (rows alpha, beta, l) at which each experiment starts or is defined.
Q_REF = {1: np.array([[0.45, 0.6, 0.42]]),
         2: np.array([[0.25, 0.6, 0.22], [0.2, 0.9, 0.22]])}


class _TargetInCamera(eqx.Module):
    """`q -> X_cam`: the base point `X_base` in the left camera at configuration `q` (IK forward)."""

    X_base: jax.Array
    T_ee_cam: jax.Array
    n_seg: int = eqx.field(static=True)

    def __call__(self, q):
        T = cc_chain_forward(q.reshape(self.n_seg, 3), check=False) @ self.T_ee_cam
        R, t = T[:3, :3], T[:3, 3]
        return R.T @ (self.X_base - t)


def arm_pose(q):
    return np.asarray(_arm_pose(jnp.asarray(q)))


@jax.jit
def _arm_pose(q):
    return cc_chain_forward(q, check=False)


@jax.jit
def _newton_ik(q, X_base, T_ee_cam, distance, lo, hi):
    """Minimum-norm Gauss-Newton for `_TargetInCamera(q) = (0, 0, distance)`, 12 fixed steps.

    The servo's IK starts at the previous configuration, a few mm from the solution, where Newton
    converges quadratically; `solve_ik` (the general batched LM) is the fallback when this does not
    converge. One jitted call per step: `solve_ik`'s host-side checks and phase loop cost ~80 ms a
    call for a batch of one, more than the rest of the step.
    """
    fn = _TargetInCamera(X_base, T_ee_cam, q.shape[0])
    # A scalar is the distance along the optical axis; a 3-vector a full camera-frame point.
    goal = jnp.broadcast_to(distance, (3,)) * jnp.where(jnp.ndim(distance) == 0,
                                                      jnp.array([0.0, 0.0, 1.0]), 1.0)
    x0 = q.reshape(-1)

    def body(_, x):
        r = fn(x) - goal
        J = jax.jacfwd(fn)(x)
        A = J @ J.T
        A = A + 1e-12 * jnp.trace(A) * jnp.eye(3, dtype=x.dtype)
        return jnp.clip(x - J.T @ jnp.linalg.solve(A, r), lo, hi)

    x = jax.lax.fori_loop(0, 12, body, x0)
    return x.reshape(q.shape), jnp.linalg.norm(fn(x) - goal)


def desired_configuration(X_base, rig, q, distance, bounds):
    """IK for 'target on the optical axis at `distance`' from the current `q` `(n, 3)`."""
    lo, hi = (jnp.asarray(b) for b in bounds)
    q_star, res = _newton_ik(jnp.asarray(q), jnp.asarray(X_base), jnp.asarray(rig.T_ee_cam),
                             distance, lo, hi)
    if float(res) <= 1e-9:
        return np.asarray(q_star), True
    fn = _TargetInCamera(jnp.asarray(X_base), jnp.asarray(rig.T_ee_cam), q.shape[0])
    sol = solve_ik(fn, jnp.array([[0.0, 0.0, distance]]), jnp.asarray(q.reshape(-1)),
                   bounds=bounds, atol=1e-9, max_steps=50)
    return np.asarray(sol.q[0]).reshape(q.shape), bool(sol.success[0])


def _start_config(rig, n_seg, bounds, target_cam, ref_distance=0.60):
    """A configuration that sees the reference target at `target_cam` (left camera coordinates)."""
    q_ref = Q_REF[n_seg]
    X = np.asarray(camera_to_base(jnp.asarray([0.0, 0.0, ref_distance]), arm_pose(q_ref),
                                 rig.T_ee_cam))
    lo, hi = (jnp.asarray(b) for b in bounds)
    q = jnp.asarray(q_ref)
    for _ in range(6):
        q, res = _newton_ik(q, jnp.asarray(X), jnp.asarray(rig.T_ee_cam),
                            jnp.asarray(target_cam, q.dtype), lo, hi)
        if float(res) <= 1e-10:
            return X, np.asarray(q)
    raise RuntimeError(f"no start configuration for the target at {target_cam} (camera frame)")


def run_experiment(name, rig, *, n_seg, steps, noise_px, gain, standoff, speed, push_step,
                   radius, rng):
    bounds = LIMITS[n_seg].bounds(n_seg)
    c = rig.K[:2, 2]
    f = rig.K[0, 0]
    if name == "approach":
        # Off-centre by (40, -25) px at 80 cm.
        z0 = 0.80
        X0, q = _start_config(rig, n_seg, bounds, [40 * z0 / f, -25 * z0 / f, z0], 0.70)
    else:
        X0, q = _start_config(rig, n_seg, bounds, [0.0, 0.0, standoff])
    T0 = arm_pose(q) @ rig.T_ee_cam
    # Tracking: a circle of `radius` through X0 in the plane facing the camera at the start.
    e1, e2 = T0[:3, 0], T0[:3, 1]
    omega = speed / radius
    phase, d_goal, rows = "servo", standoff, []
    for k in range(steps):
        if name == "track":
            X = X0 + radius * ((np.cos(omega * k) - 1.0) * e1 + np.sin(omega * k) * e2)
        else:
            X = X0
        if name == "hold" and k == push_step:
            q = q.copy()
            q[0] += [0.25, 0.0, -0.08]  # pushed away: shorter and bent
            q = np.clip(q.reshape(-1), *map(np.asarray, bounds)).reshape(q.shape)
        T = arm_pose(q)
        left, right = rig.project(X[None], T)
        X_cam_true = np.linalg.solve(T @ rig.T_ee_cam, np.append(X, 1.0))[:3]
        err = left[0] - c
        row = dict(experiment=name, step=k, phase=phase,
                   distance_mm=1e3 * float(np.linalg.norm(X_cam_true)),
                   depth_mm=1e3 * float(X_cam_true[2]), u_err_px=float(err[0]),
                   v_err_px=float(err[1]), pixel_error_px=float(np.hypot(*err)),
                   in_view=int(rig.in_view(left) and rig.in_view(right)))
        # Measurement: noisy pixels -> stereo -> base frame through the commanded pose.
        nl = left + rng.normal(0.0, noise_px, left.shape)
        nr = right + rng.normal(0.0, noise_px, right.shape)
        X_cam = rig.triangulate(nl, nr)[0]
        X_meas = (T @ rig.T_ee_cam @ np.append(X_cam, 1.0))[:3]
        row["measured_distance_mm"] = 1e3 * float(np.linalg.norm(X_cam))
        row["measured_pixel_error_px"] = float(np.hypot(*(nl[0] - c)))
        if name == "approach":
            if phase == "servo":
                phase, d_goal = "point", float(np.linalg.norm(X_cam))
            elif phase == "point" and row["measured_pixel_error_px"] < 1.0:
                phase, d_goal = "approach", standoff
        q_star, ok = desired_configuration(X_meas, rig, q, d_goal, bounds)
        row["ik_ok"] = int(ok)
        rows.append(row)
        if ok:
            q = q + gain * (q_star - q)
    return rows


def settling(rows, standoff_mm, start, dist_tol_mm, px_tol):
    """First step from which every later step is within the tolerances (None if never)."""
    good = [abs(r["distance_mm"] - standoff_mm) <= dist_tol_mm and r["pixel_error_px"] <= px_tol
            for r in rows]
    last_bad = max([i for i, g in enumerate(good) if not g] + [start - 1])
    return None if last_bad >= len(rows) - 1 else last_bad + 1


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--experiments", default=",".join(EXPERIMENTS))
    ap.add_argument("--steps", type=int, default=120, help="control steps per experiment")
    ap.add_argument("--segments", type=int, default=1, choices=(1, 2), help="CC segments")
    ap.add_argument("--noise-px", type=float, default=0.05,
                    help="pixel noise (std, px, per coordinate and camera; a marker centroid)")
    ap.add_argument("--baseline", type=float, default=0.12, help="stereo baseline, m (S1: 0.042-0.17)")
    ap.add_argument("--gain", type=float, default=0.15, help="servo gain (hold, approach)")
    ap.add_argument("--track-gain", type=float, default=0.6, help="servo gain (track)")
    ap.add_argument("--standoff", type=float, default=0.60, help="stand-off distance, m")
    ap.add_argument("--speed", type=float, default=0.003, help="target speed (track), m per step")
    ap.add_argument("--radius", type=float, default=0.08, help="radius of the target's circle, m")
    ap.add_argument("--push-step", type=int, default=10, help="step of the push (hold)")
    ap.add_argument("--dist-tol-mm", type=float, default=1.0)
    ap.add_argument("--px-tol", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-plot", action="store_true")
    args = ap.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rig = StereoRig(baseline=args.baseline)
    rng = np.random.default_rng(args.seed)
    f = float(rig.K[0, 0])
    all_rows, summary = [], {}
    for name in args.experiments.split(","):
        if name not in EXPERIMENTS:
            raise SystemExit(f"unknown experiment {name!r}; choose from {EXPERIMENTS}")
        gain = args.track_gain if name == "track" else args.gain
        rows = run_experiment(name, rig, n_seg=args.segments, steps=args.steps,
                              noise_px=args.noise_px, gain=gain, standoff=args.standoff,
                              speed=args.speed, push_step=args.push_step, radius=args.radius,
                              rng=rng)
        all_rows += rows
        s = dict(gain=gain, steps=args.steps, noise_px=args.noise_px,
                 ik_failures=sum(1 - r["ik_ok"] for r in rows),
                 lost_view=sum(1 - r["in_view"] for r in rows))
        if name == "track":
            lag_mm = 1e3 * args.speed / gain
            s["predicted_lag_px"] = f * args.speed / (gain * args.standoff)
            # Stated bound: the first-order lag plus 1 px for noise and the circle's curvature.
            s["bound_px"] = s["predicted_lag_px"] + 1.0
            tail = rows[len(rows) // 4:]
            s["max_pixel_error_px"] = max(r["pixel_error_px"] for r in tail)
            s["rms_pixel_error_px"] = float(np.sqrt(np.mean([r["pixel_error_px"] ** 2
                                                             for r in tail])))
            s["predicted_lag_mm"] = lag_mm
        else:
            start = args.push_step if name == "hold" else 0
            k = settling(rows, 1e3 * args.standoff, start, args.dist_tol_mm, args.px_tol)
            s["settle_step"] = k
            s["settling_steps"] = None if k is None else k - start
            tail = rows[k:] if k is not None else rows[-10:]
            s["final_distance_error_mm_max"] = max(abs(r["distance_mm"] - 1e3 * args.standoff)
                                                   for r in tail)
            s["final_pixel_error_px_max"] = max(r["pixel_error_px"] for r in tail)
            if name == "hold":
                s["pushed_distance_mm"] = max(r["distance_mm"] for r in rows)
        summary[name] = s
    write_csv(out / "s1_servo.csv", all_rows)
    (out / "s1_summary.json").write_text(json.dumps(summary, indent=2))
    lines = [f"# S1 visual servoing (simulated), {args.segments} segment(s), noise "
             f"{args.noise_px} px, baseline {args.baseline} m", ""]
    table = []
    for name, s in summary.items():
        if name == "track":
            table.append([name, s["gain"], "-", f"max {s['max_pixel_error_px']:.2f} px "
                          f"(bound {s['bound_px']:.2f}, lag {s['predicted_lag_px']:.2f})"])
        else:
            table.append([name, s["gain"], str(s["settling_steps"]),
                          f"|d - d*| <= {s['final_distance_error_mm_max']:.3f} mm, "
                          f"px <= {s['final_pixel_error_px_max']:.3f}"])
    lines.append(markdown_table(["experiment", "gain", f"steps to ±{args.dist_tol_mm} mm and "
                                 f"±{args.px_tol} px", "after settling / tracking"], table))
    (out / "s1_summary.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    plt = None if args.no_plot else try_pyplot()
    if plt is not None:
        names = list(summary)
        fig, axes = plt.subplots(2, len(names), figsize=(4 * len(names), 5), squeeze=False)
        for j, name in enumerate(names):
            rs = [r for r in all_rows if r["experiment"] == name]
            axes[0, j].plot([r["step"] for r in rs], [r["distance_mm"] / 10 for r in rs])
            axes[0, j].axhline(100 * args.standoff, ls=":", c="k")
            axes[0, j].set(title=name, ylabel="distance (cm)")
            axes[1, j].plot([r["step"] for r in rs], [r["u_err_px"] for r in rs], label="u")
            axes[1, j].plot([r["step"] for r in rs], [r["v_err_px"] for r in rs], label="v")
            axes[1, j].set(xlabel="step", ylabel="pixel error")
            axes[1, j].legend()
        fig.tight_layout()
        fig.savefig(out / "s1_servo.png", dpi=100)
        plt.close(fig)
    return summary


if __name__ == "__main__":
    main()
