"""``tc.joint_forces``: inertial forces (Eq. 18) and joint constraint forces (Eq. 31) on the fast path.

Values against the pure-torch recursion (``algorithms.dynamics.body_forces``) and Pinocchio's ``data.f``
after ``rnea`` (the spatial force each joint transmits, in the joint frame); the closed-form force balance
(``joint_forces_from_world``, a masked subtree sum over world poses) against the recursion on real robots,
random MJCF trees and a spherical ModelBuilder arm; gradients by gradcheck (float64) and against the
autograd twin; the C++ forward pass is used on the CPU (no torch recursion).
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

import torch_cmtm as tc
from torch_cmtm.algorithms import dynamics as dyn
from torch_cmtm.algorithms import kinematics as kin

import oracles as O
from mjcf_gen import random_mjcf_tree

D = torch.float64
SEEDS = {"panda": 11, "talos": 22, "g1": 33}


def ref_forces(m, q, qd, qdd, gravity=None):
    """The pure-torch recursion (body states, then children-before-parents accumulation)."""
    from torch_cmtm.validation import gravity_acc
    with torch.no_grad():
        return dyn.body_forces(m, kin.body_states(m, q, qd, qdd, gravity_acc(m, gravity, q)))


def assert_rel(got, want, rtol, what):
    got, want = got.detach().double(), want.detach().double()
    assert got.shape == want.shape, f"{what}: shape {tuple(got.shape)} != {tuple(want.shape)}"
    scale = max(float(want.abs().max()), 1e-12)
    err = float((got - want).abs().max())
    assert err <= rtol * scale, f"{what}: max error {err:.3e} > {rtol:g} * {scale:.3e}"


def arm_model():
    """A branching ModelBuilder tree with spherical, revolute and prismatic joints and a fixed link."""
    b = tc.ModelBuilder(gravity=(0.3, -0.2, -9.81))
    b.add_link("base", mass=2.0, com=(0.0, 0.0, 0.05))
    b.add_link("l1", mass=1.5, com=(0.1, 0.02, 0.0), inertia=np.diag([0.02, 0.03, 0.025]))
    b.add_link("l2", mass=1.0, com=(0.0, 0.1, 0.0))
    b.add_link("l3", mass=0.7, com=(0.05, 0.0, 0.03))
    b.add_link("tool", mass=0.2, com=(0.0, 0.0, 0.02))
    b.add_link("l4", mass=0.5, com=(0.0, 0.03, 0.04))
    b.add_joint("s1", "spherical", "base", "l1", xyz=(0.0, 0.0, 0.1))
    b.add_joint("r2", "revolute", "l1", "l2", xyz=(0.2, 0.0, 0.0), axis=(0.0, 0.6, 0.8))
    b.add_joint("p3", "prismatic", "l2", "l3", xyz=(0.0, 0.2, 0.0), axis=(1.0, 0.0, 0.0))
    b.add_joint("f4", "fixed", "l3", "tool", xyz=(0.0, 0.0, 0.1))
    b.add_joint("r5", "revolute", "l1", "l4", xyz=(0.0, 0.1, 0.05), axis=(1.0, 0.0, 0.0))
    return b.build(floating_base=True)


def models():
    out = {}
    for name in ("panda", "talos", "g1"):
        out[name] = O.load_pair(name)[0]
    for seed in (3, 4):
        out[f"mjcf{seed}"] = tc.load_mjcf(random_mjcf_tree(seed, 9, floating=seed == 4))
    out["arm"] = arm_model()
    return out


MODELS = models()


def state(m, n, seed):
    q, qd, qdd = O.random_state(m, n, seed=seed)
    return tuple(torch.as_tensor(x, dtype=D) for x in (q, qd, qdd))


@pytest.mark.parametrize("name", list(MODELS))
def test_values_match_recursion(name):
    m = MODELS[name]
    q, qd, qdd = state(m, 6, SEEDS.get(name, 7))
    fr = tc.joint_forces(m, q, qd, qdd)
    ref = ref_forces(m, q, qd, qdd)
    assert_rel(fr.f, ref.f, 1e-12, f"{name} f")
    assert_rel(fr.fj, ref.fj, 1e-12, f"{name} fj")
    # the closed form (used under autograd) equals the recursion
    from torch_cmtm.validation import gravity_acc
    bs = kin.body_states(m, q, qd, qdd, gravity_acc(m, None, q))
    assert_rel(dyn.joint_forces_from_world(m, bs.R, bs.p, dyn.inertial_forces(m, bs)), ref.fj, 1e-12,
               f"{name} closed form")
    # batch dims and float32
    fr2 = tc.joint_forces(m, q.reshape(2, 3, -1), qd.reshape(2, 3, -1), qdd.reshape(2, 3, -1))
    assert_rel(fr2.fj.reshape(fr.fj.shape), fr.fj, 1e-14, f"{name} batch dims")
    fr32 = tc.joint_forces(m, q.float(), qd.float(), qdd.float())
    assert fr32.fj.dtype == torch.float32
    assert_rel(fr32.fj, ref.fj, 1e-4, f"{name} float32")


@pytest.mark.parametrize("name", ["panda", "talos", "g1"])
def test_against_pinocchio_data_f(name):
    """Our ``fj`` of the body of joint j is Pinocchio's ``data.f[j]`` after ``rnea`` (joint frame)."""
    import pinocchio as pin
    m, pm = O.load_pair(name)
    pd = pm.createData()
    q, qd, qdd = O.random_state(m, 4, seed=SEEDS[name] + 1)
    fj = tc.joint_forces(m, *(torch.as_tensor(x) for x in (q, qd, qdd))).fj.numpy()
    f = tc.joint_forces(m, *(torch.as_tensor(x) for x in (q, qd, qdd))).f.numpy()
    for i in range(len(q)):
        qp, vp, ap = O.to_pin(m, pm, q[i], qd[i], qdd[i])
        pin.rnea(pm, pd, qp, vp, ap)
        ours, ref, ours_f, ref_f = [], [], [], []
        for b, jn in enumerate(m.body_joint_names):
            if jn is None or m.jtype[b] == tc.FIXED:
                continue
            j = pm.getJointId(jn)
            ours.append(fj[i, b])
            ref.append(pd.f[j].vector)
            # inertial force of the body alone: I a_gf + v x* I v (Pinocchio's rnea forward pass)
            ours_f.append(f[i, b])
            ref_f.append((pm.inertias[j] * pd.a_gf[j] + pd.v[j].cross(pm.inertias[j] * pd.v[j])).vector)
        assert len(ours) == pm.njoints - 1
        assert_rel(torch.as_tensor(np.stack(ours)), torch.as_tensor(np.stack(ref)), 1e-10, f"{name} data.f")
        assert_rel(torch.as_tensor(np.stack(ours_f)), torch.as_tensor(np.stack(ref_f)), 1e-10, f"{name} f_b")


