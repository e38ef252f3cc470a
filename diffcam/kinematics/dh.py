"""Denavit-Hartenberg serial chains and the SCARA arm of S2.

Standard DH (Corke, roboticstoolbox `RevoluteDH` / `PrismaticDH`): link j contributes
`A_j = Rz(theta_j) Tz(d_j) Tx(a_j) Rx(alpha_j)`; modified DH (Craig, `RevoluteMDH`):
`A_j = Rx(alpha_j) Tx(a_j) Rz(theta_j) Tz(d_j)`. For a revolute joint `theta_j = q_j + offset_j`, for a
prismatic one `d_j = q_j + offset_j`. The chain's forward kinematics is `T_base_ee = A_1 ... A_n`.

S2's SCARA (Table 1): joint 1 prismatic `d1` (a = 0), joints 2 and 3 revolute with links `L2`, `L3`,
all twists zero, so `p = (L2 c2 + L3 c23, L2 s2 + L3 s23, d1)` and the tool rotates by `th2 + th3`
about z. S2's IK (eq 2 and Algorithm 2) writes `L1, L2` for the two link lengths and prints `theta2`
without its arctangent; the closed form used here is the standard one,

    cos th3 = (x^2 + y^2 - L2^2 - L3^2) / (2 L2 L3),   th3 = +-atan2(sqrt(1 - c3^2), c3),
    th2 = atan2(y, x) - atan2(L3 sin th3, L2 + L3 cos th3),   d1 = z,

with `elbow = +1` (th3 >= 0) and `elbow = -1` (th3 <= 0) the two solutions.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .. import _checks
from .._custom_types import Array, Bool, Float
from .constant_curvature import _homogeneous, _matmul, _stack_matrix


def dh_transform(theta, d, a, alpha, *, convention: str = "standard") -> Float[Array, "*batch 4 4"]:
    """One DH link transform, broadcast over its four parameters.

    **Arguments:**

    - `theta`, `d`, `a`, `alpha`: joint angle, offset along z, link length along x, twist about x.
    - `convention`: `"standard"` (`Rz Tz Tx Rx`) or `"modified"` (`Rx Tx Rz Tz`, Craig).
    """
    theta, d, a, alpha = jnp.broadcast_arrays(*(jnp.asarray(v) for v in (theta, d, a, alpha)))
    ct, st = jnp.cos(theta), jnp.sin(theta)
    ca, sa = jnp.cos(alpha), jnp.sin(alpha)
    z = jnp.zeros_like(ct)
    if convention == "standard":
        R = _stack_matrix([[ct, -st * ca, st * sa], [st, ct * ca, -ct * sa], [z, sa, ca]])
        p = jnp.stack([a * ct, a * st, d], axis=-1)
    elif convention == "modified":
        R = _stack_matrix([[ct, -st, z], [st * ca, ct * ca, -sa], [st * sa, ct * sa, ca]])
        p = jnp.stack([a, -sa * d, ca * d], axis=-1)
    else:
        raise ValueError(f"convention must be 'standard' or 'modified', got {convention!r}")
    return _homogeneous(R, p)


class DHChain(eqx.Module):
    """A serial chain of DH links (a pytree: the parameters can be fitted).

    **Fields:** `d`, `a`, `alpha`, `offset`: `(n,)` arrays; `prismatic`: static tuple of n bools;
    `convention`: `"standard"` or `"modified"`.

    `forward(q)` gives `T_base_ee` `(..., 4, 4)` for joint values `q` `(..., n)`; `frames(q)` all
    `T_base_j` `(..., n, 4, 4)`; `position(q)` the tool position (a forward function for
    `fitting.solve_ik`).
    """

    d: Float[Array, " n"]
    a: Float[Array, " n"]
    alpha: Float[Array, " n"]
    offset: Float[Array, " n"]
    prismatic: tuple[bool, ...] = eqx.field(static=True)
    convention: str = eqx.field(static=True, default="standard")

    def __init__(self, d, a, alpha, offset=None, prismatic=None, convention="standard"):
        d, a, alpha = (_checks.as_float_array(v, k) for v, k in ((d, "d"), (a, "a"), (alpha, "alpha")))
        if not (d.ndim == a.ndim == alpha.ndim == 1 and d.shape == a.shape == alpha.shape):
            raise ValueError(f"d, a, alpha must be 1-D of equal length, got {d.shape}, {a.shape}, "
                             f"{alpha.shape}")
        n = d.shape[0]
        offset = jnp.zeros_like(d) if offset is None else _checks.as_float_array(offset, "offset")
        if offset.shape != (n,):
            raise ValueError(f"offset must have shape ({n},), got {offset.shape}")
        prismatic = (False,) * n if prismatic is None else tuple(bool(p) for p in prismatic)
        if len(prismatic) != n:
            raise ValueError(f"prismatic must have {n} entries, got {len(prismatic)}")
        if convention not in ("standard", "modified"):
            raise ValueError(f"convention must be 'standard' or 'modified', got {convention!r}")
        self.d, self.a, self.alpha, self.offset = d, a, alpha, offset
        self.prismatic = prismatic
        self.convention = convention

    @property
    def n(self) -> int:
        return len(self.prismatic)

    def _links(self, q):
        q = jnp.asarray(q)
        if q.ndim == 0 or q.shape[-1] != self.n:
            raise ValueError(f"q must have shape (..., {self.n}), got {tuple(q.shape)}")
        pris = jnp.asarray(self.prismatic)
        theta = jnp.where(pris, self.offset, q + self.offset)
        d = jnp.where(pris, q + self.offset + self.d, self.d)
        return dh_transform(theta, d, self.a, self.alpha, convention=self.convention)

    def frames(self, q) -> Float[Array, "*batch n 4 4"]:
        A = self._links(q)
        out = [A[..., 0, :, :]]
        for j in range(1, self.n):
            out.append(_matmul(out[-1], A[..., j, :, :]))
        return jnp.stack(out, axis=-3)

    def forward(self, q) -> Float[Array, "*batch 4 4"]:
        return self.frames(q)[..., -1, :, :]

    def position(self, q) -> Float[Array, "*batch 3"]:
        return self.forward(q)[..., :3, 3]


def dh_forward(q, chain: DHChain) -> Float[Array, "*batch 4 4"]:
    """`T_base_ee` of a DH chain at joint values `q` (`chain.forward(q)`)."""
    return chain.forward(q)


def scara_chain(L2: float, L3: float) -> DHChain:
    """S2's 3-DOF SCARA as a DH chain, joints `q = (d1, theta2, theta3)` (S2 Table 1)."""
    return DHChain(
        d=[0.0, 0.0, 0.0], a=[0.0, L2, L3], alpha=[0.0, 0.0, 0.0], prismatic=(True, False, False)
    )


