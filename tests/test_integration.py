"""Integration on the configuration manifold and differentiable time stepping (torch_cmtm.integration).

Oracles: Pinocchio's ``integrate``/``difference`` (free-flyer on SE(3), spherical, planar on SE(2),
revolute) joint by joint and on Talos / the spherical arm; round trips; gradcheck; the convergence order of
the steps (RK4 on the manifold: fourth; semi-implicit Euler: first); energy conservation without torques or
gravity; gradients of 100-step rollouts against central finite differences (float64).
"""
from __future__ import annotations

import os

import numpy as np
import pytest
import torch

import torch_cmtm as tc
import oracles as O
from torch_cmtm import integration as I

import pinocchio as pin
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ARM = os.path.join(ROOT, "models", "spherical_arm.xml")


def spherical_model():
    from test_cpp_derivatives import _spherical_model
    return _spherical_model()


def rel(a, b):
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))


def _xyzw(r):
    w, x, y, z = tc.so3.rotvec_to_quat(torch.as_tensor(r)).numpy()
    return np.array([x, y, z, w])


def _rotvec(xyzw):
    return tc.so3.quat_to_rotvec(torch.tensor([xyzw[3], *xyzw[:3]])).numpy()


# Pinocchio joint models, our joint type, and the maps between the coordinates
JOINTS = {
    "free": (lambda: pin.JointModelFreeFlyer(), tc.FREE, 6,
             lambda q: np.concatenate((q[:3], _xyzw(q[3:]))), lambda p: np.concatenate((p[:3], _rotvec(p[3:])))),
    "spherical": (lambda: pin.JointModelSpherical(), tc.SPHERICAL, 3, _xyzw, _rotvec),
    "planar": (lambda: pin.JointModelPlanar(), I.PLANAR, 3,
               lambda q: np.array([q[0], q[1], np.cos(q[2]), np.sin(q[2])]), None),
    "revolute": (lambda: pin.JointModelRZ(), tc.REVOLUTE, 1, lambda q: q, lambda p: p),
}


@pytest.mark.parametrize("kind", list(JOINTS))
def test_joint_integrate_difference_match_pinocchio(kind):
    """Joint by joint (the planar joint has no model on this branch: its SE(2) step is checked here)."""
    make, t, n, to_pin, from_pin = JOINTS[kind]
    pm = pin.Model()
    pm.addJoint(0, make(), pin.SE3.Identity(), "j")
    rng = np.random.default_rng(1)
    for _ in range(25):
        q = rng.uniform(-1, 1, n) * (np.array([1, 1, 1, 0.9, 0.9, 0.9]) if n == 6 else 0.9 if n == 3 else 3)
        if kind == "planar":
            q[2] = rng.uniform(-3, 3)
        v = rng.standard_normal(n) * 1.5
        v *= min(1.0, 3.0 / max(np.linalg.norm(v[-3:] if n >= 3 else v), 1e-9))  # rotation angle < pi
        q1 = I._joint_integrate(t, torch.tensor(q), torch.tensor(v)).numpy()
        p1 = pin.integrate(pm, to_pin(q), v)
        if kind == "planar":
            assert rel(q1[:2], p1[:2]) < 1e-13 and abs(q1[2] - (q[2] + v[2])) < 1e-14
            assert abs(np.cos(q1[2]) - p1[2]) < 1e-14 and abs(np.sin(q1[2]) - p1[3]) < 1e-14
        else:
            assert np.abs(q1 - from_pin(p1)).max() < 1e-13
        d = I._joint_difference(t, torch.tensor(q), torch.tensor(q1)).numpy()
        assert np.abs(d - v).max() < 1e-12
        assert np.abs(d - pin.difference(pm, to_pin(q), p1)).max() < 5e-12  # (Pinocchio's SE(2) log: ~1e-12)


def _talos():
    return O.load_pair("talos")


