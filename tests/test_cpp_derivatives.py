"""C++ Jacobian / VJP kernels (csrc/vjp.cpp, csrc/jacobians.cpp) against the pure-torch reference
(torch_cmtm.algorithms.derivatives, itself checked against Pinocchio's computeRNEADerivatives), on Panda,
Talos (floating base), G1 and a spherical/prismatic ModelBuilder model; float64 to 3e-13, float32 1e-4 (see TOL)."""
import sys

import numpy as np
import pinocchio as pin
import pytest
import torch

import torch_cmtm as tc
from torch_cmtm import _cpp, _cpp_derivatives as cd
from torch_cmtm.algorithms import derivatives as der
from torch_cmtm.algorithms import dynamics as dyn
from torch_cmtm.algorithms.kinematics import body_states

import oracles
from oracles import record

pytestmark = pytest.mark.skipif(not cd.available(), reason=(
    "C++ derivative kernels not available: torch_cmtm._C is not built with csrc/vjp.cpp and csrc/jacobians.cpp "
    f"(load error: {_cpp.load_error()})" if not _cpp.available() else
    "C++ derivative kernels not registered: rebuild torch_cmtm._C (pip install --no-build-isolation -e .)"))


def _spherical_model():
    b = tc.ModelBuilder(name="sph")
    b.add_link("base", mass=1.0, com=(0, 0, 0.1), inertia=np.diag([0.01, 0.02, 0.03]))
    b.add_link("a", mass=1.2, com=(0.0, 0.1, 0.02), inertia=[[0.02, 0.001, 0], [0.001, 0.01, 0.002], [0, 0.002, 0.015]])
    b.add_link("b", mass=0.8, com=(0.05, 0, -0.03), inertia=np.diag([0.01, 0.012, 0.006]))
    b.add_link("c", mass=0.5, com=(0, 0, 0.1), inertia=np.diag([0.004, 0.004, 0.001]))
    b.add_link("d", mass=0.3, com=(0.02, 0.01, 0), inertia=np.diag([0.001, 0.002, 0.002]))
    b.add_link("e", mass=0.7, com=(0.1, 0, 0), inertia=np.diag([0.002, 0.006, 0.006]))
    rot = lambda r: tc.so3.exp(torch.tensor(r, dtype=torch.float64)).numpy()
    b.add_joint("j1", "spherical", "base", "a", xyz=(0, 0, 0.2), rot=rot((0.1, -0.2, 0.3)))
    b.add_joint("j2", "prismatic", "a", "b", xyz=(0, 0.3, 0), rot=rot((0, 0.4, 0)), axis=(0, 1, 1))
    b.add_joint("j3", "spherical", "b", "c", xyz=(0.1, 0, 0.1), rot=rot((0.2, 0, -0.1)))
    b.add_joint("j4", "fixed", "c", "d", xyz=(0, 0.05, 0.2), rot=rot((0.3, 0.3, 0)))
    b.add_joint("j5", "revolute", "a", "e", xyz=(0, -0.1, 0.1), axis=(1, 0, 0))
    return b.build(floating_base=True)


_MODELS = {}


def _model(name):
    if name not in _MODELS:
        _MODELS[name] = _spherical_model() if name == "spherical" else oracles.load_pair(name)[0]
    return _MODELS[name]


def _states(m, shape, dtype, seed=0):
    n = int(np.prod(shape)) if shape else 1
    q, qd, qdd = (torch.tensor(x, dtype=dtype).reshape(tuple(shape) + (-1,)) for x in oracles.random_state(m, n, seed))
    mm = m.to(dtype) if hasattr(m, "to") else m
    ba = torch.zeros(tuple(shape) + (6,), dtype=dtype)
    ba[..., 2] = 9.81
    bs = body_states(mm, q, qd, qdd, ba)
    fr = dyn.body_forces(mm, bs)
    return mm, bs, fr, qd


def _close(a, b, tol):
    """``max |a - b| / max(1, max |b|) < tol``, recorded per calling test and dtype (``--oracle-errors``)."""
    scale = max(float(b.abs().max()), 1.0)
    err = float((a - b).abs().max()) / scale
    record(f"{sys._getframe(1).f_code.co_name} [{str(b.dtype).split('.')[-1]}]", err)
    assert err < tol, f"relative error {err:.3e} >= {tol:.0e}"


