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
