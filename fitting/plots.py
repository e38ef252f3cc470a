"""Diagnostic plots of a calibration (matplotlib, the optional `plot` extra).

`plot_residuals` draws each corner's re-projection error as an arrow at its pixel position (scaled up so
that sub-pixel errors are visible; a systematic pattern, e.g. radial, means the lens model is too
simple) beside a bar chart of the per-view RMS (a view far above the rest is a bad detection).
"""

from __future__ import annotations

import numpy as np


def _pyplot():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("plots need matplotlib: pip install matplotlib, or pip install -e "
                          "'.[plot]' in the diffcam repository") from e
    return plt


def plot_residuals(result, image_points, path=None, *, scale: float | None = None, title=None):
    """Residual vectors over the image and per-view RMS of a `CalibrationResult`.

    **Arguments:**

    - `result`: a `CalibrationResult`; `image_points`: the per-view detected pixels it was fitted to.
    - `path`: where to save the figure (PNG, PDF, ...); None returns the figure unsaved.
    - `scale`: arrow magnification (default: 10% of the image width for the largest error).

    **Returns:** the matplotlib figure.
    """
    plt = _pyplot()
    w, h = result.image_size
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(13, 5), gridspec_kw={"width_ratios": [3, 2]})
    res = [np.asarray(r) for r in result.residuals]
    # (The inliers' largest: a rejected corner's residual, drawn as a cross, does not set the scale.)
    big = max((float(np.max(np.linalg.norm(r[inl], axis=1))) for r, inl in zip(res, result.inliers)
               if np.any(inl)), default=1.0)
    s = scale if scale is not None else 0.1 * w / max(big, 1e-12)
    cmap = plt.get_cmap("tab20")
    for i, (p, r, inl) in enumerate(zip(image_points, res, result.inliers, strict=True)):
        p = np.asarray(p).reshape(-1, 2)
        c = cmap(i % 20)
        ax.quiver(p[inl, 0], p[inl, 1], s * r[inl, 0], s * r[inl, 1], color=c, angles="xy",
                  scale_units="xy", scale=1, width=0.002)
        if (~inl).any():
            ax.plot(p[~inl, 0], p[~inl, 1], "rx", ms=6)
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.set_aspect("equal")
    ax.set_title(f"residuals x{s:.0f} (rms {result.rms:.3f} px)" if title is None else title)
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")
    pv = np.asarray(result.per_view_errors)
    bx.bar(np.arange(len(pv)), pv, color=[cmap(i % 20) for i in range(len(pv))])
    bx.axhline(result.rms, color="k", ls="--", lw=1, label=f"overall {result.rms:.3f} px")
    bx.set_xlabel("view")
    bx.set_ylabel("RMS (px)")
    bx.set_title("per-view RMS")
    bx.legend()
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=110)
        plt.close(fig)
    return fig