# relative to max(1, max |reference|), ~100x above the worst errors measured with
# `pytest tests/test_cpp_derivatives.py --oracle-errors` (AVX2 build): float64 2.7e-15 (VJPs), Pinocchio's
# computeRNEADerivatives 6.3e-16; float32 1.5e-6 (VJPs; the 1e-4 it had is 70x above)
TOL = {torch.float64: 3e-13, torch.float32: 1e-4}
ROBOTS = ["panda", "talos", "g1", "spherical"]
SHAPES = [(), (3,), (2, 3)]


@pytest.mark.parametrize("name", ROBOTS)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_vjps_match_reference(name, dtype):
    for shape in SHAPES:
        m, bs, fr, qd = _states(_model(name), shape, dtype, seed=len(shape))
        g = torch.Generator().manual_seed(1)
        rnd = lambda like: torch.randn(like.shape, generator=g, dtype=torch.float64).to(dtype)
        gt, gF = rnd(qd), rnd(qd[..., :6] if m.nv >= 6 else torch.zeros(qd.shape[:-1] + (6,)))
        for a, b in [(gt, gF), (gt, None), (None, gF)]:
            ref = der.dynamics_vjp(m, bs, fr, qd, a, b)
            out = cd.dynamics_vjp(m, bs, dyn.Forces(None, fr.fj), qd, a, b)
            for x, y in zip(out, ref):
                assert x.shape == y.shape and x.dtype == dtype
                _close(x, y, TOL[dtype])
        cot = [rnd(bs.R), rnd(bs.p), rnd(bs.v), rnd(bs.a)]
        for x, y in zip(cd.fk_vjp(m, bs, qd, *cot), der.fk_vjp(m, bs, qd, *cot)):
            assert x.shape == y.shape
            _close(x, y, TOL[dtype])


@pytest.mark.parametrize("name", ROBOTS)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_recomputing_rnea_vjp_matches_reference(name, dtype):
    """The checkpointed VJP (states recomputed per sample in C++) equals the reference from saved states."""
    for shape in SHAPES:
        m0 = _model(name)
        n = int(np.prod(shape)) if shape else 1
        q, qd, qdd = (torch.tensor(x, dtype=dtype).reshape(tuple(shape) + (-1,))
                      for x in oracles.random_state(m0, n, seed=3))
        m = m0.to(dtype)
        ba = torch.tensor([0.3, -0.2, 9.81, 0, 0, 0], dtype=dtype)
        bs = body_states(m, q, qd, qdd, ba.expand(tuple(shape) + (6,)))
        fr = dyn.body_forces(m, bs)
        g = torch.Generator().manual_seed(2)
        gt = torch.randn(qd.shape, generator=g, dtype=torch.float64).to(dtype)
        gF = torch.randn(tuple(shape) + (6,), generator=g, dtype=torch.float64).to(dtype)
        for a, b in [(gt, gF), (gt, None), (None, gF)]:
            ref = der.dynamics_vjp(m, bs, fr, qd, a, b)
            out = cd.rnea_vjp(m, q, qd, qdd, ba, a, b)
            for x, y in zip(out, ref):
                assert x.shape == y.shape and x.dtype == dtype
                _close(x, y, TOL[dtype])


def test_public_gradients_equal_on_both_backends():
    """What users see: gradients through inverse_dynamics/external_wrench, C++ path vs pure torch."""
    import torch_cmtm as tc
    m = _model("talos")
    q, qd, qdd = (torch.tensor(x) for x in oracles.random_state(m, 4, seed=4))

    def grads():
        a, b, c = (x.clone().requires_grad_() for x in (q, qd, qdd))
        loss = tc.inverse_dynamics(m, a, b, c).square().sum() + tc.external_wrench(m, a, b, c).sin().sum()
        return torch.autograd.grad(loss, (a, b, c))

    ref_backend = tc.get_backend()
    try:
        tc.set_backend("cpp")
        g_cpp = grads()
        tc.set_backend("torch")
        g_torch = grads()
    finally:
        tc.set_backend(ref_backend)
    for x, y in zip(g_cpp, g_torch):
        _close(x, y, TOL[torch.float64])


