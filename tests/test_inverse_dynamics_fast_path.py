"""The common ``inverse_dynamics`` call with a gradient (CPU, the model's gravity, no f_ext, analytic
gradient mode) takes :class:`torch_cmtm.autograd.RneaFn`: one rnea kernel forward, one rnea_vjp kernel
backward (the q-cotangent mapped to the coordinates inside the kernel). It must give the numbers of the
general path (:class:`~torch_cmtm.autograd.DynamicsFn`, taken when gravity is passed explicitly) and of
autograd through the pure-torch recursion, keep the clear errors, and stay out of torch.func transforms.
"""
from __future__ import annotations

import pytest
import torch
from torch.func import grad

import torch_cmtm as tc
from torch_cmtm import _cpp

from oracles import every_joint_model, load_pair, scaled_gradcheck

pytestmark = pytest.mark.skipif(not _cpp.available(), reason="needs the C++ extension")


_MODELS = {}


def _model(name):
    if name not in _MODELS:
        _MODELS[name] = every_joint_model() if name == "mixed" else load_pair(name)[0]
    return _MODELS[name]


def _inputs(m, shape, dtype, seed):
    g = torch.Generator().manual_seed(seed)
    return [(torch.randn(shape + (m.nv,), generator=g, dtype=torch.float64) * 0.7).to(dtype).requires_grad_()
            for _ in range(3)]


def _node(t):
    """The name of the autograd node behind t, past the batch reshapes."""
    f = t.grad_fn
    while type(f).__name__ in ("ViewBackward0", "ReshapeAliasBackward0", "UnsafeViewBackward0"):
        f = f.next_functions[0][0]
    return type(f).__name__


def _value_and_grads(fn, xs, seed):
    tau = fn(*xs)
    w = torch.randn(tau.shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64).to(tau.dtype)
    gs = torch.autograd.grad((tau * w).sum(), xs)
    return tau.detach(), gs, _node(tau)


