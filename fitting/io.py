"""Calibration files in OpenCV's FileStorage YAML, and reading them back into diffcam cameras.

The layout is the one OpenCV's samples (`calibration.cpp`, `stereo_calib.cpp`) write and most tools
read: `image_width`, `image_height`, `camera_matrix` (3x3), `distortion_coefficients` (1 x k), plus
`distortion_model` ("opencv" or "fisheye"), `rms` and the 1-sigma `std_intrinsics` when known. A rig
holds `camera_matrix_left/right`, `distortion_coefficients_left/right`, `R`, `T`, `E`, `F`
(`X_right = R X_left + T`). Files are written and read by `cv2.FileStorage`, so OpenCV reads them too.
"""

from __future__ import annotations

import os

import numpy as np


def _fs(path, mode):
    import cv2

    if mode == cv2.FILE_STORAGE_WRITE:
        parent = os.path.dirname(os.fspath(path))
        if parent:
            os.makedirs(parent, exist_ok=True)  # `-o out/camera.yaml` on a fresh clone
    fs = cv2.FileStorage(os.fspath(path), mode)
    if not fs.isOpened():
        raise OSError(f"cannot open {path} for {'writing' if mode else 'reading'}")
    return fs


def _write_common(fs, image_size, distortion_model, rms):
    fs.write("image_width", int(image_size[0]))
    fs.write("image_height", int(image_size[1]))
    fs.write("distortion_model", distortion_model)
    if rms is not None:
        fs.write("rms", float(rms))


def write_camera_yaml(path, result=None, *, camera_matrix=None, dist_coeffs=None, image_size=None,
                      model: str = "opencv") -> None:
    """Write one camera: from a `CalibrationResult`, or from `camera_matrix`, `dist_coeffs`,
    `image_size`."""
    import cv2

    if result is not None:
        camera_matrix, dist_coeffs = result.camera_matrix, result.dist_coeffs
        image_size, model = result.image_size, result.model
    if camera_matrix is None or image_size is None:
        raise ValueError("write_camera_yaml needs a result, or camera_matrix and image_size")
    fs = _fs(path, cv2.FILE_STORAGE_WRITE)
    try:
        _write_common(fs, image_size, model, None if result is None else result.rms)
        fs.write("camera_matrix", np.asarray(camera_matrix, float))
        D = np.zeros(0) if dist_coeffs is None else np.asarray(dist_coeffs, float)
        fs.write("distortion_coefficients", D.reshape(1, -1))
        if result is not None:
            fs.write("std_intrinsics", np.asarray(result.std_intrinsics, float).reshape(1, -1))
            fs.write("per_view_errors", np.asarray(result.per_view_errors, float).reshape(1, -1))
    finally:
        fs.release()


def write_stereo_yaml(path, result) -> None:
    """Write a rig from a `StereoCalibrationResult`."""
    import cv2

    fs = _fs(path, cv2.FILE_STORAGE_WRITE)
    try:
        _write_common(fs, result.image_size, result.model, result.rms)
        fs.write("camera_matrix_left", result.camera_matrix_left)
        fs.write("distortion_coefficients_left", result.dist_coeffs_left.reshape(1, -1))
        fs.write("camera_matrix_right", result.camera_matrix_right)
        fs.write("distortion_coefficients_right", result.dist_coeffs_right.reshape(1, -1))
        fs.write("R", result.R)
        fs.write("T", result.T.reshape(3, 1))
        fs.write("E", result.E)
        fs.write("F", result.F)
        fs.write("std_om", result.std_om.reshape(3, 1))
        fs.write("std_T", result.std_T.reshape(3, 1))
    finally:
        fs.release()


def _mat(fs, name, required=True):
    node = fs.getNode(name)
    if node.empty():
        if required:
            raise ValueError(f"the calibration file has no '{name}' entry")
        return None
    m = node.mat()
    if m is None:
        raise ValueError(f"'{name}' is not a matrix")
    return np.asarray(m, float)


def _size_and_model(fs):
    w, h = fs.getNode("image_width"), fs.getNode("image_height")
    size = (int(w.real()), int(h.real())) if not (w.empty() or h.empty()) else None
    m = fs.getNode("distortion_model")
    model = m.string() if not m.empty() else "opencv"
    return size, model or "opencv"


def read_camera_yaml(path):
    """Read a camera file into `(camera, image_size)`: a diffcam `Camera` and `(width, height)`.

    Also reads the `camera_matrix`/`distortion_coefficients` of files written by OpenCV's samples.
    """
    import cv2

    from diffcam.projection import camera_from_opencv

    if not os.path.exists(path):
        raise FileNotFoundError(path)
    fs = _fs(path, cv2.FILE_STORAGE_READ)
    try:
        K = _mat(fs, "camera_matrix")
        D = _mat(fs, "distortion_coefficients", required=False)
        size, model = _size_and_model(fs)
    finally:
        fs.release()
    D = np.zeros(0) if D is None else D.reshape(-1)
    return camera_from_opencv(K, D, model=model), size


def read_stereo_yaml(path) -> dict:
    """Read a rig file: `{"camera_left", "camera_right", "R", "T", "E", "F", "image_size"}`."""
    import cv2

    from diffcam.projection import camera_from_opencv

    if not os.path.exists(path):
        raise FileNotFoundError(path)
    fs = _fs(path, cv2.FILE_STORAGE_READ)
    try:
        out = {k: _mat(fs, k) for k in ("R", "T", "E", "F")}
        out["T"] = out["T"].reshape(3)
        size, model = _size_and_model(fs)
        for side in ("left", "right"):
            K = _mat(fs, f"camera_matrix_{side}")
            D = _mat(fs, f"distortion_coefficients_{side}", required=False)
            D = np.zeros(0) if D is None else D.reshape(-1)
            out[f"camera_{side}"] = camera_from_opencv(K, D, model=model)
    finally:
        fs.release()
    out["image_size"] = size
    return out