def _check_links(L2, L3):
    for v, k in ((L2, "L2"), (L3, "L3")):
        if _checks.is_concrete(v) and (not np.all(np.isfinite(v)) or np.any(np.asarray(v) <= 0)):
            raise ValueError(f"{k} must be a positive link length, got {v}")


def scara_forward(q: Float[Array, "*batch 3"], L2: float, L3: float) -> Float[Array, "*batch 4 4"]:
    """`T_base_ee` of the SCARA arm for `q = (d1, theta2, theta3)` (closed form of `scara_chain`)."""
    _check_links(L2, L3)
    q = _checks.points_last_axis(_checks.as_float_array(q, "q"), 3, "q")
    d1, t2, t3 = q[..., 0], q[..., 1], q[..., 2]
    t23 = t2 + t3
    c, s = jnp.cos(t23), jnp.sin(t23)
    z, o = jnp.zeros_like(c), jnp.ones_like(c)
    R = _stack_matrix([[c, -s, z], [s, c, z], [z, z, o]])
    p = jnp.stack([L2 * jnp.cos(t2) + L3 * c, L2 * jnp.sin(t2) + L3 * s, d1], axis=-1)
    return _homogeneous(R, p)


def scara_inverse(
    points: Float[Array, "*batch 3"], L2: float, L3: float, *, elbow: int = 1
) -> tuple[Float[Array, "*batch 3"], Bool[Array, "*batch"]]:
    """Closed-form SCARA IK for tool positions `points` (see the module docstring).

    **Arguments:**

    - `points`: `(..., 3)` target positions in the base frame.
    - `L2`, `L3`: link lengths.
    - `elbow`: `+1` for `theta3 >= 0`, `-1` for `theta3 <= 0`.

    **Returns:** `(q, reachable)`: `q = (d1, theta2, theta3)` `(..., 3)` and the mask of targets with
    `|L2 - L3| <= sqrt(x^2 + y^2) <= L2 + L3`. An unreachable target gets the joint values of the
    nearest reachable point in its direction (arm stretched or folded) and `reachable = False`.
    Gradients are finite everywhere except on the workspace boundary itself (where the true derivative
    is infinite) and at `x = y = 0`.
    """
    if elbow not in (1, -1):
        raise ValueError(f"elbow must be +1 or -1, got {elbow}")
    _check_links(L2, L3)
    p = _checks.points_last_axis(_checks.as_float_array(points, "points"), 3, "points")
    p = _checks.check_finite(p, "points")
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    c3 = (x * x + y * y - L2 * L2 - L3 * L3) / (2.0 * L2 * L3)
    reachable = jnp.abs(c3) <= 1.0
    c3c = jnp.clip(c3, -1.0, 1.0)
    # Double where: d sqrt(1 - c^2) is infinite at |c| = 1, and the clip would turn 0 * inf into NaN.
    inside = jnp.abs(c3) < 1.0
    s3 = jnp.where(inside, jnp.sqrt(jnp.where(inside, 1.0 - c3 * c3, 1.0)), 0.0) * elbow
    t3 = jnp.arctan2(s3, c3c)
    t2 = jnp.arctan2(y, x) - jnp.arctan2(L3 * s3, L2 + L3 * c3c)
    t2 = jnp.pi - jnp.mod(jnp.pi - t2, 2.0 * jnp.pi)
    return jnp.stack([z, t2, t3], axis=-1), reachable


__all__ = [
    "DHChain",
    "dh_forward",
    "dh_transform",
    "scara_chain",
    "scara_forward",
    "scara_inverse",
]