@pytest.mark.parametrize("name", ["talos", "panda", "mixed"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("shape", [(), (1,), (17,), (2, 3)])
def test_fast_path_equals_the_general_path_and_the_twin(name, dtype, shape):
    """Values and gradients (every input) equal the general DynamicsFn path (the same kernels: bitwise)
    and autograd through the torch recursion (1e-12 relative in float64)."""
    m = _model(name).to(dtype=dtype)
    xs = _inputs(m, shape, dtype, seed=len(shape) + m.nv)
    tau, gs, fn = _value_and_grads(lambda *a: tc.inverse_dynamics(m, *a), xs, 1)
    assert fn == "RneaFnBackward"
    gen_tau, gen_gs, gen_fn = _value_and_grads(lambda *a: tc.inverse_dynamics(m, *a, gravity=m.gravity), xs, 1)
    assert gen_fn == "DynamicsFnBackward", gen_fn
    assert torch.equal(tau, gen_tau)
    for a, b in zip(gs, gen_gs):
        assert torch.equal(a, b)
    with tc.use_backend("torch"), tc.gradient_mode("autograd"):
        ref_tau, ref_gs, _ = _value_and_grads(lambda *a: tc.inverse_dynamics(m, *a), xs, 1)
    tol = 1e-12 if dtype == torch.float64 else 2e-5
    scale = lambda t: max(float(t.abs().max()), 1.0)
    assert float((tau - ref_tau).abs().max()) <= tol * scale(ref_tau)
    for a, b in zip(gs, ref_gs):
        assert float((a - b).abs().max()) <= tol * scale(b)


def test_fast_path_gradcheck():
    """Analytic gradients of the fast path against finite differences (float64, every input)."""
    for name in ("mixed", "panda"):
        m = _model(name)
        xs = _inputs(m, (2,), torch.float64, seed=3)
        assert scaled_gradcheck(lambda *a: tc.inverse_dynamics(m, *a), xs)


def test_fast_path_partial_grads_and_expanded_cotangent():
    """Only some inputs requiring grad, and the stride-0 cotangent of ``tau.sum()``."""
    m = _model("talos")
    q, qd, qdd = (x.detach() for x in _inputs(m, (5,), torch.float64, seed=4))
    qdr = qd.clone().requires_grad_()
    tau = tc.inverse_dynamics(m, q, qdr, qdd)
    assert _node(tau) == "RneaFnBackward"
    tau.sum().backward()
    x = qdr.detach().clone().requires_grad_()
    tc.inverse_dynamics(m, q, x, qdd, gravity=m.gravity).sum().backward()
    assert torch.equal(qdr.grad, x.grad)


def test_fast_path_errors():
    """Non-finite inputs are named (the kernel refuses, the full path explains); double backward is
    refused; an input modified in place after the forward is caught by autograd."""
    m = _model("panda")
    q, qd, qdd = _inputs(m, (3,), torch.float64, seed=5)
    bad = q.detach().clone()
    bad[1, 2] = float("nan")
    with pytest.raises(ValueError, match="qd contains non-finite"):
        tc.inverse_dynamics(m, q, torch.full_like(qd, float("inf")).requires_grad_(), qdd)
    with pytest.raises(ValueError, match="q contains non-finite"):
        tc.inverse_dynamics(m, bad.requires_grad_(), qd, qdd)
    with pytest.raises(RuntimeError, match="double backward"):
        torch.autograd.grad(tc.inverse_dynamics(m, q, qd, qdd).square().sum(), q, create_graph=True)
    y = qdd.detach().clone().requires_grad_()
    z = y * 1.0
    tau = tc.inverse_dynamics(m, q, qd, z)
    with torch.no_grad():
        z.add_(1.0)
    with pytest.raises(RuntimeError, match="modified by an inplace operation"):
        tau.sum().backward()


def test_torch_func_takes_the_general_path():
    """Under torch.func (grad) the call goes through DynamicsFn (setup_context, vmap rules): same numbers."""
    m = _model("mixed")
    q, qd, qdd = (x.detach() for x in _inputs(m, (), torch.float64, seed=6))
    gq = grad(lambda x: tc.inverse_dynamics(m, x, qd, qdd).square().sum())(q)
    x = q.clone().requires_grad_()
    tc.inverse_dynamics(m, x, qd, qdd).square().sum().backward()
    torch.testing.assert_close(gq, x.grad, rtol=1e-13, atol=1e-13)


def test_inertial_parameter_gradients_skip_the_fast_path():
    """A model whose inertias require grad (with_inertial_parameters) is not the common call."""
    m = _model("panda")
    phi = tc.identification.inertial_parameters(m).clone().requires_grad_()
    mp = m.with_inertial_parameters(phi)
    q, qd, qdd = (x.detach() for x in _inputs(m, (2,), torch.float64, seed=8))
    tau = tc.inverse_dynamics(mp, q, qd, qdd)
    assert _node(tau) != "RneaFnBackward"
    (g,) = torch.autograd.grad(tau.sum(), phi)
    Y = tc.identification.joint_torque_regressor(m, q, qd, qdd)
    torch.testing.assert_close(g, Y.sum((0, 1)), rtol=1e-12, atol=1e-12)


def test_general_path_with_an_explicit_none_f_ext():
    """DynamicsFn given ``f_ext=None`` explicitly (as torch.compile's argument binding does) returns no
    gradient for it and the same gradients as without it."""
    from torch_cmtm.autograd import DynamicsFn
    from torch_cmtm.validation import gravity_acc

    m = _model("talos")
    q, qd, qdd = _inputs(m, (4,), torch.float64, seed=9)
    ba = gravity_acc(m, None, q)
    g7 = torch.autograd.grad(DynamicsFn.apply(q, qd, qdd, m, ba, "tau", None)[0].square().sum(), (q, qd, qdd))
    g6 = torch.autograd.grad(DynamicsFn.apply(q, qd, qdd, m, ba, "tau")[0].square().sum(), (q, qd, qdd))
    for a, b in zip(g7, g6):
        assert torch.equal(a, b)
