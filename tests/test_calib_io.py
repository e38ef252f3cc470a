"""OpenCV FileStorage YAML: written by diffcam, read back by cv2.FileStorage and into diffcam cameras."""

import cv2
import numpy as np
import pytest
from calib_helpers import SIZE, synthetic_views

from diffcam.projection import project_points
from fitting.calibrate import calibrate_camera
from fitting.io import read_camera_yaml, read_stereo_yaml, write_camera_yaml, write_stereo_yaml


@pytest.fixture(scope="module")
def result():
    obj, img = synthetic_views(13, seed=0)
    return calibrate_camera(obj, img, SIZE)


def test_camera_yaml_roundtrip_opencv_and_diffcam(result, tmp_path):
    path = str(tmp_path / "camera.yaml")
    write_camera_yaml(path, result)
    fs = cv2.FileStorage(path, cv2.FILE_STORAGE_READ)
    np.testing.assert_array_equal(fs.getNode("camera_matrix").mat(), result.camera_matrix)
    np.testing.assert_array_equal(fs.getNode("distortion_coefficients").mat().ravel(),
                                  result.dist_coeffs)
    assert int(fs.getNode("image_width").real()) == SIZE[0]
    assert int(fs.getNode("image_height").real()) == SIZE[1]
    fs.release()
    cam, size = read_camera_yaml(path)
    assert size == SIZE
    np.testing.assert_array_equal(np.asarray(cam.intrinsics.matrix()), result.camera_matrix)
    X = np.array([[10.0, 20.0, 500.0], [-50.0, 30.0, 700.0]])
    uv = np.asarray(cam.project(X)[0])
    ref = project_points(X, np.zeros(3), np.zeros(3), result.camera_matrix, result.dist_coeffs)
    np.testing.assert_allclose(uv, np.asarray(ref), atol=1e-9)


def test_reads_opencv_written_file_and_errors(tmp_path):
    path = str(tmp_path / "cv.yaml")
    K = np.array([[500.0, 0, 320], [0, 510, 240], [0, 0, 1]])
    fs = cv2.FileStorage(path, cv2.FILE_STORAGE_WRITE)
    fs.write("camera_matrix", K)
    fs.write("distortion_coefficients", np.array([[0.1, -0.05, 0.0, 0.0]]))
    fs.release()
    cam, size = read_camera_yaml(path)
    assert size is None
    np.testing.assert_allclose(np.asarray(cam.distortion.coefficients()), [0.1, -0.05, 0, 0])
    with pytest.raises(FileNotFoundError):
        read_camera_yaml(str(tmp_path / "missing.yaml"))
    fs = cv2.FileStorage(str(tmp_path / "empty.yaml"), cv2.FILE_STORAGE_WRITE)
    fs.write("something", 1)
    fs.release()
    with pytest.raises(ValueError, match="camera_matrix"):
        read_camera_yaml(str(tmp_path / "empty.yaml"))


def test_stereo_yaml_roundtrip(tmp_path):
    from types import SimpleNamespace

    from fitting.stereo_calibrate import essential_fundamental

    K = np.array([[500.0, 0, 320], [0, 510, 240], [0, 0, 1]])
    R = cv2.Rodrigues(np.array([0.01, -0.02, 0.005]))[0]
    T = np.array([-100.0, 1.0, 0.5])
    E, F = essential_fundamental(R, T, K, K)
    res = SimpleNamespace(image_size=SIZE, model="opencv", rms=0.2, camera_matrix_left=K,
                          dist_coeffs_left=np.zeros(5), camera_matrix_right=K,
                          dist_coeffs_right=np.zeros(5), R=R, T=T, E=E, F=F,
                          std_om=np.zeros(3), std_T=np.zeros(3))
    path = str(tmp_path / "rig.yaml")
    write_stereo_yaml(path, res)
    fs = cv2.FileStorage(path, cv2.FILE_STORAGE_READ)
    np.testing.assert_array_equal(fs.getNode("R").mat(), R)
    np.testing.assert_array_equal(fs.getNode("F").mat(), F)
    fs.release()
    rig = read_stereo_yaml(path)
    np.testing.assert_array_equal(rig["T"], T)
    assert rig["image_size"] == SIZE
    np.testing.assert_array_equal(np.asarray(rig["camera_right"].intrinsics.matrix()), K)
