"""Caches that follow the model: every parameter a user can set (assigned or edited in place), in float64
and float32, on the C++ and the torch path, is seen by the next call (dtype casts, C++ packings, K, the
gravity base acceleration are all derived through ``Model._cached``).

The reference for "what the model holds now" is a fresh copy (``model.to()``: new, empty caches) evaluated
on the torch path in float64; every case also checks that the change really changed the output."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import oracles as O
import torch_cmtm as tc
from torch_cmtm import _cpp
from torch_cmtm.validation import model_for

DTYPES = [torch.float64, torch.float32]
BACKENDS = ["auto", "torch"]
TOL = {torch.float64: 1e-12, torch.float32: 2e-5}


@pytest.fixture
def panda():
    return tc.load_urdf(O.erd_path(O.ROBOTS["panda"][0]))


def _state(m, dtype, seed=0):
    q, qd, qdd = O.random_state(m, 3, seed=seed)
    return tuple(torch.as_tensor(x, dtype=dtype) for x in (q, qd, qdd))


def _outputs(m, dtype, backend, state):
    """Everything the parameters can affect, evaluated in ``dtype`` on ``backend`` (float64 results)."""
    q, qd, qdd = (x.to(dtype) for x in state)
    tc.set_backend(backend)
    try:
        fk = tc.forward_kinematics(m, q, qd, qdd)
        out = dict(tau=tc.inverse_dynamics(m, q, qd, qdd), F=tc.external_wrench(m, q, qd, qdd), R=fk.R, p=fk.p,
                   v=fk.twist, H=tc.mass_matrix(m, q), dtau=tc.inverse_dynamics_jacobians(m, q, qd, qdd)[0])
        qg = q.clone().requires_grad_()
        out["grad"] = torch.autograd.grad(tc.inverse_dynamics(m, qg, qd, qdd).square().sum(), qg)[0]
        mc = model_for(m, dtype, q.device)
        for k in ("lower", "upper", "velocity_limit", "effort_limit", "gravity"):
            out[k] = getattr(mc, k)
    finally:
        tc.set_backend("auto")
    return {k: v.detach().double().clone() for k, v in out.items()}


def _close(a, b, tol):
    return all(torch.allclose(a[k], b[k], rtol=tol, atol=tol * max(1.0, float(b[k].abs().max()))) for k in b)


def _changes(m):
    """(parameter, description, function applying the change to a model) for every settable parameter."""
    rot = tc.so3.exp(torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64))
    b = m.link_body[m.link("panda_link4")]
    li = m.link("panda_hand")
    M_new = tc.spatial.inertia_matrix(torch.tensor(2.0, dtype=torch.float64), torch.tensor([0.1, 0.0, -0.05]).double(),
                                      torch.diag(torch.tensor([0.02, 0.03, 0.01], dtype=torch.float64)))

    def assign(name, f):
        return lambda mm: setattr(mm, name, f(getattr(mm, name).clone()))

    def inplace(f):
        return lambda mm: f(mm)

    def set_row(name, i, val):
        def g(x):
            x[i] = val
            return x
        return g

    ax = torch.tensor([0.0, 0.6, 0.8], dtype=torch.float64)
    lim = lambda x: torch.where(torch.isfinite(x), x * 0.5, x) + 0.25
    return [
        ("gravity", "assign", lambda mm: setattr(mm, "gravity", (0.0, 0.0, -1.62))),
        ("gravity", "in place", inplace(lambda mm: mm.gravity.__setitem__(2, -1.62))),
        ("gravity", "in place (op)", inplace(lambda mm: mm.gravity.mul_(-0.5))),
        ("R0", "assign", assign("R0", set_row("R0", b, rot))),
        ("R0", "in place", inplace(lambda mm: mm.R0[b].copy_(mm.R0[b] @ rot))),
        ("p0", "assign", assign("p0", lambda x: x + 0.05)),
        ("p0", "in place", inplace(lambda mm: mm.p0[b].add_(0.1))),
        ("axis", "assign", assign("axis", set_row("axis", b, ax))),
        ("axis", "in place", inplace(lambda mm: mm.axis[b].copy_(ax))),
        ("M", "assign", assign("M", set_row("M", b, M_new))),
        ("M", "in place", inplace(lambda mm: mm.M.mul_(1.3))),
        ("link_R", "assign", assign("link_R", set_row("link_R", li, rot))),
        ("link_R", "in place", inplace(lambda mm: mm.link_R[li].copy_(rot))),
        ("link_p", "assign", assign("link_p", lambda x: x + 0.1)),
        ("link_p", "in place", inplace(lambda mm: mm.link_p[li].add_(0.2))),
        ("lower", "assign", assign("lower", lim)),
        ("upper", "in place", inplace(lambda mm: mm.upper.__setitem__(0, 0.5))),
        ("velocity_limit", "assign", assign("velocity_limit", lim)),
        ("effort_limit", "in place", inplace(lambda mm: mm.effort_limit.__setitem__(0, 5.0))),
    ]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", DTYPES)
def test_every_parameter_change_is_seen(panda, dtype, backend):
    """Warm every cache (call everything), change one parameter, call again: the results equal those of a
    fresh copy holding the new values, and differ from the old ones."""
    state = _state(panda, torch.float64)
    for name, how, change in _changes(panda):
        m = panda.to()  # an independent copy (its own tensors, empty caches)
        before = _outputs(m, dtype, backend, state)  # warms the casts, C++ packings, K, gravity cache
        change(m)
        after = _outputs(m, dtype, backend, state)
        ref = _outputs(m.to(), torch.float64, "torch", state)
        assert _close(after, ref, TOL[dtype]), f"{name} ({how}): stale results in {dtype} on {backend}"
        assert not _close(before, ref, 1e-6), f"{name} ({how}): the change did not change anything (weak test)"


def test_issue_reproduction_gravity_after_float32_call(panda):
    """The issue's case: a float32 call, then ``model.gravity = ...``: float32 must follow float64."""
    q, qd, qdd = _state(panda, torch.float64, seed=3)
    tc.inverse_dynamics(panda, q.float(), qd.float(), qdd.float())
    panda.gravity = torch.tensor([0.0, 0.0, 0.0])
    t64 = tc.inverse_dynamics(panda, q, qd, qdd)
    t32 = tc.inverse_dynamics(panda, q.float(), qd.float(), qdd.float())
    torch.testing.assert_close(t32.double(), t64, rtol=1e-4, atol=1e-4)
    zero_g = tc.inverse_dynamics(panda, q, torch.zeros_like(qd), torch.zeros_like(qdd))
    assert float(zero_g.abs().max()) < 1e-12  # no gravity, no motion: no torque


