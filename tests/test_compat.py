"""torch_cmtm._compat: the shims over private torch internals work on plain tensors, tensors that require
grad, and tensors wrapped by torch.func transforms (vmap, grad, jacrev), so a torch upgrade that moves
them fails here, in one place."""
from __future__ import annotations

import torch
from torch.func import grad, jacrev, vmap

from torch_cmtm import _compat


def test_is_functorch_wrapped(gen):
    x = torch.randn(3, 2, generator=gen, dtype=torch.float64)
    assert _compat.is_functorch_wrapped(x) is False
    assert _compat.is_functorch_wrapped(x.clone().requires_grad_()) is False
    seen = []

    def f(t):
        seen.append(_compat.is_functorch_wrapped(t))
        return t.sin().sum()

    vmap(f)(x)
    grad(f)(x[0])
    jacrev(lambda t: f(t) * t)(x[0])
    vmap(jacrev(f))(x)
    assert seen == [True] * 4


def test_in_functorch_transform():
    assert _compat.in_functorch_transform() is False
    seen = []

    def f(t):
        seen.append(_compat.in_functorch_transform())
        return t.square().sum()

    vmap(f)(torch.ones(2, 3))
    grad(f)(torch.ones(3))
    jacrev(f)(torch.ones(3))
    assert seen == [True] * 3
    assert _compat.in_functorch_transform() is False  # and nothing leaks out of the transforms


def test_tensor_version_counts_in_place_changes():
    for t in (torch.zeros(3), torch.zeros(3, requires_grad=True).clone()):
        v0 = _compat.tensor_version(t)
        assert isinstance(v0, int)
        with torch.no_grad():
            t.add_(1.0)
        assert _compat.tensor_version(t) == v0 + 1
        t2 = t.detach()  # shares the counter with its base
        t2.mul_(2.0)
        assert _compat.tensor_version(t) == v0 + 2
        t + 1.0  # out of place: no change
        assert _compat.tensor_version(t) == v0 + 2


def test_gravity_cache_follows_in_place_edits():
    """What tensor_version serves: the cached base acceleration is rebuilt when model.gravity changes."""
    import torch_cmtm as tc
    b = tc.ModelBuilder().add_link("a").add_link("b", mass=2.0, com=(0.1, 0, 0))
    m = b.add_joint("j", "revolute", "a", "b", axis=(0, 1, 0)).build()
    z = torch.zeros(1, dtype=torch.float64)
    t0 = tc.inverse_dynamics(m, z, z, z)
    m.gravity[2] = -2 * 9.81
    assert torch.allclose(tc.inverse_dynamics(m, z, z, z), 2 * t0, rtol=1e-15, atol=0)


class _Scale(torch.autograd.Function):
    """A setup_context Function with a non-tensor argument and a default, as the library's are."""

    generate_vmap_rule = True

    @staticmethod
    def forward(x, k, offset=0.0):
        return x * k + offset

    @staticmethod
    def setup_context(ctx, inputs, output):
        ctx.k = inputs[1]
        ctx.n = len(inputs)

    @staticmethod
    def backward(ctx, g):
        return (g * ctx.k,) + (None,) * (ctx.n - 1)


def test_apply_function_is_function_apply(gen):
    """apply_function (the C apply without the per-call signature binding) gives apply's values, graph and
    gradients, and inside torch.func transforms falls back to apply (vmap, grad, jacrev work)."""
    x = torch.randn(4, 3, generator=gen, dtype=torch.float64)
    a = x.clone().requires_grad_()
    b = x.clone().requires_grad_()
    ya = _Scale.apply(a, 3.0, 0.5)
    yb = _compat.apply_function(_Scale, b, 3.0, 0.5)
    assert torch.equal(ya, yb) and type(ya.grad_fn) is type(yb.grad_fn)
    ya.square().sum().backward()
    yb.square().sum().backward()
    assert torch.equal(a.grad, b.grad)
    with torch.no_grad():
        assert _compat.apply_function(_Scale, x, 2.0, 0.0).grad_fn is None
    f = lambda t: _compat.apply_function(_Scale, t, 2.0, 1.0).sin().sum()
    torch.testing.assert_close(grad(f)(x[0]), 2.0 * torch.cos(2.0 * x[0] + 1.0), rtol=1e-15, atol=0)
    torch.testing.assert_close(vmap(grad(f))(x), 2.0 * torch.cos(2.0 * x + 1.0), rtol=1e-15, atol=0)
    torch.testing.assert_close(jacrev(lambda t: _compat.apply_function(_Scale, t, 2.0, 0.0))(x[0]),
                               2.0 * torch.eye(3, dtype=torch.float64), rtol=0, atol=0)