@pytest.mark.parametrize("name", ["arm", "mjcf4", "panda"])
def test_gradcheck(name):
    m = MODELS[name]
    q, qd, qdd = state(m, 2, 5)
    qd, qdd = 0.5 * qd, 0.5 * qdd

    def fn(q, qd, qdd):
        fr = tc.joint_forces(m, q, qd, qdd)
        return fr.f, fr.fj

    ins = tuple(x.clone().requires_grad_() for x in (q, qd, qdd))
    assert torch.autograd.gradcheck(fn, ins, eps=1e-6, atol=1e-7, rtol=1e-6)


@pytest.mark.parametrize("name", ["talos", "arm", "mjcf3"])
def test_gradient_equals_autograd_twin(name):
    m = MODELS[name]
    q, qd, qdd = state(m, 5, 9)
    w = torch.randn((5, m.nb, 6), dtype=D, generator=torch.Generator().manual_seed(0))

    def grads():
        ins = [x.clone().requires_grad_() for x in (q, qd, qdd)]
        fr = tc.joint_forces(m, *ins, gravity=(0.5, 0.1, -9.0))
        ((fr.fj * w).sum() + fr.f.square().sum()).backward()
        return [x.grad for x in ins]

    g_an = grads()
    with tc.gradient_mode("autograd"):
        g_tw = grads()
    for a, b, nm in zip(g_an, g_tw, ("q", "qd", "qdd")):
        assert_rel(a, b, 1e-11, f"{name} d/d{nm}")


def test_subtree_mask():
    m = MODELS["arm"]
    S = dyn.subtree_mask(m, D, torch.device("cpu"))
    for b in range(m.nb):
        for c in range(m.nb):
            assert bool(S[b, c]) == (b in m.ancestors[c])
    assert dyn.subtree_mask(m, D, torch.device("cpu")) is S  # cached