def test_model_integrate_matches_pinocchio_talos_and_arm():
    m, pm = _talos()
    q, v, _ = O.random_state(m, 5, seed=2)
    P = O.v_perm(m, pm)
    out = tc.integrate(m, torch.tensor(q), torch.tensor(v), 0.3)
    for i in range(5):
        qp = O.to_pin(m, pm, q[i])[0]
        vp = np.zeros(pm.nv)
        vp[P] = v[i]
        ref = pin.integrate(pm, qp, 0.3 * vp)
        assert np.abs(O.to_pin(m, pm, out[i].numpy())[0] - ref).max() < 1e-12
        back = tc.difference(m, torch.tensor(q[i]), out[i]).numpy()
        assert np.abs(back - 0.3 * v[i]).max() < 1e-12
        assert np.abs(back - pin.difference(pm, qp, ref)[P]).max() < 1e-12
    # the spherical arm (five ball joints) through Pinocchio's MJCF parser
    arm = tc.load_mjcf(ARM)
    pa = pin.buildModelFromMJCF(ARM)
    rng = np.random.default_rng(3)
    q = rng.standard_normal(arm.nq) * 0.8
    v = rng.standard_normal(arm.nv)
    out = tc.integrate(arm, torch.tensor(q), torch.tensor(v)).numpy()
    for name in arm.joint_names:
        j = pa.joints[pa.getJointId(name)]
        s = arm.q_slice(name)
        ref = pin.integrate(pa, _pin_arm(arm, pa, q), np.concatenate([v[arm.q_slice(n)] for n in _arm_order(arm, pa)]))
        assert np.abs(out[s] - _rotvec(ref[j.idx_q:j.idx_q + 4])).max() < 1e-12


def _arm_order(arm, pa):
    return sorted(arm.joint_names, key=lambda n: pa.joints[pa.getJointId(n)].idx_v)


def _pin_arm(arm, pa, q):
    qp = np.zeros(pa.nq)
    for name in arm.joint_names:
        j = pa.joints[pa.getJointId(name)]
        qp[j.idx_q:j.idx_q + 4] = _xyzw(q[arm.q_slice(name)])
    return qp


def test_round_trips_and_shapes():
    m = spherical_model()
    q0, v, _ = (torch.tensor(x) for x in O.random_state(m, 6, seed=4))
    q1, _, _ = (torch.tensor(x) for x in O.random_state(m, 6, seed=5))
    d = tc.difference(m, q0, q1)
    q1b = tc.integrate(m, q0, d)
    # equal as configurations: same link poses
    assert rel(tc.forward_kinematics(m, q1b).p, tc.forward_kinematics(m, q1).p) < 1e-12
    assert rel(tc.forward_kinematics(m, q1b).R, tc.forward_kinematics(m, q1).R) < 1e-12
    small = 0.5 * v / v.norm(dim=-1, keepdim=True)
    assert rel(tc.difference(m, q0, tc.integrate(m, q0, small)), small) < 1e-12
    # dt per sample broadcasts, batch shapes kept
    dt = torch.linspace(0.1, 0.6, 6, dtype=torch.float64)
    assert rel(tc.integrate(m, q0, v, dt), torch.stack([tc.integrate(m, q0[i], v[i], float(dt[i])) for i in range(6)])) < 1e-14
    assert tc.integrate(m, q0.reshape(2, 3, -1), v.reshape(2, 3, -1), 0.1).shape == (2, 3, m.nq)
    with pytest.raises(ValueError, match=r"integrate: v has shape"):
        tc.integrate(m, q0, v[:, :3])
    with pytest.raises(ValueError, match="difference: q0 has shape"):
        tc.difference(m, q0, q1[:2])


def test_gradcheck_integrate_and_difference():
    m = spherical_model()
    q0, v, _ = (torch.tensor(x) for x in O.random_state(m, 2, seed=6))
    q1, _, _ = (torch.tensor(x) for x in O.random_state(m, 2, seed=7))
    dt = torch.tensor([0.2, 0.35], dtype=torch.float64)
    req = lambda *xs: [x.clone().requires_grad_() for x in xs]
    assert torch.autograd.gradcheck(lambda a, b, c: tc.integrate(m, a, b, c), req(q0, v, dt))
    assert torch.autograd.gradcheck(lambda a, b: tc.difference(m, a, b), req(q0, q1))
    # the planar SE(2) step
    qp = torch.tensor([[0.3, -0.2, 1.1]], dtype=torch.float64)
    vp = torch.tensor([[0.5, 0.7, -0.9]], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda a, b: I._joint_integrate(I.PLANAR, a, b), req(qp, vp))
    assert torch.autograd.gradcheck(lambda a, b: I._joint_difference(I.PLANAR, a, b), req(qp, qp + vp))


# ---------------------------------------------------------------------------------------------- stepping
def _final(m, q0, v0, taus, dt, method):
    qs, vs = tc.rollout(m, q0, v0, taus, dt, method=method)
    return qs[-1], vs[-1]


def _err(m, a, b):
    return float(tc.difference(m, b[0], a[0]).abs().max() + (a[1] - b[1]).abs().max())


