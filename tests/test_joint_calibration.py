"""Joint camera / hand-eye / CC-arm calibration: recovery within 3 sigma, and better than sequential.

The synthetic scenario is the example's (examples/joint_calibration.py), run once for the module.
"""

import functools
import importlib.util
import pathlib
import sys

import numpy as np
import pytest

from fitting.joint_calibration import N_PARAMS, joint_calibration, predict_pixels

EXAMPLES = pathlib.Path(__file__).resolve().parents[1] / "examples"


@functools.cache
def _example():
    spec = importlib.util.spec_from_file_location("_example_joint_calibration",
                                                  EXAMPLES / "joint_calibration.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["_example_joint_calibration"] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def result():
    return _example().run(views=20, noise_px=0.1, test_configs=100, seed=0)


def test_recovers_every_parameter_within_3_sigma(result):
    j = result["joint"]
    assert j.converged, j.reason
    assert np.all(np.isfinite(j.std)) and np.all(j.std > 0)
    z = (j.params - result["theta"]) / j.std
    assert np.all(np.abs(z) <= 3.0), dict(zip(range(N_PARAMS), np.round(z, 2)))
    # The uncertainties are not inflated: the z-scores have about unit variance, and the estimated
    # pixel noise is the simulated one.
    assert 0.2 < np.mean(z**2) < 3.0
    assert j.sigma == pytest.approx(0.1, rel=0.15)


def test_beats_sequential_tip_error(result):
    tip = result["tip_rms_mm"]
    cam = result["camera_rms_mm"]
    assert tip["joint"] < tip["sequential"], tip
    assert cam["joint"] < cam["sequential"], cam


def test_noise_free_is_exact(result):
    # From the sequential start, noise-free pixels give back the truth to numerical precision.
    ex = _example()
    theta = result["theta"]
    rng = np.random.default_rng(1)
    X = ex.board()
    q = ex.sample_configs(theta, 20, X, rng)
    uv = np.asarray(predict_pixels(theta, q, X))
    j = joint_calibration(q, X, uv, result["sequential"])
    assert j.rms < 1e-6
    np.testing.assert_allclose(j.params, theta, rtol=0, atol=1e-6)


def test_bad_input():
    X = np.zeros((4, 3))
    with pytest.raises(ValueError, match="q_cmd"):
        joint_calibration(np.zeros((3, 2)), X, np.zeros((3, 4, 2)), np.zeros(N_PARAMS))
    with pytest.raises(ValueError, match="image_points"):
        joint_calibration(np.zeros((3, 3)), X, np.zeros((3, 5, 2)), np.zeros(N_PARAMS))
    uv = np.zeros((3, 4, 2))
    uv[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        joint_calibration(np.zeros((3, 3)), X, uv, np.zeros(N_PARAMS))
