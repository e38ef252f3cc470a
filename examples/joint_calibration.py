"""Joint camera / hand-eye / CC-arm calibration on synthetic chessboard views, vs the sequential one.

An eye-in-hand camera (a wide-angle lens, mild k1/k2 distortion) on the tip of one CC segment views a
fixed 9 x 6 chessboard (3 cm squares) about 1 m above the arm's base from `--views` random commanded
configurations. The arm is miscalibrated: actuated length `1.03 l - 8 mm`, bending `0.94 alpha`.
Corners get Gaussian noise `--noise-px`.

Two calibrations of the same views:

- sequential: `fitting.calibrate_camera` (fx, fy, cx, cy, k1, k2 and per-view board poses), then
  `fitting.hand_eye.calibrate_hand_eye` with the nominal arm poses, then the arm corrections from
  the tip positions these imply;
- joint (`fitting.joint_calibration.joint_calibration`, started from the sequential result): all 21
  parameters on the pixel residuals, with covariance.

Reported: each parameter's truth, estimate, sigma and z = (estimate - truth) / sigma; the RMS
tip-position and camera-position errors on `--test-configs` fresh configurations. Writes
`joint_params.csv`, `joint_summary.json` and `joint_summary.md` into `--out`.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from _systems import markdown_table, write_csv  # noqa: E402

from diffcam.rotation import pose_matrix  # noqa: E402
from fitting.joint_calibration import (  # noqa: E402
    PARAM_NAMES,
    _view_poses,
    arm_pose,
    joint_calibration,
    pack,
    predict_pixels,
    sequential_calibration,
    simulate_views,
    tip_position,
)

IMAGE_SIZE = (640, 480)
# A wide-angle camera (about 94 x 77 degrees): the board must stay in view while the arm bends by up
# to ~1 rad, which the length offset needs to be told apart from the hand-eye offset along the tip
# axis (they differ only by the sideways shift l_0 (1 - cos a) / a vs sin a).
K_TRUE = np.array([[300.0, 0.0, 322.0], [0.0, 298.0, 236.0], [0.0, 0.0, 1.0]])
TRUE_CORRECTIONS = (1.03, -0.008, 0.94)


def board(cols=9, rows=6, square=0.03):
    j, i = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    return np.stack([i.ravel() * square, j.ravel() * square, np.zeros(i.size)], axis=1)


def truth():
    K = K_TRUE
    T_ee_cam = np.asarray(pose_matrix(jnp.array([0.01, -0.015, 0.02]), jnp.array([-0.06, 0.0, 0.02])))
    # Board facing down at the arm (its z axis towards the base), centred about 1 m up, tilted.
    T_base_board = np.asarray(pose_matrix(jnp.array([np.pi - 0.05, 0.08, 0.03]),
                                          jnp.array([-0.12, 0.075, 0.9])))
    return pack(K, [-0.08, 0.02], T_ee_cam, T_base_board, TRUE_CORRECTIONS)


_predict = jax.jit(predict_pixels)
_view_poses = jax.jit(_view_poses)


def sample_configs(theta, n, X, rng, margin=5.0, alpha_max=1.3):
    """`n` commanded configurations from which every board corner is in the image."""
    out = []
    w, h = IMAGE_SIZE
    for _ in range(50):
        q = np.stack([rng.uniform(0.05, alpha_max, 256), rng.uniform(-np.pi, np.pi, 256),
                      rng.uniform(0.30, 0.48, 256)], axis=1)
        # The whole board at least 10 cm in front of the camera and inside the image (corners behind
        # it project to NaN). One batch shape for every round: one compilation of `_predict`.
        T = np.asarray(_view_poses(jnp.asarray(theta), jnp.asarray(q)))
        Z = np.einsum("mj,nj->mn", T[:, 2, :3], X) + T[:, 2, 3:4]
        front = np.all(Z > 0.1, axis=1)
        uv = np.asarray(_predict(jnp.asarray(theta), jnp.asarray(q), jnp.asarray(X)))
        ok = front & np.all(np.isfinite(uv) & (uv > margin) & (uv < np.array([w, h]) - margin),
                            axis=(1, 2))
        out += list(q[ok])
        if len(out) >= n:
            return np.array(out[:n])
    raise RuntimeError(f"found only {len(out)} configurations that see the whole board")


def tip_errors(params, theta, q_test):
    """RMS tip-position and camera-position errors (mm) on test configurations."""
    p_est = np.asarray(tip_position(jnp.asarray(q_test), jnp.asarray(params[18:21])))
    p_true = np.asarray(tip_position(jnp.asarray(q_test), jnp.asarray(theta[18:21])))
    cam = lambda th: (np.asarray(arm_pose(jnp.asarray(q_test), jnp.asarray(th[18:21])))
                      @ np.asarray(pose_matrix(jnp.asarray(th[6:9]), jnp.asarray(th[9:12]))))
    c_est, c_true = cam(params)[:, :3, 3], cam(theta)[:, :3, 3]
    rms = lambda d: float(1e3 * np.sqrt(np.mean(np.sum(d * d, axis=1))))
    return rms(p_est - p_true), rms(c_est - c_true)


def run(views=12, noise_px=0.2, test_configs=200, seed=0):
    rng = np.random.default_rng(seed)
    theta = truth()
    X = board()
    q = sample_configs(theta, views, X, rng)
    uv = simulate_views(theta, q, X, noise_px, rng)
    seq, stages = sequential_calibration(q, X, uv, IMAGE_SIZE)
    joint = joint_calibration(q, X, uv, seq)
    q_test = sample_configs(theta, test_configs, X, rng) if test_configs else q
    tip_seq, cam_seq = tip_errors(seq, theta, q_test)
    tip_joint, cam_joint = tip_errors(joint.params, theta, q_test)
    z = (joint.params - theta) / joint.std
    return dict(theta=theta, sequential=seq, joint=joint, z=z, stages=stages,
                tip_rms_mm={"sequential": tip_seq, "joint": tip_joint},
                camera_rms_mm={"sequential": cam_seq, "joint": cam_joint})


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--views", type=int, default=12, help="commanded configurations (images)")
    ap.add_argument("--noise-px", type=float, default=0.2, help="corner noise (std, px)")
    ap.add_argument("--test-configs", type=int, default=200, help="configurations for tip errors")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    res = run(args.views, args.noise_px, args.test_configs, args.seed)
    j = res["joint"]
    rows = [dict(name=n, truth=float(t), sequential=float(s), joint=float(e), sigma=float(sd),
                 z=float(z)) for n, t, s, e, sd, z in zip(PARAM_NAMES, res["theta"],
                                                          res["sequential"], j.params, j.std,
                                                          res["z"])]
    write_csv(out / "joint_params.csv", rows)
    summary = dict(views=args.views, noise_px=args.noise_px, seed=args.seed,
                   converged=j.converged, reason=j.reason, iterations=j.iterations, rms_px=j.rms,
                   sigma_px=j.sigma, max_abs_z=float(np.max(np.abs(res["z"]))),
                   mean_z2=float(np.mean(res["z"] ** 2)), tip_rms_mm=res["tip_rms_mm"],
                   camera_rms_mm=res["camera_rms_mm"],
                   sequential_camera_rms_px=float(res["stages"]["camera"].rms))
    (out / "joint_summary.json").write_text(json.dumps(summary, indent=2))
    md = [f"# Joint calibration, {args.views} views, noise {args.noise_px} px", "",
          markdown_table(["parameter", "truth", "sequential", "joint", "sigma", "z"],
                         [[r["name"], r["truth"], r["sequential"], r["joint"], r["sigma"], r["z"]]
                          for r in rows]), "",
          markdown_table(["", "sequential", "joint"],
                         [["tip RMS (mm)", res["tip_rms_mm"]["sequential"], res["tip_rms_mm"]["joint"]],
                          ["camera RMS (mm)", res["camera_rms_mm"]["sequential"],
                           res["camera_rms_mm"]["joint"]]])]
    (out / "joint_summary.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return summary


if __name__ == "__main__":
    main()
