"""Run the S1 servo example in-process on small settings and check the numbers it writes (S2
picking and the S3 / S4 pipelines are in test_seed_pipelines.py).

Each example is loaded once through its `main(argv)` (no subprocess), so its module-level jitted
functions are compiled once for the whole file.
"""

import csv
import json

import numpy as np
import pytest

from fitting.cli import load_example

_load = load_example  # examples/NAME.py, imported once per session


def _rows(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def _col(rows, key):
    return np.array([float(r[key]) for r in rows])


@pytest.fixture(scope="module")
def s1_out(tmp_path_factory):
    out = tmp_path_factory.mktemp("s1")
    _load("s1_servo").main(["--out", str(out), "--steps", "80", "--no-plot"])
    return out


def test_s1_hold_settles_at_standoff(s1_out):
    rows = [r for r in _rows(s1_out / "s1_servo.csv") if r["experiment"] == "hold"]
    d, px = _col(rows, "distance_mm"), _col(rows, "pixel_error_px")
    push = 10
    # Before the push: at 60 cm. The push really moves the arm away (> 4 cm).
    assert abs(d[push - 1] - 600.0) < 1.0 and d[push] > 640.0
    # Stated: within 40 steps of the push (noise 0.05 px, gain 0.15), and from then on every step
    # holds 600 mm +- 1 mm (true distance) with the target within 1 px of the principal point.
    ok = (np.abs(d - 600.0) <= 1.0) & (px <= 1.0)
    settle = push + 40
    assert np.all(ok[settle:]), (np.abs(d[settle:] - 600).max(), px[settle:].max())
    # ... but not trivially: the noise reaches the arm (the distance is not exactly 600 mm).
    assert np.abs(d[settle:] - 600.0).max() > 0.05
    assert all(r["ik_ok"] == "1" and r["in_view"] == "1" for r in rows)


def test_s1_track_within_bound(s1_out):
    rows = [r for r in _rows(s1_out / "s1_servo.csv") if r["experiment"] == "track"]
    summary = json.loads((s1_out / "s1_summary.json").read_text())["track"]
    px = _col(rows, "pixel_error_px")[len(rows) // 4:]
    # The stated bound: first-order lag f v / (g d*) plus 1 px.
    f, v, g, dstar = 236.43976238380526, 0.003, 0.6, 0.6
    lag = f * v / (g * dstar)
    assert summary["bound_px"] == pytest.approx(lag + 1.0)
    assert px.max() <= lag + 1.0
    # The lag is real and matches the first-order model within 15 %.
    assert abs(np.median(px) - lag) < 0.15 * lag
    assert all(r["in_view"] == "1" for r in rows)


def test_s1_approach_points_then_reaches_standoff(s1_out):
    rows = [r for r in _rows(s1_out / "s1_servo.csv") if r["experiment"] == "approach"]
    d, px = _col(rows, "distance_mm"), _col(rows, "pixel_error_px")
    phase = [r["phase"] for r in rows]
    assert d[0] > 790.0 and px[0] > 40.0
    # Pointing first: the target is centred before the approach starts, at about the start distance.
    k = phase.index("approach")
    assert px[k - 1] < 1.5 and abs(d[k - 1] - d[0]) < 5.0
    # Stated: settled (+-1 mm, +-1 px) within 65 steps from the start.
    ok = (np.abs(d - 600.0) <= 1.0) & (px <= 1.0)
    assert np.all(ok[65:])


def test_s1_two_segments(tmp_path):
    _load("s1_servo").main(["--out", str(tmp_path), "--steps", "50", "--segments", "2",
                            "--experiments", "hold", "--no-plot"])
    rows = _rows(tmp_path / "s1_servo.csv")
    d, px = _col(rows, "distance_mm"), _col(rows, "pixel_error_px")
    assert d[10] > 640.0
    assert np.all(np.abs(d[40:] - 600.0) <= 1.0) and np.all(px[40:] <= 1.0)


def test_s1_rejects_unknown_experiment(tmp_path):
    with pytest.raises(SystemExit):
        _load("s1_servo").main(["--out", str(tmp_path), "--experiments", "dance"])