@pytest.mark.parametrize("name", ROBOTS)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_jacobians_match_reference(name, dtype):
    for shape in SHAPES:
        m, bs, fr, qd = _states(_model(name), shape, dtype, seed=10 + len(shape))
        (dt, dF), (rt, rF) = cd.dynamics_jacobians(m, bs, fr, qd), der.dynamics_jacobians(m, bs, fr, qd)
        assert dt.shape == rt.shape == tuple(shape) + (3, m.nv, m.nv) and dF.shape == rF.shape
        _close(dt, rt, TOL[dtype])
        _close(dF, rF, TOL[dtype])
        if name in ("panda", "spherical"):  # state_jacobians output is (nb, 3, 18, nv) per sample: keep it small
            _close(cd.state_jacobians(m, bs, qd), der.state_jacobians(m, bs, qd), TOL[dtype])


@pytest.mark.parametrize("name", ROBOTS)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_fused_jacobians_match_reference(name, dtype):
    """rnea_jacobians (forward states computed per sample in C++, what inverse_dynamics_jacobians runs on
    CPU) equals the reference built from saved states, non-contiguous inputs included."""
    m0 = _model(name)
    for shape in SHAPES:
        n = int(np.prod(shape)) if shape else 1
        q, qd, qdd = (torch.tensor(x, dtype=dtype).reshape(tuple(shape) + (-1,))
                      for x in oracles.random_state(m0, n, seed=20 + len(shape)))
        m = m0.to(dtype)
        ba = torch.tensor([0.1, 0.2, 9.81, 0, 0, 0], dtype=dtype)
        bs = body_states(m, q, qd, qdd, ba.expand(tuple(shape) + (6,)))
        rt, rF = der.dynamics_jacobians(m, bs, dyn.body_forces(m, bs), qd)
        qdd_nc = torch.stack((qdd, -qdd), -1)[..., 0]  # same values, a non-contiguous (stride 2) view
        assert not qdd_nc.is_contiguous()
        dt, dF = cd.rnea_jacobians(m, q, qd, qdd_nc, ba)
        assert dt.shape == rt.shape and dF.shape == rF.shape
        _close(dt, rt, TOL[dtype])
        _close(dF, rF, TOL[dtype])


def test_jacobians_are_the_vjps(gen):
    """The full Jacobians contracted with a cotangent equal the O(n) VJP (two independent C++ paths)."""
    m, bs, fr, qd = _states(_model("talos"), (4,), torch.float64, seed=3)
    gt = torch.randn(4, m.nv, generator=gen, dtype=torch.float64)
    gF = torch.randn(4, 6, generator=gen, dtype=torch.float64)
    dt, dF = cd.dynamics_jacobians(m, bs, fr, qd)
    want = torch.einsum("bi,btij->btj", gt, dt) + torch.einsum("bi,btij->btj", gF, dF)
    got = torch.stack(cd.dynamics_vjp(m, bs, fr, qd, gt, gF), 1)
    _close(got, want, TOL[torch.float64])


def test_pinocchio_rnea_derivatives():
    """Direct oracle: C++ dtau/d(q, v, a) equal Pinocchio's computeRNEADerivatives (Talos, floating base)."""
    m, pm = oracles.load_pair("talos")
    pdata = pm.createData()
    q, qd, qdd = (torch.tensor(x) for x in oracles.random_state(m, 2, seed=5))
    ba = torch.zeros(2, 6, dtype=torch.float64)
    ba[:, 2] = 9.81
    bs = body_states(m, q, qd, qdd, ba)
    fr = dyn.body_forces(m, bs)
    dt, _ = cd.dynamics_jacobians(m, bs, fr, qd)
    P = oracles.v_perm(m, pm)
    for i in range(2):
        qp, vp, ap = oracles.to_pin(m, pm, q[i].numpy(), qd[i].numpy(), qdd[i].numpy())
        dq, dv, da = pin.computeRNEADerivatives(pm, pdata, qp, vp, ap)
        da = np.triu(da) + np.triu(da, 1).T
        for k, ref in enumerate((dq, dv, da)):
            _close(dt[i, k], torch.as_tensor(ref[np.ix_(P, P)]), TOL[torch.float64])


