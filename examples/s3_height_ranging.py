"""S3's Table 1 setting on synthetic images: height-based monocular ranging of a 69 cm green column.

NIKON D7100 (23.5 x 15.6 mm sensor, 6000 x 4000 px, held in portrait so that the column fits) with a
50 mm lens; camera heights 81 and 71 cm; distances 150, 200 and 250 cm. For each set-up the camera
aims its optical axis at a height `x = aim * 69 cm` on the column line: aim 1 puts the top at the
image centre (S3 sec 2), aim < 1 above it (sec 3.1), aim > 1 below it (sec 3.2; out of view at these
distances, so it is evaluated on exact rows only).

Two measurement sources: the exact projected rows (no image), and a rendered image segmented by an
HSV threshold (S3's colour segmentation), whose rows are quantised to half a pixel. Methods: the
exact solve, S3's far approximation (eqs 6 / 9) and near approximation (eqs 7 / 10).

Writes `s3_table.csv`, `s3_summary.md` and (with matplotlib) `s3_errors.png` into `--out`.
"""

from __future__ import annotations

import argparse
import csv
import math
import pathlib
import sys

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from _render import render_column  # noqa: E402

from diffcam import mono, targets  # noqa: E402

METHODS = ("exact", "far", "near")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--scale", type=float, default=1.0,
                    help="resolution scale (1: the D7100's 4000 x 6000 portrait; 0.1 for a quick run)")
    ap.add_argument("--aims", default="1.0,0.75,0.5,1.15", help="comma-separated aim heights / h2")
    ap.add_argument("--distances", default="150,200,250")
    ap.add_argument("--heights", default="81,71")
    ap.add_argument("--noise", type=float, default=2.0, help="image noise (grey levels)")
    args = ap.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    W, H = round(4000 * args.scale), round(6000 * args.scale)
    fov = mono.diagonal_fov(50.0, (23.5, 15.6))
    f = float(mono.focal_px_from_fov(fov, (W, H)))
    cx, cy = (W - 1) / 2, (H - 1) / 2  # the image centre in pixel-centre coordinates
    h2, col_w = 69.0, 8.0
    rows = []
    for h1 in [float(v) for v in args.heights.split(",")]:
        for m in [float(v) for v in args.distances.split(",")]:
            for aim in [float(v) for v in args.aims.split(",")]:
                x = aim * h2
                pitch = math.atan2(h1 - x, m)
                vt, vb = (float(v) for v in mono.project_target_rows(m, h1, h2, pitch, f, cy))
                case = "2 (top at centre)" if aim == 1.0 else ("3.1 (above)" if aim < 1 else
                                                               "3.2 (below)")
                in_view = vt > -0.5 + 2 and vb < H - 0.5 - 2
                sources = [("exact rows", vt, vb)]
                if in_view:
                    half = max(8, int(col_w / 2 * f / m) + 6)
                    img, _ = render_column(camera_height=h1, target_height=h2, distance=m,
                                           pitch=pitch, focal_px=f, cx=cx, cy=cy, rows=(0, H),
                                           cols=(int(cx) - half, int(cx) + half),
                                           column_width=col_w, noise=args.noise)
                    meas = targets.mask_measurements(targets.hsv_mask(img))
                    sources.append(("rendered + HSV", float(meas.top), float(meas.bottom)))
                for src, t, b in sources:
                    for method in METHODS:
                        est, ok = mono.height_range(t, b, camera_height=h1, target_height=h2,
                                                    focal_px=f, cy=cy, method=method,
                                                    return_converged=True)
                        est = float(est) if bool(ok) else float("nan")
                        rows.append(dict(camera_height=h1, distance=m, aim=aim, case=case,
                                         in_view=in_view, source=src, method=method,
                                         v_top=t, v_bottom=b, estimate=est,
                                         rel_error_pct=100 * abs(est - m) / m))
    with open(out / "s3_table.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)

    lines = ["# S3 Table 1 setting (synthetic)", "",
             f"D7100 + 50 mm, {W} x {H} px (portrait), f = {f:.1f} px, FOV = {float(fov):.6f} rad", "",
             "| source | method | aim | mean error % | max error % |", "|---|---|---|---|---|"]
    for src in ("exact rows", "rendered + HSV"):
        for method in METHODS:
            for aim in sorted({r["aim"] for r in rows}):
                e = [r["rel_error_pct"] for r in rows
                     if r["source"] == src and r["method"] == method and r["aim"] == aim]
                if e:
                    lines.append(f"| {src} | {method} | {aim} | {np.nanmean(e):.3g} | "
                                 f"{np.nanmax(e):.3g} |")
    lines += ["", "S3 reports 0.07-3.7 % (mean 1.66 %) on real images of this set-up."]
    (out / "s3_summary.md").write_text("\n".join(lines) + "\n")
    _plot(rows, out / "s3_errors.png")
    print("\n".join(lines))


def _plot(rows, path):
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: no plot (pip install diffcam[plot])")
        return
    fig, ax = plt.subplots(figsize=(7, 4))
    for method in METHODS:
        for src, ls in (("exact rows", "-"), ("rendered + HSV", "--")):
            sel = [r for r in rows if r["method"] == method and r["source"] == src
                   and r["aim"] == 0.5 and r["camera_height"] == rows[0]["camera_height"]]
            if sel:
                ax.semilogy([r["distance"] for r in sel],
                            [max(r["rel_error_pct"], 1e-14) for r in sel], ls, marker="o",
                            label=f"{method}, {src}")
    ax.set_xlabel("distance (cm)")
    ax.set_ylabel("relative error (%)")
    ax.set_title("S3 ranging error, top above centre (aim 0.5)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
