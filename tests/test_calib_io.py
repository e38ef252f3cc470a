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


def _cv_write(path, **entries):
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for k, v in entries.items():
        fs.write(k, v)
    fs.release()
    return str(path)


K0 = np.array([[500.0, 0, 320], [0, 510, 240], [0, 0, 1]])


def test_no_distortion_and_fisheye_files(tmp_path):
    # A camera without distortion is written as OpenCV's empty (1 x 0) matrix, which cv2 reads back
    # as None: the reader takes it, diffcam's file and cv2's alike, as no distortion.
    path = str(tmp_path / "none.yaml")
    write_camera_yaml(path, camera_matrix=K0, dist_coeffs=None, image_size=SIZE)
    cam, size = read_camera_yaml(path)
    assert type(cam.distortion).__name__ == "NoDistortion" and size == SIZE
    cam, _ = read_camera_yaml(_cv_write(tmp_path / "cv_none.yaml", camera_matrix=K0,
                                        distortion_coefficients=np.zeros((1, 0))))
    assert type(cam.distortion).__name__ == "NoDistortion"
    # OpenCV's calibration tutorial marks a fisheye camera by `fisheye_model: 1` (and 4 x 1
    # coefficients); read as opencv4 it would be tens of pixels off.
    D = np.array([[0.1], [0.01], [0.001], [0.0001]])
    path = _cv_write(tmp_path / "fe.yaml", camera_matrix=K0, distortion_coefficients=D,
                     fisheye_model=1)
    cam, _ = read_camera_yaml(path)
    X = np.array([[100.0, 50.0, 300.0], [-200.0, 120.0, 250.0]])
    ref = cv2.fisheye.projectPoints(X[:, None], np.zeros(3), np.zeros(3), K0, D)[0][:, 0]
    np.testing.assert_allclose(np.asarray(cam.project(X)[0]), ref, atol=1e-6)
    with pytest.raises(ValueError, match="disagree"):
        read_camera_yaml(_cv_write(tmp_path / "both.yaml", camera_matrix=K0,
                                   distortion_coefficients=D, fisheye_model=1,
                                   distortion_model="opencv"))


def test_ros_camera_info(tmp_path):
    path = tmp_path / "ros.yaml"
    path.write_text(
        "image_width: 640\nimage_height: 480\ncamera_name: cam\n"
        "camera_matrix:\n  rows: 3\n  cols: 3\n  data: [500, 0, 320, 0, 510, 240, 0, 0, 1]\n"
        "distortion_model: plumb_bob\n"
        "distortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [0.1, -0.05, 0.001, 0.002, 0.01]\n")
    cam, size = read_camera_yaml(str(path))
    assert size == SIZE
    np.testing.assert_allclose(np.asarray(cam.intrinsics.matrix()), K0)
    np.testing.assert_allclose(np.asarray(cam.distortion.coefficients()),
                               [0.1, -0.05, 0.001, 0.002, 0.01], rtol=1e-6)
    path.write_text(path.read_text().replace("plumb_bob", "unknown_model"))
    with pytest.raises(ValueError, match="distortion_model 'unknown_model'"):
        read_camera_yaml(str(path))


def test_bad_files_are_named(tmp_path):
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    text = tmp_path / "notes.yaml"
    text.write_text("this is not a calibration\n: [\n")
    for path in (empty, text):
        with pytest.raises(ValueError, match=f"{path.name}: not an OpenCV FileStorage"):
            read_camera_yaml(str(path))
    with pytest.raises(ValueError, match="is a folder"):
        read_camera_yaml(str(tmp_path))
    with pytest.raises(ValueError, match="'camera_matrix' is not a matrix"):
        read_camera_yaml(_cv_write(tmp_path / "str.yaml", camera_matrix="K"))
    with pytest.raises(ValueError, match="camera_matrix"):
        read_camera_yaml(_cv_write(tmp_path / "k2.yaml", camera_matrix=np.eye(2)))
    with pytest.raises(ValueError, match="only one of image_width"):
        read_camera_yaml(_cv_write(tmp_path / "w.yaml", camera_matrix=K0, image_width=640))
    # A rig file given to the camera reader (and the reverse) says which reader to use.
    rig = _cv_write(tmp_path / "rig.yaml", camera_matrix_left=K0, camera_matrix_right=K0,
                    R=np.eye(3), T=np.array([[-100.0], [0], [0]]))
    with pytest.raises(ValueError, match="read_stereo_yaml"):
        read_camera_yaml(rig)
    with pytest.raises(ValueError, match="read_camera_yaml"):
        read_stereo_yaml(_cv_write(tmp_path / "mono.yaml", camera_matrix=K0))
    # ... and without E and F, the rig's are computed from R, T and the cameras.
    out = read_stereo_yaml(rig)
    np.testing.assert_allclose(out["E"], [[0, 0, 0], [0, 0, 100], [0, -100, 0]])
    for name, R, T in (("R", np.eye(2), np.zeros(3)), ("R", np.full((3, 3), np.nan), np.zeros(3)),
                       ("T", np.eye(3), np.ones(4))):
        bad = _cv_write(tmp_path / "bad_rig.yaml", camera_matrix_left=K0, camera_matrix_right=K0,
                        R=R, T=T)
        with pytest.raises(ValueError, match=f"{name} must be"):
            read_stereo_yaml(bad)


def test_writer_checks_the_camera(tmp_path):
    path = str(tmp_path / "x.yaml")
    for kw, match in ((dict(camera_matrix=np.eye(2)), r"camera_matrix must have shape \(3, 3\)"),
                      (dict(camera_matrix=K0, dist_coeffs=[0.1, 0.2, 0.3]), "takes 4, 5, 8, 12 or 14"),
                      (dict(camera_matrix=K0, dist_coeffs=np.zeros(5), model="fisheye"),
                       "exactly 4 coefficients"),
                      (dict(camera_matrix=K0, model="plumb_bob"), "model must be"),
                      (dict(camera_matrix=K0, image_size=(640,)), "image_size must be")):
        with pytest.raises((TypeError, ValueError), match=match):
            write_camera_yaml(path, **{"image_size": SIZE, **kw})
    import os

    assert not os.path.exists(path)