def test_non_contiguous_inputs(gen):
    m, bs, fr, qd = _states(_model("g1"), (3, 4), torch.float64, seed=7)
    # transposed batch dims: the same states, non-contiguous views
    tbs = type(bs)(*(x.transpose(0, 1) for x in bs))
    tfj, tqd = fr.fj.transpose(0, 1), qd.transpose(0, 1)
    assert not tbs.R.is_contiguous() and not tqd.is_contiguous()
    gt = torch.randn(m.nv, 4, 3, generator=gen, dtype=torch.float64).permute(1, 2, 0)
    tfr = dyn.Forces(None, tfj)
    for x, y in zip(cd.dynamics_vjp(m, tbs, tfr, tqd, gt, None), der.dynamics_vjp(m, tbs, tfr, tqd, gt, None)):
        _close(x, y, TOL[torch.float64])
    for x, y in zip(cd.dynamics_jacobians(m, tbs, tfr, tqd), der.dynamics_jacobians(m, tbs, tfr, tqd)):
        _close(x, y, TOL[torch.float64])
    cot = [torch.randn(x.shape[::-1], generator=gen, dtype=torch.float64).permute(*range(x.dim() - 1, -1, -1))
           for x in (tbs.R, tbs.p, tbs.v, tbs.a)]
    for x, y in zip(cd.fk_vjp(m, tbs, tqd, *cot), der.fk_vjp(m, tbs, tqd, *cot)):
        _close(x, y, TOL[torch.float64])


def test_threads_give_same_result(gen):
    m, bs, fr, qd = _states(_model("panda"), (37,), torch.float64, seed=2)
    gt = torch.randn(37, m.nv, generator=gen, dtype=torch.float64)
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        a = cd.dynamics_vjp(m, bs, fr, qd, gt, None)
        J1 = cd.dynamics_jacobians(m, bs, fr, qd)[0]
        torch.set_num_threads(2)
        b = cd.dynamics_vjp(m, bs, fr, qd, gt, None)
        J2 = cd.dynamics_jacobians(m, bs, fr, qd)[0]
    finally:
        torch.set_num_threads(old)
    for x, y in zip(a, b):
        assert torch.equal(x, y)
    assert torch.equal(J1, J2)


def test_bad_inputs_raise():
    m, bs, fr, qd = _states(_model("panda"), (2,), torch.float64)
    gt = torch.zeros(2, m.nv, dtype=torch.float64)
    with pytest.raises(ValueError, match="g_tau has shape"):
        cd.dynamics_vjp(m, bs, fr, qd, gt[:, :-1], None)
    with pytest.raises(ValueError, match="qd has shape"):
        cd.dynamics_jacobians(m, bs, fr, qd[:1])
    with pytest.raises(ValueError, match="dtype"):
        cd.dynamics_vjp(m, bs, fr, qd, gt.float(), None)
    with pytest.raises(ValueError, match="gv has shape"):
        cd.fk_vjp(m, bs, qd, bs.R, bs.p, bs.v[:, :-1], bs.a)
    with pytest.raises(ValueError, match="v of shape"):
        cd.state_jacobians(_model("talos"), bs, qd)
    with pytest.raises(TypeError, match="model must be"):
        cd.dynamics_jacobians("panda", bs, fr, qd)
    # the kernels check on their own too (C++ TORCH_CHECK -> RuntimeError naming the argument)
    ints, reals = cd.flat_model(m, torch.float64)
    with pytest.raises(RuntimeError, match="fj has shape"):
        torch.ops.torch_cmtm.dynamics_jacobians(ints, reals, bs.R, bs.p, bs.v, bs.vp, bs.ap, fr.fj[:, :2], qd)
    with pytest.raises(RuntimeError, match="model ints"):
        torch.ops.torch_cmtm.dynamics_vjp(ints[:-1], reals, bs.Rr, bs.pr, bs.v, bs.vp, bs.ap, fr.fj, qd, gt, None)


@pytest.mark.parametrize("name", ["talos", "spherical"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_coordinate_grad_matches_reference(name, dtype, gen):
    """The C++ tangent->coordinate cotangent map equals the torch one, small angles included."""
    from torch_cmtm import autograd as ag, backend
    m = _model(name).to(dtype)
    q = torch.tensor(oracles.random_state(m, 6, seed=5)[0], dtype=dtype)
    q[0] *= 1e-6  # the Taylor branch
    g = torch.randn(6, m.nv, generator=gen, dtype=torch.float64).to(dtype)
    out = cd.coordinate_grad(m, q, g)
    old = backend.get_backend()
    try:
        backend.set_backend("torch")
        ref = ag.tangent_to_coordinate_grad(m, q, g)
    finally:
        backend.set_backend(old)
    _close(out, ref, TOL[dtype])
