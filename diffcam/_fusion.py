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
    # The fill branch takes its shapes from the trace of `fn` that `lax.cond` makes first, rather
    # than from a trace of its own (`jax.eval_shape`): fn is traced once, not twice (compile time is
    # part of every first call). The fallback is for `lax.cond` calling the fill branch alone (a
    # concrete false `pred` under `jax.disable_jit`).
    shapes = []

    def branch(*ops):
        out = fn(*ops)
        shapes.append(jax.tree.map(lambda x: jax.ShapeDtypeStruct(jnp.shape(x), jnp.result_type(x)),
                                   out))
        return out

    def fill(*ops):
        spec = shapes[-1] if shapes else jax.eval_shape(fn, *ops)
        return jax.tree.map(lambda t: jnp.full(t.shape, jnp.nan if jnp.issubdtype(t.dtype, jnp.inexact)
                                               else 0, t.dtype), spec)

    return lax.cond(pred, branch, fill, *operands)
