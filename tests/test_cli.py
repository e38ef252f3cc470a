"""The `diffcam` command on the bundled Bouguet images (in-process, so the solver compiles once)."""

import json
import os

import cv2
import numpy as np
import pytest
from calib_helpers import BOUGUET, bouguet_reference

from fitting.cli import COMMANDS, main


@pytest.fixture(autouse=True)
def _no_persistent_cache(monkeypatch):
    monkeypatch.setenv("DIFFCAM_NO_CACHE", "1")  # tests must not write to the user's cache


def test_calibrate_bundled_images_json_yaml_plot(tmp_path, capsys):
    out = str(tmp_path / "new" / "camera.yaml")  # (a folder that -o creates, as out/ on a clone)
    plot = str(tmp_path / "res")  # no extension: PNG, and the summary names the file written
    rc = main(["calibrate", os.path.join(BOUGUET, "left*.jpg"), "--pattern", "9x6", "--square",
               "30", "--window", "7", "--fix", "k3", "-o", out, "--json", "--plot", plot,
               "--no-progress"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    obj = json.loads(captured.out)  # stdout is exactly one JSON object
    for key in ("rms", "camera_matrix", "dist_coeffs", "std_intrinsics", "per_view_errors",
                "image_size", "views_used", "views_skipped"):
        assert key in obj
    assert len(obj["views_used"]) == 13 and obj["views_skipped"] == []
    assert "rms" in captured.err and "fx" in captured.err  # the human summary went to stderr
    # k3 is held: no sigma of 0 for it, and the verdict says "converged" once
    assert "k3 =            0  (fixed)" in captured.err and "± 0 " not in captured.err
    assert "converged (converged" not in captured.err and "; converged: " in captured.err
    ref = bouguet_reference()["individual_calibrations_loaded (Calib_Results_left/right.mat)"]
    K = np.array(obj["camera_matrix"])
    assert abs(K[0, 0] - ref["left"]["fc"][0]) <= ref["left"]["fc_pm"][0]
    fs = cv2.FileStorage(out, cv2.FILE_STORAGE_READ)
    np.testing.assert_allclose(fs.getNode("camera_matrix").mat(), K)
    fs.release()
    assert os.path.getsize(plot + ".png") > 10_000 and f"wrote {plot}.png" in captured.err


def test_summary_lines():
    # The human summary: a held parameter says so instead of "± 0", a tied fy says what is held
    # (and is held outright when fx is), and the verdict does not repeat itself.
    import io

    from fitting.cli import _fmt_std, _status

    out = io.StringIO()
    _fmt_std(("fx", "fy", "k3"), (500.0, 505.0, 0.0), (0.4, 0.41, 0.0), out, {"fy", "k3"}, True)
    _fmt_std(("fx", "fy"), (500.0, 505.0), (0.0, 0.0), out, {"fx", "fy"}, True)
    lines = out.getvalue().splitlines()
    assert lines[0].endswith("± 0.4 (1σ)") and lines[1].endswith("± 0.41 (1σ; fy / fx fixed)")
    assert lines[2].endswith("0  (fixed)") and lines[3].endswith("(fixed)")
    assert lines[4].endswith("(fixed)")
    assert _status(True, "converged: x") == "converged: x"
    assert _status(False, "not converged: reached max_iter iterations") == (
        "NOT CONVERGED: reached max_iter iterations")
    assert _status(False, "not determined: singular") == "NOT DETERMINED: singular"
    assert _status(False, "converged: x") == "NOT CONVERGED (converged: x)"


def test_bad_arguments(tmp_path, capsys):
    assert main(["calibrate", str(tmp_path / "none*.png"), "--pattern", "9x6", "--square",
                 "30"]) == 2
    assert "no images" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["calibrate", "x.png", "--square", "30"])  # --pattern is required
    assert main([]) == 2
    assert set(COMMANDS) >= {"calibrate", "calibrate-stereo"}
    # Mistakes on the command line are named before any image is read (they came after the
    # detection and the solve, or as OpenCV's traceback, before).
    left = os.path.join(BOUGUET, "left*.jpg")
    (tmp_path / "f.txt").write_text("a file, not a folder")
    for extra, match in [(["--pattern", "2x6"], "at least 3 x 3"),
                         (["--square", "0"], "--square must be a positive"),
                         (["--window", "-3"], "--window must be >= 0"),
                         (["--fix", "fx"], "cannot hold the focal length"),
                         (["-o", str(tmp_path)], "is a folder"),
                         (["-o", str(tmp_path / "f.txt" / "x.yaml")], "not a writable folder")]:
        args = ["calibrate", left, "--pattern", "9x6", "--square", "30", "--no-progress", *extra]
        assert main(args) == 2, extra
        err = capsys.readouterr().err
        assert match in err and "skipped" not in err, (extra, err)
    # Files that are not images are not "no board found".
    for name in ("a.jpg", "b.png"):
        (tmp_path / name).write_text("not an image")
    assert main(["calibrate", str(tmp_path), "--pattern", "9x6", "--square", "30",
                 "--no-progress"]) == 2
    assert "none of the 2 files could be read as an image" in capsys.readouterr().err


def test_image_size_is_the_most_common(tmp_path, capsys):
    # A thumbnail first in sorted order once set the size and skipped every real image.
    from fitting.corners import find_chessboard_corners

    files = sorted(p for p in os.listdir(BOUGUET) if p.startswith("left"))[:3]
    small = cv2.resize(cv2.imread(os.path.join(BOUGUET, files[0])), (320, 240))
    cv2.imwrite(str(tmp_path / "a_thumb.png"), small)
    big = cv2.resize(cv2.imread(os.path.join(BOUGUET, files[1])), (960, 720))
    cv2.imwrite(str(tmp_path / "z_big.png"), big)  # (neither the first, nor the last, nor the largest)
    for f in files:
        os.symlink(os.path.join(BOUGUET, f), tmp_path / f)
    det = find_chessboard_corners(str(tmp_path), (9, 6), window=7, progress=False)
    assert det.image_size == (640, 480) and len(det.used) == 3
    assert [os.path.basename(p) for p, _ in det.skipped] == ["a_thumb.png", "z_big.png"]
    assert all("differs" in why for _, why in det.skipped)
    # Stereo takes one image size for both cameras: left and right of different sizes are an error.
    right = tmp_path / "right"
    right.mkdir()
    for f in files:
        img = cv2.imread(os.path.join(BOUGUET, f.replace("left", "right")))
        cv2.imwrite(str(right / f.replace(".jpg", ".png")), cv2.resize(img, (960, 720)))
    rc = main(["calibrate-stereo", "--left", *[str(tmp_path / f) for f in files], "--right",
               str(right), "--pattern", "9x6", "--square", "30", "--no-progress"])
    assert rc == 2 and "one image size for both cameras" in capsys.readouterr().err


def test_calibrate_stereo_json(capsys):
    rc = main(["calibrate-stereo", "--left", os.path.join(BOUGUET, "left*.jpg"), "--right",
               os.path.join(BOUGUET, "right*.jpg"), "--pattern", "9x6", "--square", "30",
               "--window", "7", "--fix", "k3", "--json", "--no-progress"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    obj = json.loads(captured.out)
    assert "k3 =            0  (fixed)" in captured.err and "± 0 " not in captured.err
    g = bouguet_reference()["after_global_stereo_optimisation (7 iterations)"]
    assert np.all(np.abs(np.array(obj["T"]) - g["T_mm"]) <= g["T_pm"])
    for key in ("camera_matrix_left", "camera_matrix_right", "dist_coeffs_left", "R", "E", "F",
                "std_skew_left", "std_skew_right"):
        assert key in obj


def test_example_subcommand_runs_a_seed_system(tmp_path):
    # `diffcam example NAME ...` runs examples/NAME.py's main with the remaining arguments.
    import csv

    from fitting.cli import main

    assert main(["example", "s3_pipeline", "--out", str(tmp_path), "--scale", "0.1"]) == 0
    with open(tmp_path / "s3_pipeline.csv") as f:
        rows = {r["method"]: r for r in csv.DictReader(f)}
    assert abs(float(rows["exact"]["estimate_cm"]) - 200.0) <= float(rows["exact"]["row_bound_cm"])
    assert (tmp_path / "s3_annotated.png").exists()