def test_cpp_packing_follows(panda):
    if not _cpp.available():
        pytest.skip("C++ extension not available")
    first = _cpp.flat_model(panda)
    assert _cpp.flat_model(panda) is first and panda._cpp is first
    panda.p0[1, 2] += 0.01
    assert panda._cpp is None  # stale packing no longer reported
    second = _cpp.flat_model(panda)
    assert second is not first and float(second[1][1 * 51 + 9 + 2]) == float(panda.p0[1, 2])
    panda._cpp = None
    assert _cpp.flat_model(panda) is not second
    with pytest.raises(AttributeError, match="derived"):
        panda._cpp = second


def test_assignment_is_checked_and_cast(panda):
    panda.gravity = [0.0, 0.0, -1.62]  # a list: cast to the model's tensor type
    assert panda.gravity.dtype == torch.float64 and float(panda.gravity[2]) == -1.62
    panda.effort_limit = torch.full((panda.nv,), 3.0, dtype=torch.float32)
    assert panda.effort_limit.dtype == torch.float64
    with pytest.raises(ValueError, match=r"Model.gravity: expected shape \(3,\), got \(2,\)"):
        panda.gravity = (0.0, 1.0)
    with pytest.raises(ValueError, match="Model.M: contains non-finite values"):
        panda.M = panda.M * float("nan")
    with pytest.raises(ValueError, match="Model.upper: contains non-finite"):
        panda.upper = torch.full((panda.nv,), float("nan"))
    panda.upper = torch.full((panda.nv,), float("inf"))  # limits may be infinite
    with pytest.raises(TypeError, match="Model.p0: expected a tensor"):
        panda.p0 = "nope"
    for name in ("nv", "parent", "jtype", "link_names", "K", "joint_names"):
        with pytest.raises(AttributeError, match=f"Model.{name} is part of the structure"):
            setattr(panda, name, getattr(panda, name))
    panda.name = "renamed"  # plain data
    assert "renamed" in repr(panda)


def test_copies_are_independent(panda):
    """``Model.to`` gives a copy: editing the original does not change the copy and vice versa; the
    float32 cast that the API caches follows the original."""
    c32 = panda.to(torch.float32)
    g0 = c32.gravity.clone()
    panda.gravity[2] = -3.0
    assert torch.equal(c32.gravity, g0)
    assert float(model_for(panda, torch.float32, torch.device("cpu")).gravity[2]) == -3.0
    c32.gravity[2] = -5.0
    assert float(panda.gravity[2]) == -3.0
    same = panda.to()  # same dtype and device: still a copy
    same.M[1, 0, 0] += 1.0
    same.gravity[0] = 1.0
    assert float(panda.M[1, 0, 0]) != float(same.M[1, 0, 0]) and float(panda.gravity[0]) == 0.0


@pytest.mark.parametrize("dtype", DTYPES)
def test_K_follows_axis(panda, dtype):
    m = panda.to(dtype)
    K0 = m.K
    assert m.K is K0  # cached
    b = m._body_of_joint("panda_joint2")
    m.axis[b] = torch.tensor([1.0, 0.0, 0.0], dtype=dtype)
    assert m.K is not K0 and torch.equal(m.K[b][3:, 0], m.axis[b])
    assert np.allclose(K0[b][3:, 0].numpy(), panda.axis[b].numpy())
