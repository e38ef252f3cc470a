"""Shared helpers of the system examples (s1_servo, joint_calibration, s2..s4 pipelines).

Plain numpy / diffcam glue: the eye-in-hand stereo rig of S1, CSV and Markdown writers, an optional
matplotlib plot. Not part of the package: the examples import it by path.
"""

from __future__ import annotations

import csv
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from diffcam import project_points, undistort_points
from diffcam.rotation import inverse, pose_matrix, rvec_from_matrix
from diffcam.stereo import triangulate_points

# S1 sec 3.1: the left camera's intrinsics (Zhang calibration), a 320 x 240 image.
S1_K = np.array([[236.43976238380526, 0.0, 151.68679331906756],
                 [0.0, 234.86572411007802, 121.06158962347398],
                 [0.0, 0.0, 1.0]])
S1_IMAGE_SIZE = (320, 240)
# Mild barrel distortion (not printed in S1): it makes the pipeline undistort before triangulating.
S1_D = np.array([-0.08, 0.02, 0.0, 0.0, 0.0])


class StereoRig:
    """A rectified-by-construction eye-in-hand stereo pair: both cameras look along +z of the rig.

    The left camera is the reference (`T_ee_cam` is the left camera's pose in the end effector, as S1
    uses the left camera's intrinsics in eq 7); the right one sits `baseline` along the left camera's
    +x, `X_right = X_left - (baseline, 0, 0)`. Both share `K` and `D`.
    """

    def __init__(self, K=S1_K, D=S1_D, baseline=0.12, image_size=S1_IMAGE_SIZE, T_ee_cam=None):
        self.K = np.asarray(K, float)
        self.D = np.asarray(D, float)
        self.baseline = float(baseline)
        self.image_size = tuple(image_size)
        if T_ee_cam is None:
            # The rig centred on the tip axis, 2 cm in front of the tip, a small mounting rotation.
            T_ee_cam = np.asarray(pose_matrix(jnp.array([0.01, -0.015, 0.02]),
                                              jnp.array([-self.baseline / 2, 0.0, 0.02])))
        self.T_ee_cam = np.asarray(T_ee_cam, float)
        # Triangulation in normalised (undistorted) coordinates: P1 = [I | 0], P2 = [I | -B e_x].
        self.P1 = np.hstack([np.eye(3), np.zeros((3, 1))])
        self.P2 = np.hstack([np.eye(3), np.array([[-self.baseline], [0.0], [0.0]])])

    def project(self, X_base, T_base_ee):
        """Noise-free left and right pixels `(N, 2)` of base points for the arm pose `T_base_ee`."""
        left, right = _project_pair(jnp.asarray(X_base), jnp.asarray(T_base_ee),
                                    jnp.asarray(self.T_ee_cam), jnp.asarray(self.K),
                                    jnp.asarray(self.D), self.baseline)
        return np.asarray(left), np.asarray(right)

    def triangulate(self, left, right):
        """Left-camera points `(N, 3)` from matched distorted pixels (undistort, then DLT)."""
        return np.asarray(_triangulate_pair(jnp.asarray(left), jnp.asarray(right),
                                            jnp.asarray(self.K), jnp.asarray(self.D),
                                            jnp.asarray(self.P1), jnp.asarray(self.P2)))

    def in_view(self, px, margin=2.0):
        w, h = self.image_size
        return bool(np.all((px[:, 0] > margin) & (px[:, 0] < w - margin) & (px[:, 1] > margin)
                           & (px[:, 1] < h - margin)))


@jax.jit
def _project_pair(X_base, T_base_ee, T_ee_cam, K, D, baseline):
    T_cam_base = inverse(T_base_ee @ T_ee_cam)
    rv, t = rvec_from_matrix(T_cam_base[:3, :3]), T_cam_base[:3, 3]
    left = project_points(X_base, rv, t, K, D)
    right = project_points(X_base, rv, t - jnp.array([1.0, 0.0, 0.0]) * baseline, K, D)
    return left, right


@jax.jit
def _triangulate_pair(left, right, K, D, P1, P2):
    xl = undistort_points(left, K, D)
    xr = undistort_points(right, K, D)
    return triangulate_points(P1, P2, xl, xr)


def write_csv(path, rows):
    path = pathlib.Path(path)
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.9g}" if isinstance(v, float) else v) for k, v in r.items()})
    return path


def read_csv(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def markdown_table(header, rows):
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        lines.append("| " + " | ".join(f"{v:.4g}" if isinstance(v, float) else str(v) for v in r)
                     + " |")
    return "\n".join(lines)


def try_pyplot():
    """matplotlib.pyplot with the Agg backend, or None when matplotlib is not installed."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    return plt
