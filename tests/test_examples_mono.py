"""Run the mono examples on small settings and check the numbers in the tables they write.

The examples run in this process through their `main(argv)` (no subprocess), each module loaded
once, so their module-level jitted functions and JAX's compilation cache are shared between runs.
"""

import csv
import functools
import importlib.util
import math
import pathlib

import numpy as np
import pytest

EXAMPLES = pathlib.Path(__file__).resolve().parents[1] / "examples"


@functools.cache
def _load(name):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _rows(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def test_s3_example(tmp_path):
    _load("s3_height_ranging").main(["--out", str(tmp_path), "--scale", "0.1", "--aims",
                                      "0.5,0.75,1.15", "--distances", "150,250"])
    rows = _rows(tmp_path / "s3_table.csv")
    assert (tmp_path / "s3_summary.md").exists()
    pick = lambda src, method, aim: [float(r["rel_error_pct"]) for r in rows if r["source"] == src
                                     and r["method"] == method and float(r["aim"]) == aim]
    # Exact rows: the exact solve is exact (<= 1e-6 relative, i.e. 1e-4 %).
    exact = [float(r["rel_error_pct"]) for r in rows if r["source"] == "exact rows"
             and r["method"] == "exact"]
    assert len(exact) == 12 and max(exact) < 1e-4
    # S3's far approximation (eqs 6 / 9): percent-level with the top above the centre (aim 0.5:
    # 2-11 %, aim 0.75: 0.5-4 %), small below it; the near one (eqs 7 / 10) is far off here.
    assert all(2.0 < e < 11.0 for e in pick("exact rows", "far", 0.5))
    assert all(0.5 < e < 4.0 for e in pick("exact rows", "far", 0.75))
    assert all(e < 1.0 for e in pick("exact rows", "far", 1.15))
    assert all(e > 10.0 for e in pick("exact rows", "near", 0.5))
    # Rendered at 400 x 600 px and HSV-segmented: half-pixel row quantisation only.
    rendered = pick("rendered + HSV", "exact", 0.5) + pick("rendered + HSV", "exact", 0.75)
    assert len(rendered) >= 4 and max(rendered) < 1.0 and not any(math.isnan(e) for e in rendered)


def test_s1_example(tmp_path):
    _load("s1_disparity_curve").main(["--out", str(tmp_path), "--step", "10", "--samples", "2"])
    rows = _rows(tmp_path / "s1_errors.csv")
    assert (tmp_path / "s1_summary.md").exists()
    z = [float(r["distance_cm"]) for r in rows]
    assert min(z) > 11.0  # the blind region (disparity beyond the search range) is dropped
    inv = [float(r["inverse_rel_error_pct"]) for r in rows]
    lin = [float(r["linear_rel_error_pct"]) for r in rows]
    # The physical inverse model fits to about 1 %; a straight line cannot follow 1/z.
    assert max(inv) < 3.0
    assert sum(lin) / len(lin) > 10 * sum(inv) / len(inv)


# Small settings shared by both S2 runs (same shapes, so the second run compiles nothing).
S2_SMALL = ["--scale", "0.25", "--px-per-cm", "3", "--frames", "6", "--window", "4",
            "--trials", "5"]


def test_s2_example_exact_data(tmp_path):
    # No network error, untilted camera, exact clicks: the whole chain (render, perspective
    # correction, MiDaS' random per-frame scale and shift, min-max normalisation, read-out, moving
    # average) leaves X an exact affine function of the inverse depth.
    _load("s2_relative_depth").main(["--out", str(tmp_path), *S2_SMALL, "--noise", "0", "--bias",
                                     "0", "--tilt", "0", "--click-noise", "0", "--no-plot"])
    rows = _rows(tmp_path / "s2_trials.csv")
    cal = [r for r in rows if r["phase"] == "calibration"]
    test = [r for r in rows if r["phase"] == "test"]
    assert len(cal) == 6 and len(test) == 4 * 5
    # So the scale-shift model 1/d = s X + t fits and predicts to rounding error ...
    ss = [float(r["error_scale-shift_cm"]) for r in rows]
    assert max(ss) < 1e-9, max(ss)
    # ... and S2's quadratic in X has exactly the error of a quadratic fit of d against 1/d on the
    # calibration distances (a quadratic fit is invariant under affine maps of X), computed here
    # independently with numpy: nonzero but well below S2's errors.
    d_cal = np.array([float(r["distance_cm"]) for r in cal])
    c = np.polyfit(1.0 / d_cal, d_cal, 2)
    d = np.array([float(r["distance_cm"]) for r in test])
    want = np.abs(np.polyval(c, 1.0 / d) - d)
    got = np.array([float(r["error_quadratic_cm"]) for r in test])
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-9)
    assert 0.05 < want.max() < 0.1 and want.min() > 1e-3


def test_s2_example_noisy(tmp_path):
    mod = _load("s2_relative_depth")
    with pytest.raises(SystemExit) as e:
        mod.main(["--help"])
    assert e.value.code == 0
    mod.main(["--out", str(tmp_path), *S2_SMALL])
    rows = _rows(tmp_path / "s2_trials.csv")
    summ = _rows(tmp_path / "s2_summary.csv")
    assert "| 15 | quadratic | 5 |" in (tmp_path / "s2_summary.md").read_text()
    test = [r for r in rows if r["phase"] == "test"]
    # The summary's max / min / RMSE are those of the per-trial errors.
    for s in summ:
        e = np.array([float(r[f"error_{s['model']}_cm"]) for r in test
                      if float(r["height_cm"]) == float(s["height_cm"])])
        assert e.size == int(s["n"]) == 5
        np.testing.assert_allclose([float(s["max_error_cm"]), float(s["min_error_cm"]),
                                    float(s["rmse_cm"])],
                                   [e.max(), e.min(), np.sqrt(np.mean(e**2))], rtol=1e-12)
        # S2's Table 3 RMSEs are those of its Table 2 errors (checks the transcribed numbers).
        assert abs(float(s["s2_table2_rmse_cm"]) - float(s["s2_table3_rmse_cm"])) < 1e-3
    for model in ("quadratic", "scale-shift"):
        e = np.array([float(r[f"error_{model}_cm"]) for r in test])
        eu = np.array([float(r[f"error_{model}_unfiltered_cm"]) for r in test])
        rmse, rmse_u = np.sqrt(np.mean(e**2)), np.sqrt(np.mean(eu**2))
        # With the default network error the height error is of S2's size (RMSE 0.46-0.64 cm;
        # within a factor of 2 here) ...
        assert 0.23 < rmse < 1.3, (model, rmse)
        # ... and the moving average over frames reduces it.
        assert rmse < 0.9 * rmse_u, (model, rmse, rmse_u)
    assert (tmp_path / "s2_errors.png").exists()
