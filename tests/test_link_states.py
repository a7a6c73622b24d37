"""``algorithms.kinematics.link_states`` (links at their body's frame copied, the others transformed by
einsum) against the plain formula ``R_b R_l``, ``p_b + R_b p_l``, ``A(p_l, R_l)^-1 v_b`` with broadcast
matmuls, values and gradients, on models where every link, no link and some links sit at their body's
frame; and the model-cached plan follows the model's link frames."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import torch_cmtm as tc
from torch_cmtm.algorithms import kinematics as kin
from torch_cmtm.spatial import inv_transform_motion

import oracles as O
from mjcf_gen import random_mjcf_tree

D = torch.float64


def plain(model, bs):
    idx = torch.as_tensor(model.link_body)
    Rb, pb = bs.R.index_select(-3, idx), bs.p.index_select(-2, idx)
    vb, ab = bs.v.index_select(-2, idx), bs.a.index_select(-2, idx)
    Rl, pl = model.link_R, model.link_p
    return (Rb @ Rl, pb + (Rb @ pl[..., None])[..., 0], inv_transform_motion(Rl, pl, vb),
            inv_transform_motion(Rl, pl, ab))


def chain(all_at_body: bool):
    """Revolute chain whose links are all at their body's frame, or (``False``) none of them is (every
    link has an offset frame: a rotated fixed child per body replaces it)."""
    b = tc.ModelBuilder()
    b.add_link("l0", mass=1.0, com=(0.0, 0.0, 0.1))
    for k in range(1, 4):
        b.add_link(f"l{k}", mass=1.0, com=(0.05, 0.0, 0.1))
        b.add_joint(f"j{k}", "revolute", f"l{k - 1}", f"l{k}", xyz=(0.0, 0.1, 0.2), axis=(0.0, 0.6, 0.8))
    m = b.build()
    if not all_at_body:
        g = torch.Generator().manual_seed(4)
        m.link_R = tc.so3.exp(torch.randn(len(m.link_names), 3, dtype=D, generator=g))
        m.link_p = torch.randn(len(m.link_names), 3, dtype=D, generator=g)
    return m


MODELS = {
    "all_at_body": chain(True),
    "none_at_body": chain(False),
    "talos": O.load_pair("talos")[0],
    "panda": O.load_pair("panda")[0],
    "mjcf": tc.load_mjcf(random_mjcf_tree(8, 10, floating=True)),
}


@pytest.mark.parametrize("name", list(MODELS))
def test_link_states_match_plain_formula(name):
    m = MODELS[name]
    plan = kin._link_plan(m, torch.device("cpu"))
    assert plan["all_same"] == (name == "all_at_body") and plan["none_same"] == (name == "none_at_body")
    q, qd, qdd = (torch.as_tensor(x, dtype=D) for x in O.random_state(m, 5, seed=3))
    ins = [x.clone().requires_grad_() for x in (q, qd, qdd)]
    w = [torch.randn(s, dtype=D, generator=torch.Generator().manual_seed(k))
         for k, s in enumerate(((5, len(m.link_names), 3, 3), (5, len(m.link_names), 3),
                                (5, len(m.link_names), 6), (5, len(m.link_names), 6)))]
    grads = []
    for fn in (kin.link_states, plain):
        bs = kin.body_states(m, *ins, torch.zeros(5, 6, dtype=D))
        out = fn(m, bs)
        grads.append(torch.autograd.grad(sum((o * wk).sum() for o, wk in zip(out, w)), ins))
        if fn is kin.link_states:
            got = out
        else:
            ref = out
    for a, b_, nm in zip(got, ref, ("R", "p", "v", "a")):
        assert a.shape == b_.shape
        assert torch.allclose(a, b_, atol=1e-14, rtol=0), (name, nm, float((a - b_).abs().max()))
    for a, b_ in zip(*grads):
        assert torch.allclose(a, b_, atol=1e-12, rtol=1e-12), (name, float((a - b_).abs().max()))


def test_plan_follows_the_model():
    m = chain(True)
    q = torch.randn(2, m.nq, dtype=D, generator=torch.Generator().manual_seed(1))
    bs = kin.body_states(m, q, torch.zeros_like(q), torch.zeros_like(q), torch.zeros(2, 6, dtype=D))
    assert kin._link_plan(m, q.device)["all_same"]
    m2 = m.to()  # a copy with new link-frame tensors: its own plan
    m2.link_p = m2.link_p.clone()
    m2.link_p[-1, 0] = 0.3
    assert not kin._link_plan(m2, q.device)["all_same"]
    assert kin._link_plan(m, q.device)["all_same"]
    for a, b_ in zip(kin.link_states(m2, bs), plain(m2, bs)):
        assert torch.allclose(a, b_, atol=1e-14, rtol=0)
