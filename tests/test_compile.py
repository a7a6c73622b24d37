"""torch.compile(fullgraph=True) through the public API: the C++ kernels are custom operators with fake
implementations, the autograd Functions are traced with their analytic backward; no graph breaks, and the
compiled values and gradients equal the eager ones."""
from __future__ import annotations

import pytest
import torch

import torch_cmtm as tc
from torch_cmtm import _cpp

from oracles import load_pair, random_state

pytestmark = pytest.mark.skipif(not _cpp.available(), reason="the C++ extension is not loaded")


def _loss(m):
    def f(q, qd, qdd):
        tau = tc.inverse_dynamics(m, q, qd, qdd)
        z = tc.zmp(m, q, qd, qdd, plane_height=0.05)
        p = tc.forward_kinematics(m, q, qd, qdd).p
        return (tau ** 2).sum() + (z ** 2).sum() + (p ** 2).sum()
    return f


def _grads(f, q, qd, qdd):
    xs = [t.clone().requires_grad_(True) for t in (q, qd, qdd)]
    loss = f(*xs)
    loss.backward()
    return [loss.detach()] + [x.grad for x in xs]


@pytest.fixture(scope="module")
def talos():
    m, _ = load_pair("talos")
    q, qd, qdd = (torch.tensor(x) for x in random_state(m, 6, seed=21))
    return m, q, qd, qdd


def test_no_graph_breaks(talos):
    m, q, qd, qdd = talos
    torch._dynamo.reset()
    xs = [t.clone().requires_grad_(True) for t in (q, qd, qdd)]
    ex = torch._dynamo.explain(_loss(m))(*xs)
    assert ex.graph_break_count == 0, ex.break_reasons
    assert ex.graph_count == 1


@pytest.mark.parametrize("backend", ["aot_eager", "inductor"])
def test_fullgraph_values_and_gradients(talos, backend):
    m, q, qd, qdd = talos
    torch._dynamo.reset()
    f = _loss(m)
    cf = torch.compile(f, fullgraph=True, backend=backend)
    want = _grads(f, q, qd, qdd)
    got = _grads(cf, q, qd, qdd)
    for a, b in zip(got, want):
        assert torch.allclose(a, b, rtol=1e-12, atol=1e-12), float((a - b).abs().max())
    # a second batch of the same shape reuses the graph and still agrees
    q2 = q + 0.1
    for a, b in zip(_grads(cf, q2, qd, qdd), _grads(f, q2, qd, qdd)):
        assert torch.allclose(a, b, rtol=1e-12, atol=1e-12)


def test_compiled_kernels_are_the_custom_ops(talos):
    """The compiled graph calls the C++ operators (not the torch recursion) forward and backward."""
    m, q, qd, qdd = talos
    torch._dynamo.reset()
    seen = []

    def backend(gm, inputs):
        from torch._functorch.aot_autograd import aot_module_simplified, make_boxed_func

        def record(g, _):
            seen.extend(str(n.target) for n in g.graph.nodes if n.op == "call_function")
            return make_boxed_func(g)
        return aot_module_simplified(gm, inputs, fw_compiler=record, bw_compiler=record)

    cf = torch.compile(_loss(m), fullgraph=True, backend=backend)
    _grads(cf, q, qd, qdd)
    for op in ("torch_cmtm.rnea", "torch_cmtm.rnea_vjp", "torch_cmtm.external_wrench",
               "torch_cmtm.link_kinematics", "torch_cmtm.link_vjp"):
        assert any(s.startswith(op + ".") for s in seen), (op, sorted(set(seen)))


def _fd_loss(m):
    def f(q, qd, tau, f_ext):
        qdd = tc.forward_dynamics(m, q, qd, tau, f_ext=f_ext)
        return (qdd ** 2).sum() + (tc.inverse_dynamics(m, q, qd, qdd, f_ext=f_ext) ** 2).sum()
    return f


def _fd_grads(f, *xs):
    xs = [t.clone().requires_grad_(True) for t in xs]
    loss = f(*xs)
    loss.backward()
    return [loss.detach()] + [x.grad for x in xs]


@pytest.mark.parametrize("backend", ["aot_eager", "inductor"])
def test_forward_dynamics_fullgraph(talos, backend):
    """forward_dynamics (ABA forward, M^-1 solve + inverse-dynamics VJP backward) and inverse_dynamics with
    external wrenches compile to one graph of the C++ operators and give the eager values and gradients."""
    m, q, qd, qdd = talos
    gen = torch.Generator().manual_seed(5)
    f_ext = torch.randn(q.shape[0], m.nb, 6, generator=gen, dtype=q.dtype)
    tau = tc.inverse_dynamics(m, q, qd, qdd)
    torch._dynamo.reset()
    f = _fd_loss(m)
    xs = [t.clone().requires_grad_(True) for t in (q, qd, tau, f_ext)]
    ex = torch._dynamo.explain(f)(*xs)
    assert ex.graph_break_count == 0 and ex.graph_count == 1, ex.break_reasons
    torch._dynamo.reset()
    seen = []

    def recording(gm, inputs):
        from torch._functorch.aot_autograd import aot_module_simplified, make_boxed_func

        def record(g, _):
            seen.extend(str(n.target) for n in g.graph.nodes if n.op == "call_function")
            return make_boxed_func(g)
        return aot_module_simplified(gm, inputs, fw_compiler=record, bw_compiler=record)

    cf = torch.compile(f, fullgraph=True, backend=recording if backend == "aot_eager" else backend)
    got, want = _fd_grads(cf, q, qd, tau, f_ext), _fd_grads(f, q, qd, tau, f_ext)
    for a, b in zip(got, want):
        assert torch.allclose(a, b, rtol=1e-12, atol=1e-12), float((a - b).abs().max())
    if backend == "aot_eager":
        for op in ("torch_cmtm.aba", "torch_cmtm.aba_solve", "torch_cmtm.rnea_vjp", "torch_cmtm.rnea"):
            assert any(s.startswith(op + ".") for s in seen), (op, sorted(set(seen)))
