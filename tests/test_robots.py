"""safefilter.robots against Pinocchio (the oracle): M, bias, forward dynamics, RNEA and its derivatives,
kinematics, on the UR10 URDF (example-robot-data) and on the IRB 6640 model (through to_urdf)."""

import jax
import jax.numpy as jnp
import numpy as np
import pinocchio as pin
import pytest

from safefilter.apps.manipulator.model import irb6640
from safefilter.robots import (bias, example_robot_urdf, forward_dynamics, link_frames, load_urdf, make_chain,
                               mass_matrix, point_jacobians, points, rnea, to_urdf)


def _models():
    ur = example_robot_urdf()
    irb = irb6640().chain
    return [("ur10", load_urdf(ur), pin.buildModelFromUrdf(str(ur))),
            ("irb6640", irb, pin.buildModelFromXML(to_urdf(irb)))]


@pytest.mark.parametrize("name,chain,model", _models(), ids=lambda v: v if isinstance(v, str) else "")
def test_dynamics_match_pinocchio(name, chain, model):
    data = model.createData()
    model.gravity.linear = chain.gravity
    rng = np.random.default_rng(1)
    jit_M = jax.jit(lambda q: mass_matrix(chain, q))
    jit_b = jax.jit(lambda q, qd: bias(chain, q, qd))
    jit_fd = jax.jit(lambda q, qd, t: forward_dynamics(chain, q, qd, t))
    jit_id = jax.jit(lambda q, qd, a: rnea(chain, q, qd, a))
    jac = jax.jit(jax.jacfwd(lambda z: rnea(chain, z[:6], z[6:12], z[12:])))
    for _ in range(5):
        q, qd, a = rng.uniform(-2, 2, (3, 6))
        tau = 100 * rng.standard_normal(6)
        M = pin.crba(model, data, q)
        M = np.triu(M) + np.triu(M, 1).T
        scale = max(1.0, np.abs(M).max())
        np.testing.assert_allclose(jit_M(q), M, atol=1e-9 * scale)
        np.testing.assert_allclose(jit_b(q, qd), pin.nle(model, data, q, qd), atol=1e-9 * scale)
        np.testing.assert_allclose(jit_id(q, qd, a), pin.rnea(model, data, q, qd, a), atol=1e-9 * scale)
        np.testing.assert_allclose(jit_fd(q, qd, tau), pin.aba(model, data, q, qd, tau), atol=1e-9 * scale)
        # RNEA derivatives (what the rollouts' JVPs use)
        dq, dv, da = pin.computeRNEADerivatives(model, data, q, qd, a)
        J = jac(np.concatenate([q, qd, a]))
        np.testing.assert_allclose(J[:, :6], dq, atol=1e-9 * scale)
        np.testing.assert_allclose(J[:, 6:12], dv, atol=1e-9 * scale)
        np.testing.assert_allclose(J[:, 12:], np.triu(da) + np.triu(da, 1).T, atol=1e-9 * scale)


@pytest.mark.parametrize("name,chain,model", _models(), ids=lambda v: v if isinstance(v, str) else "")
def test_kinematics_match_pinocchio(name, chain, model):
    data = model.createData()
    q = np.random.default_rng(2).uniform(-2, 2, 6)
    pin.forwardKinematics(model, data, q)
    pin.computeJointJacobians(model, data, q)
    R, p = link_frames(chain, q)
    off = np.array([[0.1, -0.2, 0.3]])
    for i in range(6):
        np.testing.assert_allclose(R[i], data.oMi[i + 1].rotation, atol=1e-12)
        np.testing.assert_allclose(p[i], data.oMi[i + 1].translation, atol=1e-12)
        P = np.asarray(points(chain, q, np.array([i]), off))[0]
        np.testing.assert_allclose(P, data.oMi[i + 1].act(off[0]), atol=1e-12)
        # point Jacobian: linear part of the joint Jacobian shifted to the point
        Jj = pin.getJointJacobian(model, data, i + 1, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        Jp = Jj[:3] - np.cross(P - data.oMi[i + 1].translation, Jj[3:].T).T
        np.testing.assert_allclose(point_jacobians(chain, q, np.array([i]), off)[0], Jp, atol=1e-12)


def test_urdf_roundtrip_and_errors():
    chain = load_urdf(example_robot_urdf())
    back = load_urdf(to_urdf(chain))
    for a, b in zip(chain[:7], back[:7]):
        np.testing.assert_allclose(a, b, atol=1e-10)  # rpy near pitch = pi/2 loses a few digits
    with pytest.raises(ValueError, match="<robot>"):
        load_urdf("<notrobot/>")
    with pytest.raises(ValueError, match="unknown tip"):
        load_urdf(example_robot_urdf(), tip="nope")
    with pytest.raises(ValueError, match="mass"):
        make_chain(chain.R0, chain.p0, chain.axis, -chain.mass, chain.com, chain.inertia)
    with pytest.raises(ValueError, match="shape"):
        make_chain(chain.R0[:5], chain.p0, chain.axis, chain.mass, chain.com, chain.inertia)


def test_traceable_under_vmap_scan():
    chain = irb6640().chain
    Q = jnp.asarray(np.random.default_rng(3).uniform(-1, 1, (4, 6)))
    out = jax.jit(jax.vmap(lambda q: forward_dynamics(chain, q, q, q)))(Q)
    _, ys = jax.lax.scan(lambda c, q: (c, bias(chain, q, q)), 0.0, Q)
    assert out.shape == (4, 6) and np.all(np.isfinite(out)) and ys.shape == (4, 6)
