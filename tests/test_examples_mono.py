"""Run the mono examples on small settings and check the numbers in the tables they write."""

import csv
import importlib.util
import math
import pathlib

EXAMPLES = pathlib.Path(__file__).resolve().parents[1] / "examples"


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
