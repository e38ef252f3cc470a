"""DH chains and S2's SCARA arm: forward kinematics, closed-form IK with both elbows."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from jax.test_util import check_grads

from diffcam.kinematics import DHChain, dh_transform, scara_chain, scara_forward, scara_inverse

L2, L3 = 0.2, 0.15


def _Rz(t):
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _Rx(t):
    c, s = math.cos(t), math.sin(t)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def _T(x, y, z):
    T = np.eye(4)
    T[:3, 3] = [x, y, z]
    return T


@pytest.mark.parametrize("convention", ["standard", "modified"])
def test_dh_transform_is_the_product_of_elementary_motions(convention):
    th, d, a, al = 0.7, 0.12, 0.3, -0.4
    if convention == "standard":
        ref = _Rz(th) @ _T(0, 0, d) @ _T(a, 0, 0) @ _Rx(al)
    else:
        ref = _Rx(al) @ _T(a, 0, 0) @ _Rz(th) @ _T(0, 0, d)
    np.testing.assert_allclose(dh_transform(th, d, a, al, convention=convention), ref, atol=1e-15)


def test_generic_chain_matches_manual_product():
    # A 6-DOF arm with the Puma 560's standard DH table (Corke), a prismatic joint swapped in.
    d = [0.0, 0.0, 0.15005, 0.4318, 0.0, 0.0]
    a = [0.0, 0.4318, 0.0203, 0.0, 0.0, 0.0]
    al = [math.pi / 2, 0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, 0.0]
    off = [0.1, 0.0, 0.0, 0.0, 0.0, 0.2]
    pris = (False, False, True, False, False, False)
    chain = DHChain(d, a, al, offset=off, prismatic=pris)
    q = np.array([0.3, -0.5, 0.05, 1.0, -0.7, 0.4])
    ref = np.eye(4)
    for j in range(6):
        th = off[j] if pris[j] else q[j] + off[j]
        dj = d[j] + q[j] + off[j] if pris[j] else d[j]
        ref = ref @ _Rz(th) @ _T(0, 0, dj) @ _T(a[j], 0, 0) @ _Rx(al[j])
    np.testing.assert_allclose(chain.forward(jnp.asarray(q)), ref, atol=1e-14)
    np.testing.assert_allclose(chain.frames(jnp.asarray(q))[-1], ref, atol=1e-14)
    assert chain.forward(jnp.zeros((5, 6))).shape == (5, 4, 4)
    # The chain is a pytree: its parameters have gradients.
    g = jax.grad(lambda ch: ch.position(jnp.asarray(q)).sum())(chain)
    assert bool(jnp.all(jnp.isfinite(g.a)))


_chain = scara_chain(L2, L3)
_fk_chain = jax.jit(lambda q: _chain.forward(q))
_fk = jax.jit(lambda q: scara_forward(q, L2, L3))
_ik_up = jax.jit(lambda p: scara_inverse(p, L2, L3, elbow=1))
_ik_down = jax.jit(lambda p: scara_inverse(p, L2, L3, elbow=-1))

joint = st.tuples(st.floats(-0.2, 0.2), st.floats(-math.pi, math.pi), st.floats(0.02, math.pi - 0.02))


@given(joint)
def test_scara_closed_form_equals_dh_chain(q):
    q = jnp.array(q)
    np.testing.assert_allclose(_fk(q), _fk_chain(q), atol=1e-15)
    np.testing.assert_allclose(_fk(q)[:3, 3], [L2 * math.cos(q[1]) + L3 * math.cos(q[1] + q[2]),
                                               L2 * math.sin(q[1]) + L3 * math.sin(q[1] + q[2]),
                                               q[0]], atol=1e-15)


@given(joint)
def test_scara_fk_of_ik_is_identity_for_both_elbows(q):
    p = _fk(jnp.array(q))[:3, 3]
    for ik, sign in ((_ik_up, 1), (_ik_down, -1)):
        qi, ok = ik(p)
        assert bool(ok)
        assert sign * float(qi[2]) >= 0
        np.testing.assert_allclose(_fk(qi)[:3, 3], p, atol=1e-12)
    # IK o FK: the elbow-up solution is the configuration we started from (theta3 > 0).
    qi, _ = _ik_up(p)
    np.testing.assert_allclose(qi[0], q[0], atol=1e-12)
    dth = (float(qi[1]) - q[1] + math.pi) % (2 * math.pi) - math.pi
    assert abs(dth) < 1e-9
    assert float(qi[2]) == pytest.approx(q[2], abs=1e-9)


def test_s2_eq2():
    # S2 eq 2 (with its L1, L2 read as the two link lengths L2, L3).
    q = jnp.array([0.05, 0.4, 1.1])
    x, y, _ = np.asarray(_fk(q)[:3, 3])
    c3 = (x * x + y * y - L2**2 - L3**2) / (2 * L2 * L3)
    assert math.acos(c3) == pytest.approx(1.1, rel=1e-12)


def test_scara_unreachable_gives_nearest_point():
    far = jnp.array([0.5, 0.2, 0.1])  # beyond L2 + L3
    q, ok = scara_inverse(far, L2, L3)
    assert not bool(ok)
    p = np.asarray(scara_forward(q, L2, L3)[:3, 3])
    np.testing.assert_allclose(p[:2], (L2 + L3) * np.asarray(far[:2]) / np.linalg.norm(far[:2]),
                               atol=1e-14)
    near = jnp.array([0.01, 0.02, 0.0])  # inside |L2 - L3|
    q, ok = scara_inverse(near, L2, L3, elbow=-1)
    assert not bool(ok)
    p = np.asarray(scara_forward(q, L2, L3)[:3, 3])
    np.testing.assert_allclose(p[:2], (L2 - L3) * np.asarray(near[:2]) / np.linalg.norm(near[:2]),
                               atol=1e-14)
    g = jax.jacfwd(lambda p: scara_inverse(p, L2, L3)[0])(far)
    assert bool(jnp.all(jnp.isfinite(g)))


def test_scara_gradients():
    p = _fk(jnp.array([0.05, 0.4, 1.1]))[:3, 3]
    check_grads(lambda p: _ik_up(p)[0], (p,), order=1, modes=("fwd", "rev"))
    check_grads(_fk, (jnp.array([0.05, 0.4, 1.1]),), order=1, modes=("fwd", "rev"))


def test_float32():
    q = jnp.array([0.05, 0.4, 1.1], jnp.float32)
    p = scara_forward(q, L2, L3)[:3, 3]
    qi, ok = scara_inverse(p, L2, L3)
    assert qi.dtype == jnp.float32 and bool(ok)
    np.testing.assert_allclose(qi, q, atol=1e-5)


def test_bad_input():
    with pytest.raises(ValueError, match="elbow"):
        scara_inverse(jnp.ones(3), L2, L3, elbow=0)
    with pytest.raises(ValueError, match="L2"):
        scara_forward(jnp.ones(3), -1.0, L3)
    with pytest.raises(ValueError, match="non-finite"):
        scara_inverse(jnp.array([jnp.nan, 0.0, 0.0]), L2, L3)
    with pytest.raises(ValueError, match="shape"):
        _chain.forward(jnp.ones(4))
    with pytest.raises(ValueError, match="convention"):
        DHChain([0.0], [0.0], [0.0], convention="craig")
    with pytest.raises(ValueError, match="prismatic"):
        DHChain([0.0], [0.0], [0.0], prismatic=(True, False))
