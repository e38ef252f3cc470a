"""Control over XLA's fusion on the CPU, where it decides whether diffcam is fast.

XLA fuses an elementwise chain (an unrolled Newton solve, a DLT) into every consumer of its result (a
concatenate, a reduction) and computes it again for each; an `optimization_barrier` does not stop that,
a `lax.cond` branch boundary does. Undistortion was 3-5x slower without it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax


def fenced(pred, fn, *operands):
    """`fn(*operands)` where `pred` holds (NaN, or 0 for integer outputs, elsewhere), behind a
    control-flow boundary.

    `pred` must be a run-time value (e.g. "the focal length is finite"): a constant would be folded
    away together with the boundary.
    """
    shapes = jax.eval_shape(fn, *operands)
    fill = lambda t: jnp.full(t.shape, jnp.nan if jnp.issubdtype(t.dtype, jnp.inexact) else 0, t.dtype)
    return lax.cond(pred, fn, lambda *_: jax.tree.map(fill, shapes), *operands)