@pytest.mark.parametrize("method,order", [("rk4", 4), ("euler", 1)])
def test_convergence_order(method, order):
    """Halving dt divides the error at T = 0.4 s by ~2^order (reference: RK4 with dt / 64), on a model with a
    free base, spherical, prismatic and revolute joints (the free and spherical parts test the manifold)."""
    m = spherical_model()
    q0, v0, tau = (torch.tensor(x) for x in O.random_state(m, 1, seed=8))
    q0, v0, tau = q0[0], v0[0], 0.3 * tau[0]
    T = 0.4
    ref = _final(m, q0, v0, tau.expand(256, -1), T / 256, "rk4")
    errs = [_err(m, _final(m, q0, v0, tau.expand(n, -1), T / n, method), ref) for n in (8, 16, 32)]
    rates = [np.log2(errs[i] / errs[i + 1]) for i in range(2)]
    assert all(order - 0.35 < r < order + 0.6 for r in rates), (errs, rates)


def test_energy_conserved_without_torque_and_gravity():
    m = spherical_model()
    q0, v0, _ = (torch.tensor(x) for x in O.random_state(m, 1, seed=9))
    zero = torch.zeros(200, m.nv, dtype=torch.float64)
    qs, vs = tc.rollout(m, q0[0], v0[0], zero, 0.005, gravity=(0.0, 0.0, 0.0))
    E = 0.5 * torch.einsum("ti,tij,tj->t", vs, tc.mass_matrix(m, qs), vs)
    assert float((E - E[0]).abs().max()) < 1e-7 * float(E[0])


def test_rollout_api():
    m = spherical_model()
    q0, v0, taus = (torch.tensor(x) for x in O.random_state(m, 3, seed=10))
    taus = taus[:, None].expand(3, 5, m.nv)
    qs, vs = tc.rollout(m, q0, v0, taus, 0.01, method="euler")
    assert qs.shape == (3, 6, m.nq) and vs.shape == (3, 6, m.nv)
    assert torch.equal(qs[:, 0], q0) and torch.equal(vs[:, 0], v0)
    fe = torch.randn(3, m.nb, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    a = tc.rollout(m, q0, v0, taus, 0.01, f_ext=fe)
    b = tc.rollout(m, q0, v0, taus, 0.01, f_ext=fe[:, None].expand(3, 5, m.nb, 6))
    assert all(torch.allclose(x, y, rtol=0, atol=1e-14) for x, y in zip(a, b))
    q1, v1 = tc.rk4_step(m, q0, v0, taus[:, 0], 0.01, f_ext=fe)
    assert torch.allclose(q1, a[0][:, 1], rtol=0, atol=1e-14) and torch.allclose(v1, a[1][:, 1], rtol=0, atol=1e-14)
    with pytest.raises(ValueError, match="method must be 'rk4' or 'euler'"):
        tc.rollout(m, q0, v0, taus, 0.01, method="midpoint")
    with pytest.raises(ValueError, match=r"rollout: taus has shape \(5, 14\)"):
        tc.rollout(m, q0, v0, taus[0], 0.01)


@pytest.mark.parametrize("method", ["rk4", "euler"])
def test_rollout_gradients_match_finite_differences(method):
    """A 100-step rollout (Panda, float64): the gradient of a scalar cost of the trajectory with respect to
    (q0, v0, taus), by the analytic Functions, against central differences: every component of q0 and v0,
    and directional derivatives along random torque sequences."""
    m = O.load_pair("panda")[0]
    q0, v0, tau = (torch.tensor(x) for x in O.random_state(m, 1, seed=11, scale_v=0.5))
    q0, v0 = q0[0], v0[0]
    g = torch.Generator().manual_seed(12)
    taus = 2.0 * torch.randn(100, m.nv, generator=g, dtype=torch.float64)
    w = torch.randn(101, m.nq, generator=g, dtype=torch.float64)

    def cost(a, b, c):
        qs, vs = tc.rollout(m, a, b, c, 0.002, method=method)
        return (torch.sin(qs) * w).sum() + 0.1 * vs.square().sum()

    x = [t.clone().requires_grad_() for t in (q0, v0, taus)]
    gq, gv, gt = torch.autograd.grad(cost(*x), x)
    h = 1e-6
    with torch.no_grad():
        for grad, k in ((gq, 0), (gv, 1)):
            base = [q0, v0, taus]
            fd = []
            for e in torch.eye(m.nv, dtype=torch.float64):
                p = list(base); p[k] = base[k] + h * e
                n_ = list(base); n_[k] = base[k] - h * e
                fd.append((cost(*p) - cost(*n_)) / (2 * h))
            assert rel(grad, torch.stack(fd)) < 1e-7
        for _ in range(4):
            d = torch.randn(taus.shape, generator=g, dtype=torch.float64)
            fd = (cost(q0, v0, taus + h * d) - cost(q0, v0, taus - h * d)) / (2 * h)
            assert abs(float((gt * d).sum() - fd)) < 1e-7 * max(1.0, abs(float(fd)))
