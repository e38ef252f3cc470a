"""Plot of depth curves: data and fits against the measurement, and error against distance.

matplotlib is an optional extra (`pip install diffcam[plot]`); it is imported when called.
"""

from __future__ import annotations

import numpy as np


def plot_depth_curves(curves: dict, x, distance, path, *, xlabel: str = "measurement"):
    """Two panels: data with each fitted curve (and its 2-sigma prediction band), and each curve's
    mean relative error against the true distance. Saves to `path` and returns the figure."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as e:
        raise ImportError("plot_depth_curves needs matplotlib: pip install diffcam[plot]") from e
    x, d = np.asarray(x, float), np.asarray(distance, float)
    xs = np.linspace(x.min(), x.max(), 300)
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(11, 4))
    a0.plot(x, d, ".", ms=2, color="0.5", label="data")
    zs = np.unique(d)
    for name, c in curves.items():
        y = np.asarray(c(xs))
        s = np.asarray(c.predict_sigma(xs))
        (ln,) = a0.plot(xs, y, label=name)
        a0.fill_between(xs, y - 2 * s, y + 2 * s, color=ln.get_color(), alpha=0.15)
        pred = np.asarray(c(x))
        err = [100 * np.mean(np.abs(pred[d == z] - z) / z) for z in zs]
        a1.semilogy(zs, err, label=name, color=ln.get_color())
    a0.set_xlabel(xlabel)
    a0.set_ylabel("distance")
    a0.set_ylim(0, 1.1 * d.max())
    a0.legend()
    a1.set_xlabel("true distance")
    a1.set_ylabel("mean relative error (%)")
    a1.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return fig
