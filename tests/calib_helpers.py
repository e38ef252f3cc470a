"""Synthetic chessboard views and the real data sets shared by the calibration tests and benchmark."""

from __future__ import annotations

import functools
import json
import os

import cv2
import numpy as np

DATA = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "data", "calib")
BOUGUET = os.path.join(DATA, "bouguet_stereo")
ZHANG = os.path.join(DATA, "zhang1998")
K_TRUE = np.array([[800.0, 0.0, 330.0], [0.0, 790.0, 245.0], [0.0, 0.0, 1.0]])
D_TRUE = np.array([-0.25, 0.1, 0.001, -0.0005, 0.0])
SIZE = (640, 480)


def board(w=9, h=6, s=30.0):
    g = np.mgrid[0:w, 0:h].T.reshape(-1, 2) * s
    return np.c_[g, np.zeros(len(g))]


def synthetic_poses(n_views, seed=0, K=K_TRUE, D=D_TRUE, tilt=0.35):
    """Random board poses whose whole board projects inside the image."""
    rng = np.random.default_rng(seed)
    X = board()
    c = X.mean(0)
    poses = []
    while len(poses) < n_views:
        r = rng.normal(size=3) * tilt
        t = np.array([rng.uniform(-80, 80), rng.uniform(-60, 60), rng.uniform(450, 800)])
        R = cv2.Rodrigues(r)[0]
        t = t - R @ c
        p, _ = cv2.projectPoints(X, r, t, K, D)
        p = p[:, 0]
        if p.min() < 5 or p[:, 0].max() > SIZE[0] - 5 or p[:, 1].max() > SIZE[1] - 5:
            continue
        poses.append((r, t))
    return poses


def synthetic_views(n_views, seed=0, noise=0.2, K=K_TRUE, D=D_TRUE, poses=None):
    """Object and image points (float32-representable, so OpenCV sees identical corners)."""
    rng = np.random.default_rng(seed + 1000)
    X = board()
    poses = synthetic_poses(n_views, seed, K, D) if poses is None else poses
    obj, img = [], []
    for r, t in poses:
        p, _ = cv2.projectPoints(X, r, t, K, D)
        p = p[:, 0] + rng.normal(size=(len(X), 2)) * noise
        obj.append(X.astype(np.float32).astype(float))
        img.append(p.astype(np.float32).astype(float))
    return obj, img


def f32(views):
    return [np.asarray(v, np.float32) for v in views]


TIGHT = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 1000, 1e-15)


@functools.cache
def bouguet_corners():
    """Corners of the 13 Bouguet pairs (findChessboardCornersSB + cornerSubPix, window 7)."""
    from fitting.corners import find_chessboard_corners

    left = find_chessboard_corners(os.path.join(BOUGUET, "left*.jpg"), (9, 6), window=7,
                                   progress=False)
    right = find_chessboard_corners(os.path.join(BOUGUET, "right*.jpg"), (9, 6), window=7,
                                    progress=False)
    il = [p.astype(np.float32).astype(float) for p in left.image_points]
    ir = [p.astype(np.float32).astype(float) for p in right.image_points]
    return left, right, il, ir


def bouguet_reference():
    with open(os.path.join(BOUGUET, "reference_results.json")) as f:
        return json.load(f)["published_bouguet_14_pairs"]


def zhang_data():
    M = np.loadtxt(os.path.join(ZHANG, "Model.txt")).reshape(-1, 2)
    obj = np.c_[M, np.zeros(len(M))]
    img = [np.loadtxt(os.path.join(ZHANG, f"data{i}.txt")).reshape(-1, 2) for i in range(1, 6)]
    with open(os.path.join(ZHANG, "reference_results.json")) as f:
        ref = json.load(f)["published"]
    return [obj] * 5, img, ref
