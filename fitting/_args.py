"""Argument checks shared by the fitting modules: what counts as a number and as a count."""

from __future__ import annotations

import numpy as np


def is_real(x) -> bool:
    """A real number: a Python or numpy scalar, or a 0-d array, not a bool nor a string."""
    if isinstance(x, (bool, np.bool_)):
        return False
    if isinstance(x, (int, float, np.integer, np.floating)):
        return True
    return np.ndim(x) == 0 and np.issubdtype(np.asarray(x).dtype, np.number) and not np.iscomplexobj(x)


def is_count(x) -> bool:
    """An integer >= 0, or an integral float or 0-d array (200.0, np.array(200))."""
    return is_real(x) and np.isfinite(x) and float(x) == int(x) and x >= 0
