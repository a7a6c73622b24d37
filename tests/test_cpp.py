"""The C++ extension ``torch_cmtm._C`` against the pure-torch reference (and Pinocchio for torques).

Every C++ function must give the reference's numbers to 3e-13 (float64) / 1e-5 (float32) relative to
the output's magnitude, for any batch shape, non-contiguous inputs and thread count, and bad input must
raise a Python error. The extension must have loaded: a broken build cannot hide behind the fallback.
"""
from __future__ import annotations

import os

import numpy as np
import pytest
import torch

import torch_cmtm as tc
from torch_cmtm import _cpp
from torch_cmtm.algorithms import dynamics as dyn
from torch_cmtm.algorithms import kinematics as kin

from oracles import ROBOTS, erd_path, every_joint_model, load_pair, record, rel_error, to_pin
from oracles import random_state as random_state_np

torch.set_num_threads(1)

# relative to 1 + max |reference|; measured (`pytest tests/test_cpp.py --oracle-errors`, AVX2 build): float64
# 2.5e-15 (mass matrix; every other output <= 7.8e-16), float32 1.5e-6 (mass matrix; others <= 3.5e-7);
# Pinocchio's rnea 1.5e-16. float64 is set ~100x above; float32 stays at the 1e-5 it had (6x margin).
TOL = {torch.float64: 3e-13, torch.float32: 1e-5}
TOL_PIN = 3e-13
FORCED = os.environ.get("TORCH_CMTM_FORCE_TORCH", "0") not in ("", "0")


def test_extension_loaded():
    assert _cpp.load_error() is None, f"torch_cmtm._C failed to load: {_cpp.load_error()!r}"
    assert _cpp._C is not None
    assert _cpp.available() == (not FORCED)
    # the widest build torch says the CPU supports is the one taken (a broken build of it must not hide
    # behind a narrower one), and every build gives the same numbers (below)
    cap = torch.backends.cpu.get_cpu_capability()
    assert _cpp.variant() == {"AVX512": "avx512", "AVX2": "avx2"}.get(cap, "portable")


def test_every_kernel_is_a_custom_operator():
    """One binding mechanism: the kernels are torch.ops.torch_cmtm.* with schemas, the module has none."""
    for name in ("rnea", "external_wrench", "forward", "link_kinematics", "mass_matrix", "check_model",
                 "rnea_vjp", "link_vjp", "fk_vjp", "dynamics_vjp", "coordinate_grad", "rnea_jacobians",
                 "dynamics_jacobians", "state_jacobians", "aba", "aba_solve", "aba_jacobians", "mass_matrix_solve"):
        op = getattr(torch.ops.torch_cmtm, name)
        assert op.default._schema.name == f"torch_cmtm::{name}"
    assert not [k for k in vars(_cpp._C) if not k.startswith("__")]


def test_builds_agree():
    """The portable (scalar), AVX2 and AVX-512 (lanes) builds give the same numbers, each loaded in its own
    process with torch's reported capability overridden (ATEN_CPU_CAPABILITY)."""
    cap = torch.backends.cpu.get_cpu_capability()
    caps = {"AVX512": ["", "avx2", "default"], "AVX2": ["", "default"]}.get(cap)
    if caps is None:
        pytest.skip("only the portable build runs on this CPU")
    import subprocess
    import sys
    # the same Talos states in every process (saved by this one), results saved by the children
    m, _ = load_pair("talos")
    states = tuple(torch.tensor(x) for x in random_state_np(m, 21, seed=1))
    code = ("import sys, torch, torch_cmtm as tc; from torch_cmtm import _cpp; "
            "m = tc.load_urdf(sys.argv[2], floating_base=True); q, qd, qdd = torch.load(sys.argv[3]); "
            "x = q.clone().requires_grad_(); (tc.inverse_dynamics(m, x, qd, qdd) ** 2).sum().backward(); "
            "torch.save((_cpp.variant(), tc.inverse_dynamics(m, q, qd, qdd), x.grad, tc.mass_matrix(m, q), "
            "tc.forward_kinematics(m, q, qd, qdd).dv, tc.inverse_dynamics_jacobians(m, q, qd, qdd)[0], "
            "tc.forward_dynamics(m, q, qd, qdd * 10)), sys.argv[1])")
    import tempfile
    with tempfile.TemporaryDirectory() as d:
        inputs = os.path.join(d, "states.pt")
        torch.save(states, inputs)
        outs = []
        for c in caps:
            env = dict(os.environ, ATEN_CPU_CAPABILITY=c) if c else dict(os.environ)
            path = os.path.join(d, f"out{c}.pt")
            subprocess.run([sys.executable, "-c", code, path, erd_path(ROBOTS["talos"][0]), inputs], check=True,
                           env=env, cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
            outs.append(torch.load(path))
    want = {"": _cpp.variant(), "avx2": "avx2", "default": "portable"}
    assert [o[0] for o in outs] == [want[c] for c in caps]
    for o in outs[1:]:
        for a, b in zip(outs[0][1:], o[1:]):
            assert record(f"{outs[0][0]} vs {o[0]} build", rel_error(a, b, floor=1.0)) <= 1e-13


# ---- models -------------------------------------------------------------------------------------------

_MODELS = {}


def get_model(name, dtype=torch.float64):
    if name not in _MODELS:
        _MODELS[name] = every_joint_model() if name == "sph" else load_pair(name)[0]
    m = _MODELS[name]
    return m if dtype == torch.float64 else m.to(dtype=dtype)


def random_state(m, batch, dtype, seed=0, scale=1.0):
    g = torch.Generator().manual_seed(seed)
    r = lambda n: torch.randn(batch + (n,), generator=g, dtype=torch.float64).to(dtype)
    return r(m.nq) * scale, r(m.nv), r(m.nv), r(6)


# ---- the pure-torch reference ---------------------------------------------------------------------------

def ref_forward(m, q, qd, qdd, ba):
    bs = kin.body_states(m, q, qd, qdd, ba)
    return bs, dyn.body_forces(m, bs)


def ref_rnea(m, q, qd, qdd, ba):
    return dyn.torques_from(m, ref_forward(m, q, qd, qdd, ba)[1].fj)


def ref_wrench(m, q, qd, qdd, ba):
    bs, fr = ref_forward(m, q, qd, qdd, ba)
    return dyn.external_wrench_from(m, bs, fr.fj)


def ref_links(m, q, qd, qdd):
    return kin.link_states(m, kin.body_states(m, q, qd, qdd, torch.zeros_like(q[..., :1]).expand(q.shape[:-1] + (6,))))


def ref_mass(m, q):
    z = torch.zeros(q.shape[:-1] + (m.nv,), dtype=q.dtype)
    return dyn.mass_matrix_from(m, kin.body_states(m, q, z, z, torch.zeros(q.shape[:-1] + (6,), dtype=q.dtype)))


def assert_close(got, want, tol, what=""):
    assert got.shape == want.shape, f"{what}: shape {tuple(got.shape)} != {tuple(want.shape)}"
    assert got.dtype == want.dtype, f"{what}: dtype {got.dtype} != {want.dtype}"
    err = float((got - want).abs().max()) if want.numel() else 0.0
    scale = 1.0 + (float(want.abs().max()) if want.numel() else 0.0)
    record(f"C++ vs reference {what} [{str(want.dtype).split('.')[-1]}]", err / scale)
    assert err <= tol * scale, f"{what}: max error {err:.3g} > {tol:.1g} * {scale:.3g}"


def all_outputs(m, q, qd, qdd, ba, impl):
    """Every C++ function (impl = _cpp) or its reference (impl = None) on one input set."""
    if impl is None:
        bs, fr = ref_forward(m, q, qd, qdd, ba)
        return dict(states=tuple(bs), forces=tuple(fr), tau=ref_rnea(m, q, qd, qdd, ba),
                    F=ref_wrench(m, q, qd, qdd, ba), links=tuple(ref_links(m, q, qd, qdd)), H=ref_mass(m, q))
    bs, fr = _cpp.forward(m, q, qd, qdd, ba, True)
    bs0, fr0 = _cpp.forward(m, q, qd, qdd, ba, False)
    assert fr0 is None
    for x, y in zip(bs, bs0):
        assert torch.equal(x, y)
    return dict(states=tuple(bs), forces=tuple(fr), tau=_cpp.rnea(m, q, qd, qdd, ba),
                F=_cpp.external_wrench(m, q, qd, qdd, ba), links=tuple(_cpp.link_kinematics(m, q, qd, qdd)),
                H=_cpp.mass_matrix(m, q))


def compare(got, want, tol):
    for k in want:
        if isinstance(want[k], tuple):
            assert len(got[k]) == len(want[k])
            for i, (x, y) in enumerate(zip(got[k], want[k])):
                assert_close(x, y, tol, f"{k}[{i}]")
        else:
            assert_close(got[k], want[k], tol, k)


# ---- parity ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("name", ["panda", "talos", "sph"])
def test_parity_batched(name, dtype):
    m = get_model(name, dtype)
    q, qd, qdd, ba = random_state(m, (5,), dtype, seed=1)
    compare(all_outputs(m, q, qd, qdd, ba, _cpp), all_outputs(m, q, qd, qdd, ba, None), TOL[dtype])


@pytest.mark.parametrize("batch", [(), (3,), (2, 3)])
@pytest.mark.parametrize("name", ["talos", "sph"])
def test_batch_shapes(name, batch):
    m = get_model(name)
    q, qd, qdd, ba = random_state(m, batch, torch.float64, seed=2)
    got, want = all_outputs(m, q, qd, qdd, ba, _cpp), all_outputs(m, q, qd, qdd, ba, None)
    compare(got, want, TOL[torch.float64])
    assert got["tau"].shape == batch + (m.nv,) and got["H"].shape == batch + (m.nv, m.nv)
    assert got["states"][0].shape == batch + (m.nb, 3, 3) and got["links"][2].shape == batch + (len(m.link_names), 6)


def test_empty_batch():
    m = get_model("sph")
    q, qd, qdd, ba = random_state(m, (0,), torch.float64)
    assert _cpp.rnea(m, q, qd, qdd, ba).shape == (0, m.nv)
    assert _cpp.mass_matrix(m, q).shape == (0, m.nv, m.nv)
    assert _cpp.forward(m, q, qd, qdd, ba, True)[1].fj.shape == (0, m.nb, 6)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_small_angles(dtype):
    """Rotation vectors near zero take the Taylor branch of so3.exp in both implementations."""
    m = get_model("sph", dtype)
    q, qd, qdd, ba = random_state(m, (4,), dtype, seed=4, scale=1e-5)
    q[0] = 0
    compare(all_outputs(m, q, qd, qdd, ba, _cpp), all_outputs(m, q, qd, qdd, ba, None), TOL[dtype])


def test_non_unit_revolute_axis():
    """The general Rodrigues path (exp(q axis) with |axis| != 1) of joint_transform."""
    m = get_model("panda").to()
    m.axis = m.axis * 1.7
    m._cpp = None
    q, qd, qdd, ba = random_state(m, (3,), torch.float64, seed=5)
    bs, _ = _cpp.forward(m, q, qd, qdd, ba, False)
    for i, (x, y) in enumerate(zip(bs, kin.body_states(m, q, qd, qdd, ba))):
        assert_close(x, y, TOL[torch.float64], f"states[{i}]")


def test_base_acc_forms(gen):
    """(6,), an expanded (..., 6) view (gravity), and a per-sample (..., 6) base acceleration."""
    m = get_model("talos")
    q, qd, qdd, _ = random_state(m, (2, 3), torch.float64, seed=6)
    g = torch.tensor([0.0, 0.0, 9.81, 0.0, 0.0, 0.0], dtype=torch.float64)
    per = torch.randn(2, 3, 6, generator=gen, dtype=torch.float64)
    row = torch.randn(3, 6, generator=gen, dtype=torch.float64)  # broadcasts over the leading batch dim
    for ba in (g, g.expand(2, 3, 6), per, row):
        want = ref_rnea(m, q, qd, qdd, ba.expand(2, 3, 6))
        assert_close(_cpp.rnea(m, q, qd, qdd, ba), want, TOL[torch.float64], "tau")
        assert_close(_cpp.external_wrench(m, q, qd, qdd, ba), ref_wrench(m, q, qd, qdd, ba.expand(2, 3, 6)),
                     TOL[torch.float64], "F")


def test_non_contiguous_inputs():
    m = get_model("talos")
    g = torch.Generator().manual_seed(7)
    q = torch.randn(m.nq, 6, generator=g, dtype=torch.float64).T  # transposed view
    qd = torch.randn(12, m.nv, generator=g, dtype=torch.float64)[::2]  # strided rows
    qdd = torch.randn(6, 2 * m.nv, generator=g, dtype=torch.float64)[:, ::2]  # strided columns
    ba = torch.randn(6, 12, generator=g, dtype=torch.float64)[:, ::2]
    assert not (q.is_contiguous() or qd.is_contiguous() or qdd.is_contiguous() or ba.is_contiguous())
    qc, qdc, qddc, bac = (x.contiguous() for x in (q, qd, qdd, ba))
    compare(all_outputs(m, q, qd, qdd, ba, _cpp), all_outputs(m, qc, qdc, qddc, bac, None), TOL[torch.float64])


def assert_bitwise_across_threads(outputs):
    """``outputs()`` (a dict of tensors or tuples of tensors) is bitwise the same on 1 and 2 threads."""
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = outputs()
        torch.set_num_threads(2)
        two = outputs()
    finally:
        torch.set_num_threads(old)
    for k in one:
        xs = one[k] if isinstance(one[k], tuple) else (one[k],)
        ys = two[k] if isinstance(two[k], tuple) else (two[k],)
        for x, y in zip(xs, ys):
            assert torch.equal(x, y), k


def test_threads_identical():
    m = get_model("talos")
    q, qd, qdd, ba = random_state(m, (64,), torch.float64, seed=8)
    assert_bitwise_across_threads(lambda: all_outputs(m, q, qd, qdd, ba, _cpp))


def test_rnea_matches_pinocchio():
    """An oracle independent of the torch reference: Pinocchio's rnea on Talos (floating base)."""
    import pinocchio as pin

    m, pm = load_pair("talos")
    pd = pm.createData()
    q, qd, qdd, _ = random_state(m, (3,), torch.float64, seed=9, scale=0.5)
    ba = torch.tensor([0.0, 0.0, 9.81, 0, 0, 0], dtype=torch.float64)
    tau = _cpp.rnea(m, q, qd, qdd, ba).numpy()
    from oracles import v_perm
    P = v_perm(m, pm)
    for i in range(3):
        qp, vp, ap = to_pin(m, pm, q[i].numpy(), qd[i].numpy(), qdd[i].numpy())
        want = pin.rnea(pm, pd, qp, vp, ap)[P]
        assert record("C++ rnea vs pin.rnea", np.abs(tau[i] - want).max() / (1 + np.abs(want).max())) <= TOL_PIN
        H = _cpp.mass_matrix(m, q[i]).numpy()
        Hp = pin.crba(pm, pd, qp)
        Hp = np.triu(Hp) + np.triu(Hp, 1).T
        assert record("C++ crba vs pin.crba", np.abs(H - Hp[np.ix_(P, P)]).max() / (1 + np.abs(Hp).max())) <= TOL_PIN


# ---- bad input -----------------------------------------------------------------------------------------

def test_wrapper_errors():
    m = get_model("panda")
    q, qd, qdd, ba = random_state(m, (2,), torch.float64)
    with pytest.raises(ValueError, match="q has shape"):
        _cpp.rnea(m, q[:, :-1], qd, qdd, ba)
    with pytest.raises(ValueError, match="qd has shape"):
        _cpp.rnea(m, q, qd[:1], qdd, ba)
    with pytest.raises(ValueError, match="base_acc"):
        _cpp.rnea(m, q, qd, qdd, ba[:, :5])
    with pytest.raises(ValueError, match="broadcast"):
        _cpp.rnea(m, q, qd, qdd, torch.zeros(3, 6, dtype=torch.float64))
    with pytest.raises(RuntimeError, match="dtype"):
        _cpp.rnea(m, q.float(), qd.float(), qdd.float(), ba.float())  # float64 model
    with pytest.raises(TypeError, match="q must be a tensor"):
        _cpp.mass_matrix(m, q.tolist())
    with pytest.raises(RuntimeError, match="not differentiable"):
        _cpp.rnea(m, q.requires_grad_(), qd, qdd, ba)
    with torch.no_grad():  # fine without a graph to record
        _cpp.rnea(m, q, qd, qdd, ba)


def test_extension_checks():
    """The C++ layer validates on its own (TORCH_CHECK -> RuntimeError), before any pointer arithmetic."""
    m = get_model("panda")
    ints, reals = _cpp.packed(m)
    q, qd, qdd, ba = random_state(m, (2,), torch.float64)
    C = torch.ops.torch_cmtm
    nl = len(m.link_names)
    with pytest.raises(RuntimeError, match="q has shape"):
        C.rnea(ints, reals, q[:, :-1], qd, qdd, ba)
    with pytest.raises(RuntimeError, match="2-D"):
        C.mass_matrix(ints, reals, q[0])
    with pytest.raises(RuntimeError, match="qd has shape"):  # one state (nv,) for all three, or a batch
        C.rnea(ints, reals, q[0], qd, qdd, ba)
    tau1 = C.rnea(ints, reals, q[1], qd[1], qdd[1], ba[1])
    assert tau1.shape == (m.nv,) and torch.equal(tau1, C.rnea(ints, reals, q, qd, qdd, ba)[1])
    with pytest.raises(RuntimeError, match="qdd has shape"):
        C.rnea(ints, reals, q, qd, qdd[:1], ba)
    with pytest.raises(RuntimeError, match="qd has dtype"):
        C.forward(ints, reals, q, qd.float(), qdd, ba, True, m.nb)
    with pytest.raises(RuntimeError, match="bodies"):
        C.forward(ints, reals, q, qd, qdd, ba, True, m.nb + 1)
    with pytest.raises(RuntimeError, match="q must be float32 or float64"):
        C.mass_matrix(ints, reals, q.to(torch.int64))
    with pytest.raises(RuntimeError, match="base_acc has shape"):
        C.external_wrench(ints, reals, q, qd, qdd, ba[:1])
    with pytest.raises(RuntimeError, match="model reals have"):
        C.link_kinematics(ints, reals[:-1], q, qd, qdd, nl)
    with pytest.raises(RuntimeError, match="links"):
        C.link_kinematics(ints, reals, q, qd, qdd, nl + 1)
    for name in ("q", "qd", "qdd"):  # non-finite values: a ValueError from every kernel that takes a state
        x = dict(q=q.clone(), qd=qd.clone(), qdd=qdd.clone())
        x[name][1, 2] = float("nan") if name != "qd" else float("inf")
        with pytest.raises(ValueError, match="non-finite"):
            C.rnea(ints, reals, x["q"], x["qd"], x["qdd"], ba)
        with pytest.raises(ValueError, match="non-finite"):
            C.rnea_vjp(ints, reals, x["q"], x["qd"], x["qdd"], ba, qd, None)
        with pytest.raises(ValueError, match="non-finite"):
            C.link_kinematics(ints, reals, x["q"], x["qd"], x["qdd"], nl)
    bad = ints.clone()
    bad[3 + 2] = 5  # body 2's parent after itself
    with pytest.raises(RuntimeError, match="depth-first"):
        C.rnea(bad, reals, q, qd, qdd, ba)
    with pytest.raises(RuntimeError, match="depth-first"):
        C.check_model(bad, reals)
    bad = ints.clone()
    bad[3 + m.nb + 1] = 9  # unknown joint type
    with pytest.raises(RuntimeError, match="unknown joint type"):
        C.rnea(bad, reals, q, qd, qdd, ba)
    bad = ints.clone()
    bad[3 + 4 * m.nb] = m.nb  # a link on a body that does not exist
    with pytest.raises(RuntimeError, match="names body"):
        C.link_kinematics(bad, reals, q, qd, qdd, nl)
    with pytest.raises(RuntimeError, match="int64"):
        C.mass_matrix(ints.int(), reals, q)


def test_packing_flushes_subnormal_constants():
    """A float32 cast of tiny model values (Talos' inertias hold products of ~1e-44) is subnormal, and every
    multiplication by a subnormal costs a microcode assist (float32 Jacobians ran 1.5x slower): the packing
    stores zeros for them. float64 packings keep their (normal) values; results are unchanged."""
    tiny = torch.finfo(torch.float32).tiny
    sub = lambda t: bool(((t != 0) & (t.abs() < tiny)).any())
    talos32 = get_model("talos", torch.float32)
    assert sub(talos32.M) and not sub(_cpp.packed(talos32)[1])
    b = tc.ModelBuilder(name="tiny")
    b.add_link("base", mass=1.0, com=(0, 0, 0), inertia=np.eye(3) * 0.01)
    b.add_link("arm", mass=0.5, com=(0.1, 1e-40, 0), inertia=np.diag([0.01, 0.02, 0.03]) + 1e-41)
    b.add_joint("j", "revolute", "base", "arm", xyz=(0, 0, 0.1), axis=(0, 1, 0))
    m = b.build()
    r64 = _cpp.packed(m)[1]
    assert bool((r64.abs() == 1e-40).any()) or bool(((r64 != 0) & (r64.abs() < 1e-30)).any())
    m32 = m.to(dtype=torch.float32)
    assert sub(m32.M) and not sub(_cpp.packed(m32)[1])
    q, qd, qdd, _ = random_state(m, (9,), torch.float64, seed=2)
    tau64 = tc.inverse_dynamics(m, q, qd, qdd)
    tau32 = tc.inverse_dynamics(m32, q.float(), qd.float(), qdd.float())
    assert float((tau32.double() - tau64).abs().max()) <= 3e-6 * float(tau64.abs().max())


def test_model_cache_and_inertia_check():
    """One packing, cached in one place (model._cpp), shared by the forward and derivative kernels."""
    from torch_cmtm import _cpp_derivatives as cd
    from torch_cmtm.validation import model_for

    m = get_model("sph").to()
    assert m._cpp is None
    first = _cpp.packed(m)
    assert _cpp.packed(m) is first and m._cpp is first
    assert cd.flat_model(m, torch.float64) is first
    m32 = model_for(m, torch.float32, torch.device("cpu"))
    assert cd.flat_model(m, torch.float32) is m32._cpp and m32._cpp[1].dtype == torch.float32
    assert m.to()._cpp is None  # copies re-pack
    bad = m.to()
    bad.M = bad.M.clone()
    bad.M[1, 0, 1] += 0.5  # not a rigid-body inertia any more
    with pytest.raises(ValueError, match="rigid-body form"):
        _cpp.flat_model(bad)


def test_cpu_calls_take_the_cpp_path(monkeypatch):
    """Public functions on CPU tensors go through the C++ kernels, and their gradients through the
    analytic backward (C++ VJPs), never the pure-torch recursion: make every torch recursion raise
    (tests/fastpath.py) and call everything once, forward and backward."""
    if FORCED:
        pytest.skip("TORCH_CMTM_FORCE_TORCH is set")
    from torch_cmtm import backend
    from fastpath import forbid_torch_recursion

    m, _ = load_pair("talos")
    q, qd, qdd = (torch.randn(4, m.nv, dtype=torch.float64, generator=torch.Generator().manual_seed(k)) * 0.3
                  for k in range(3))  # nq = nv (free joint: [p, rotation vector])
    q[:, 2] += 1.0  # base above the ground: f_z != 0 for the ZMP
    assert backend.uses_cpp(q)
    forbid_torch_recursion(monkeypatch)
    # without gradients
    tc.inverse_dynamics(m, q, qd, qdd)
    tc.forward_kinematics(m, q, qd, qdd)
    tc.external_wrench(m, q, qd, qdd)
    tc.zmp(m, q, qd, qdd)
    tc.joint_forces(m, q, qd, qdd)
    tc.center_of_mass(m, q, qd, qdd)
    tc.bias_forces(m, q, qd)
    tc.mass_matrix(m, q)
    tc.inverse_dynamics_jacobians(m, q, qd, qdd)
    tc.external_wrench_jacobians(m, q, qd, qdd)
    tc.zmp_jacobians(m, q, qd, qdd)
    tc.link_state_jacobians(m, q, qd, qdd)
    tc.center_of_mass_jacobians(m, q, qd, qdd)
    tc.link_jacobian(m, q, m.link_names[-1])
    # with gradients w.r.t. every input (mass_matrix's dM/dq is left to autograd through the CRBA reference)
    ins = [x.clone().requires_grad_() for x in (q, qd, qdd)]
    fk = tc.forward_kinematics(m, *ins)
    fr = tc.joint_forces(m, *ins)
    c, cd, cdd = tc.center_of_mass(m, *ins)
    loss = (tc.inverse_dynamics(m, *ins).square().sum() + tc.external_wrench(m, *ins).square().sum()
            + tc.zmp(m, *ins).square().sum() + fk.p.sum() + fk.R.sum() + fk.twist.sum() + fk.acc.sum()
            + fr.f.square().sum() + fr.fj.square().sum() + (c + cd + cdd).sum()
            + tc.bias_forces(m, ins[0], ins[1]).sum() + tc.link_jacobian(m, ins[0], m.link_names[-1]).sum())
    loss.backward()
    for x in ins:
        assert x.grad is not None and torch.isfinite(x.grad).all()


def test_cost_terms_take_the_cpp_path(monkeypatch):
    """Every cost term (torch_cmtm.costs), forward and backward, on CPU tensors: no torch recursion."""
    if FORCED:
        pytest.skip("TORCH_CMTM_FORCE_TORCH is set")
    import trimesh
    from torch_cmtm import costs as C
    from fastpath import forbid_torch_recursion

    m, _ = load_pair("talos")
    g = torch.Generator().manual_seed(3)
    q = 0.2 * torch.randn(2, 5, m.nq, dtype=torch.float64, generator=g)
    qd, qdd, qddd = (0.3 * torch.randn(2, 5, m.nv, dtype=torch.float64, generator=g) for _ in range(3))
    q[..., 2] += 1.0  # base above the ground (ZMP defined)
    feet = [("left_sole_link", (0.0, 0.0, 0.0), 0.05), ("right_sole_link", (0.0, 0.0, 0.0), 0.05),
            ("arm_left_7_link", (0.0, 0.0, -0.1), 0.08), ("arm_right_7_link", (0.0, 0.0, -0.1), 0.08)]
    box = trimesh.creation.box((0.3, 0.3, 0.3))
    box.apply_translation((0.8, 0.0, 1.0))
    obstacles = [C.Sphere((0.5, 0.3, 1.0), 0.1), C.Capsule((0.4, -0.5, 0.0), (0.4, 0.5, 1.5), 0.05),
                 C.Box((-0.5, 0.0, 0.5), (0.1, 0.2, 0.3)), C.Mesh(box)]
    terms = [C.TorqueLimit(m, 50.0), C.JointPositionLimit(m), C.JointVelocityLimit(m, 1.0),
             C.ViaPoint(m, "arm_left_7_link", (0.0, 0.0, -0.1), 2, (0.3, 0.4, 1.0)),
             C.ObstacleDistance(m, feet, obstacles, margin=0.05),
             C.ObstacleDistance(m, feet, obstacles[:2], margin=0.05, backend="fcl"),
             C.SelfCollision(m, feet, min_distance=0.05),
             C.ZMPSupport(m, [(-0.1, -0.1), (0.1, -0.1), (0.1, 0.1), (-0.1, 0.1)]),
             C.WrenchLimit(m, [-100.0] * 6, [100.0] * 6), C.Smoothness(2), C.Smoothness(3)]
    forbid_torch_recursion(monkeypatch)
    ins = [x.clone().requires_grad_() for x in (q, qd, qdd, qddd)]
    ctx = C.Context(m, ins[0], ins[1], ins[2], qddd=ins[3])
    for t in terms:
        t.violation(ctx)
    loss = C.total_penalty(terms, ctx).sum() + C.max_violation(terms, ctx).sum()
    loss = loss + sum(t.residual(ctx).sum() for t in terms)
    loss.backward()
    for x in ins[:3]:
        assert x.grad is not None and torch.isfinite(x.grad).all()


# ---- batch lanes: every kernel, batch sizes around the lane width, threads ----------------------------

LANE_BATCHES = [0, 1, 3, 4, 7, 8, 9, 16, 17, 35]  # tails of every width (4 / 8 / 16 lanes) and empty


def lane_kernels(m, q, qd, qdd, ba, g):
    """The outputs of every C++ kernel that evaluates samples in lanes, flattened batch (N, ...)."""
    from torch_cmtm import _cpp_derivatives as cd
    from torch_cmtm.autograd import tangent_to_coordinate_grad

    bs, fr = _cpp.forward(m, q, qd, qdd, ba, True)
    L = len(m.link_names)
    links = _cpp.link_kinematics(m, q, qd, qdd)
    gq, gqd, gqdd = cd.rnea_vjp(m, q, qd, qdd, ba, g["tau"], g["F"])
    lq, lqd, lqdd = cd.link_vjp(m, q, qd, qdd, g["R"][..., :L, :, :], g["p"][..., :L, :], g["v"][..., :L, :],
                                g["a"][..., :L, :])
    dtau, dF = cd.rnea_jacobians(m, q, qd, qdd, ba)
    return dict(states=tuple(bs), forces=tuple(fr), tau=_cpp.rnea(m, q, qd, qdd, ba),
                F=_cpp.external_wrench(m, q, qd, qdd, ba), links=tuple(links), H=_cpp.mass_matrix(m, q),
                rnea_vjp=(tangent_to_coordinate_grad(m, q, gq), gqd, gqdd),
                rnea_vjp_coordinates=cd.rnea_vjp(m, q, qd, qdd, ba, g["tau"], g["F"], coordinates=True),
                coordinate_grad=cd.coordinate_grad(m, q, g["tau"]),
                link_vjp=(tangent_to_coordinate_grad(m, q, lq), lqd, lqdd), jac=(dtau, dF))


def lane_reference(m, q, qd, qdd, ba, g):
    """The same from the pure-torch reference; the VJPs by autograd through it (coordinates q)."""
    from torch_cmtm.algorithms import derivatives as der
    from torch_cmtm.autograd import tangent_to_coordinate_grad

    out = all_outputs(m, q, qd, qdd, ba, None)
    del out["links"]
    xs = [t.clone().requires_grad_(True) for t in (q, qd, qdd)]
    bs, fr = ref_forward(m, *xs, ba)
    tau, F = dyn.torques_from(m, fr.fj), dyn.external_wrench_from(m, bs, fr.fj)
    gs = torch.autograd.grad((tau * g["tau"]).sum() + (F * g["F"]).sum(), xs, allow_unused=True)
    out["rnea_vjp"] = tuple(torch.zeros_like(x) if y is None else y for x, y in zip(xs, gs))
    out["rnea_vjp_coordinates"] = out["rnea_vjp"]  # the map to coordinates inside the kernel
    with tc.use_backend("torch"):
        out["coordinate_grad"] = tangent_to_coordinate_grad(m, q, g["tau"])
    L = len(m.link_names)
    xs = [t.clone().requires_grad_(True) for t in (q, qd, qdd)]
    R, p, v, a = ref_links(m, *xs)
    out["links"] = tuple(t.detach() for t in (R, p, v, a))
    loss = sum((t * g[k][..., :L, :] if t.dim() == g[k].dim() else t * g[k][..., :L, :, :]).sum()
               for t, k in ((p, "p"), (v, "v"), (a, "a"))) + (R * g["R"][..., :L, :, :]).sum()
    gs = torch.autograd.grad(loss, xs, allow_unused=True)
    out["link_vjp"] = tuple(torch.zeros_like(x) if y is None else y for x, y in zip(xs, gs))
    bs, fr = ref_forward(m, q, qd, qdd, ba)
    out["jac"] = der.dynamics_jacobians(m, bs, fr, qd)
    return out


def lane_cotangents(m, N, dtype, seed):
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn((N,) + s, generator=g, dtype=torch.float64).to(dtype)
    L = len(m.link_names)
    return dict(tau=r(m.nv), F=r(6), R=r(L, 3, 3), p=r(L, 3), v=r(L, 6), a=r(L, 6))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("name", ["talos", "sph"])
def test_lanes_every_kernel_every_batch(name, dtype):
    """Every lane kernel against the torch reference (autograd for the VJPs) for batch sizes around every
    lane width, the empty batch included: float64 to 1e-13, float32 to the float32 tolerance."""
    m = get_model(name, dtype)
    tol = 1e-13 if dtype == torch.float64 else 3e-5
    for N in LANE_BATCHES:
        q, qd, qdd, ba = random_state(m, (N,), dtype, seed=N)
        g = lane_cotangents(m, N, dtype, N)
        compare(lane_kernels(m, q, qd, qdd, ba, g), lane_reference(m, q, qd, qdd, ba, g), tol)


def test_lanes_equal_the_scalar_path():
    """A sample computed in a block of lanes equals the same sample computed alone (the scalar path)."""
    m = get_model("sph")
    N = 35
    q, qd, qdd, ba = random_state(m, (N,), torch.float64, seed=11)
    g = lane_cotangents(m, N, torch.float64, 11)
    full = lane_kernels(m, q, qd, qdd, ba, g)
    for i in (0, 5, 16, 34):
        one = lane_kernels(m, q[i:i + 1], qd[i:i + 1], qdd[i:i + 1], ba[i:i + 1],
                           {k: v[i:i + 1] for k, v in g.items()})
        for k in one:
            xs = one[k] if isinstance(one[k], tuple) else (one[k],)
            ys = full[k] if isinstance(full[k], tuple) else (full[k],)
            for x, y in zip(xs, ys):
                if y.numel():
                    assert_close(x, y[i:i + 1], 1e-13, k)


def test_lanes_non_contiguous_and_shared_base_acc():
    """Strided inputs and the (6,) shared base acceleration through every lane kernel."""
    m = get_model("talos")
    N = 13
    g0 = torch.Generator().manual_seed(12)
    q = torch.randn(m.nq, N, generator=g0, dtype=torch.float64).T
    qd = torch.randn(2 * N, m.nv, generator=g0, dtype=torch.float64)[::2]
    qdd = torch.randn(N, 2 * m.nv, generator=g0, dtype=torch.float64)[:, ::2]
    ba = torch.tensor([0.1, -0.2, 9.81, 0.3, 0.0, -0.1], dtype=torch.float64)
    g = lane_cotangents(m, N, torch.float64, 12)
    g = {k: v.transpose(0, -1).contiguous().transpose(0, -1) for k, v in g.items()}  # non-contiguous too
    got = lane_kernels(m, q, qd, qdd, ba, g)
    want = lane_reference(m, *(x.contiguous() for x in (q, qd, qdd)), ba.expand(N, 6),
                          {k: v.contiguous() for k, v in g.items()})
    compare(got, want, 1e-13)


def test_lanes_threads_bitwise():
    """1 and 2 threads give bitwise equal results for every lane kernel (fixed blocks by absolute index)."""
    m = get_model("talos")
    N = 37
    q, qd, qdd, ba = random_state(m, (N,), torch.float64, seed=13)
    g = lane_cotangents(m, N, torch.float64, 13)
    assert_bitwise_across_threads(lambda: lane_kernels(m, q, qd, qdd, ba, g))


def test_lane_sincos_accuracy():
    """The vectorised sin/cos of the lane builds (revolute joints): a one-joint arm's relative rotation
    against libm's (float64) over a wide range of angles, including the large-argument fallback."""
    b = tc.ModelBuilder(name="one")
    b.add_link("base")
    b.add_link("l1", mass=1.0, com=(0.1, 0, 0), inertia=np.eye(3) * 0.01)
    b.add_joint("j", "revolute", "base", "l1", axis=(0, 0, 1))
    m = b.build()
    ang = torch.cat((torch.linspace(-7, 7, 4001, dtype=torch.float64), torch.tensor([0.0, -0.0, 1e3, -3e5, 2e7, 1e9],
                                                                                    dtype=torch.float64)))
    q = ang[:, None]
    z = torch.zeros_like(q)
    bs, _ = _cpp.forward(m, q, z, z, torch.zeros(6, dtype=torch.float64), False)
    Rr = bs.Rr[:, 1]
    err = max(float((Rr[:, 0, 0] - torch.cos(ang)).abs().max()), float((Rr[:, 1, 0] - torch.sin(ang)).abs().max()))
    assert err <= 4e-16


def test_jacobians_of_a_large_tree():
    """A tree whose block of lane outputs would not fit the L2 cache (nv = 110) takes the scalar path of
    rnea_jacobians: same numbers as the reference, in lanes-sized and odd batches."""
    from torch_cmtm import _cpp_derivatives as cd
    from torch_cmtm.algorithms import derivatives as der

    b = tc.ModelBuilder(name="chain110")
    b.add_link("l0", mass=1.0, com=(0, 0, 0.05), inertia=np.eye(3) * 0.01)
    for i in range(1, 111):
        b.add_link(f"l{i}", mass=0.5, com=(0.01, 0.0, 0.05), inertia=np.diag([0.01, 0.012, 0.005]))
        b.add_joint(f"j{i}", "revolute", f"l{i - 1}", f"l{i}", xyz=(0, 0.02, 0.1), axis=[(1, 0, 0), (0, 1, 0)][i % 2])
    m = b.build()
    q, qd, qdd, ba = random_state(m, (9,), torch.float64, seed=14)
    bs, fr = ref_forward(m, q, qd, qdd, ba)
    for got, want in zip(cd.rnea_jacobians(m, q, qd, qdd, ba), der.dynamics_jacobians(m, bs, fr, qd)):
        assert_close(got, want, 1e-12, "jacobians")


def test_forward_kinematics_gradient_through_the_link_kernels():
    """forward_kinematics with grad takes LinkKinematicsFn (C++ forward + link VJP kernel); gradcheck on a
    model with spherical, prismatic, revolute and free joints (rotation-vector coordinates) and every output."""
    from torch_cmtm import backend

    m = get_model("sph")
    q, qd, qdd, _ = random_state(m, (3,), torch.float64, seed=15, scale=0.7)
    xs = tuple(t.clone().requires_grad_(True) for t in (q, qd, qdd))
    assert backend.fused_dynamics_ok(*xs)
    fk = tc.forward_kinematics(m, *xs)
    assert type(fk.p.grad_fn).__name__.startswith("LinkKinematicsFn")
    f = lambda a, b, c: tuple(tc.forward_kinematics(m, a, b, c))
    assert torch.autograd.gradcheck(f, xs, eps=1e-6, atol=1e-7, rtol=1e-6)


# ---- forward dynamics and external wrenches on the lanes ---------------------------------------------

def lane_width(dtype) -> int:
    """Samples per SIMD step of the loaded build (csrc/lanes.h)."""
    return {"avx512": 64, "avx2": 32}.get(_cpp.variant(), 0) // torch.empty((), dtype=dtype).element_size() or 1


def fd_batches(dtype):
    W = lane_width(dtype)
    return sorted({0, 1, 3, max(W - 1, 0), W, W + 1, 2 * W + 1})


def fd_inputs(m, N, dtype, seed):
    """A state, joint forces tau, body wrenches f_ext and cotangents for the forward-dynamics kernels."""
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn((N,) + s, generator=g, dtype=torch.float64).to(dtype)
    q, qd, tau = r(m.nq) * 0.7, r(m.nv), r(m.nv) * 5
    ba = torch.tensor([0.0, 0.0, 9.81, 0.0, 0.0, 0.0], dtype=dtype) + r(6) * 0.1
    return dict(q=q, qd=qd, tau=tau, ba=ba, fe=r(m.nb, 6), x=r(m.nv), gt=r(m.nv), gF=r(6), qdd=r(m.nv))


def fd_kernels(m, x):
    """Every lane kernel that forward dynamics and external wrenches add, on one input set (N, ...)."""
    from torch_cmtm import _cpp_derivatives as cd
    from torch_cmtm.algorithms import forward_dynamics as fd

    thr = fd.pivot_thresholds(m)
    qdd, singular, fac = cd.aba(m, x["q"], x["qd"], x["tau"], x["ba"], thr, x["fe"], True)
    qdd0, _, fac0 = cd.aba(m, x["q"], x["qd"], x["tau"], x["ba"], thr, x["fe"], False)
    assert fac0 is None and torch.equal(qdd, qdd0) and not bool(singular.any())
    J, singular = cd.aba_jacobians(m, x["q"], x["qd"], x["tau"], x["ba"], thr, x["fe"])
    assert not bool(singular.any())
    vjp = cd.rnea_vjp(m, x["q"], x["qd"], x["qdd"], x["ba"], x["gt"], x["gF"], x["fe"])
    return dict(qdd=qdd, solve=cd.aba_solve(m, fac, x["x"]), J=J,
                tau=_cpp.rnea(m, x["q"], x["qd"], x["qdd"], x["ba"], x["fe"]),
                F=_cpp.external_wrench(m, x["q"], x["qd"], x["qdd"], x["ba"], x["fe"]),
                rnea_vjp=vjp, jac=cd.rnea_jacobians(m, x["q"], x["qd"], x["qdd"], x["ba"], x["fe"]), fac=(fac,))


def fd_reference(m, x):
    """The same from the pure-torch reference (autograd for the VJPs); for the solutions of M X = B (qdd,
    M^-1 x, the forward-dynamics Jacobians) the reference's M = dtau/dqdd and right-hand sides."""
    from torch_cmtm.algorithms import derivatives as der
    from torch_cmtm.algorithms import forward_dynamics as fd

    q, qd, tau, ba, fe = x["q"], x["qd"], x["tau"], x["ba"], x["fe"]
    qdd, _ = fd.aba(m, q, qd, tau, ba, fe)
    bs = kin.body_states(m, q, qd, qdd, ba)
    dtau = der.dynamics_jacobians(m, bs, dyn.body_forces(m, bs, fe), qd)[0]  # at the reference's qdd
    ins = [t.clone().requires_grad_(True) for t in (q, qd, x["qdd"], fe)]
    bs = kin.body_states(m, *ins[:3], ba)
    fj = dyn.body_forces(m, bs, ins[3]).fj
    tau_e, F_e = dyn.torques_from(m, fj), dyn.external_wrench_from(m, bs, fj)
    gs = torch.autograd.grad((tau_e * x["gt"]).sum() + (F_e * x["gF"]).sum(), ins, allow_unused=True)
    gs = [torch.zeros_like(t) if y is None else y for t, y in zip(ins, gs)]
    from torch_cmtm.autograd import coordinate_jacobian
    C = coordinate_jacobian(m, q)  # the kernels' q cotangent is in the tangent: g_q = C^T g_tangent
    g_tan = torch.linalg.solve(C.transpose(-1, -2), gs[0][..., None])[..., 0] if m.nv else gs[0]
    bs = kin.body_states(m, q, qd, x["qdd"], ba)
    b = dyn.torques_from(m, dyn.body_forces(m, kin.body_states(m, q, qd, torch.zeros_like(qd), ba), fe).fj)
    return dict(solutions=(dtau[..., 2, :, :], dtau[..., :2, :, :], tau - b, x["x"]), tau=tau_e.detach(),
                F=F_e.detach(),
                rnea_vjp=(g_tan,) + tuple(gs[1:]),
                jac=der.dynamics_jacobians(m, bs, dyn.body_forces(m, bs, fe), qd))


def _norm(X):
    """Infinity norm of each matrix (..., n, k) (max row sum), or of each vector (..., n) (max entry)."""
    if X.dim() >= 2 and X.shape[-1] == 0:
        return X.new_zeros(X.shape[:-1] if X.dim() == 1 else X.shape[:-2])
    return X.abs().sum(-1).amax(-1) if X.dim() >= 3 else X.abs().amax(-1)


def assert_solves(what, M, X, B, tol):
    """X solves M X = B: its normwise backward error |M X - B| / (|M| |X| + |B|) (infinity norms) is at
    most tol. The entries of a solution move by cond(M) eps with any rounding (Talos: cond(M) ~1e5), so two
    correct solvers differ there by far more than their backward errors, which stay at nv eps."""
    vec = X.dim() == M.dim() - 1
    MX = (M @ X[..., None])[..., 0] if vec else M @ X
    if X.numel() == 0:
        return
    nM = M.abs().sum(-1).amax(-1)
    err = _norm(MX - B) / (nM * _norm(X) + _norm(B) + 1e-300)
    worst = float(err.max())
    record(f"C++ {what} backward error [{str(M.dtype).split('.')[-1]}]", worst)
    assert worst <= tol, f"{what}: backward error {worst:.3g} > {tol:.1g}"


def assert_fd_solutions(got, ref, tol):
    """qdd (M qdd = tau - b(q, qd) with the external wrenches), M^-1 x and the three blocks of the
    forward-dynamics Jacobians J = [-M^-1 dtau_dq, -M^-1 dtau_dqd, M^-1], each by its backward error
    against the reference's M and right-hand sides."""
    M, dtau, rhs_qdd, x = ref
    assert_solves("qdd", M, got["qdd"], rhs_qdd, tol)
    assert_solves("M^-1 x", M, got["solve"], x, tol)
    eye = torch.eye(M.shape[-1], dtype=M.dtype).expand(M.shape)
    for k, B in enumerate((-dtau[..., 0, :, :], -dtau[..., 1, :, :], eye)):
        assert_solves(f"J[{k}]", M, got["J"][..., k, :, :], B, tol)


def nv0_model():
    """One free-standing rigid body welded to the world (nv = 0) with a fixed child: nb = 1."""
    b = tc.ModelBuilder(name="welded")
    b.add_link("a", mass=1.0, com=(0.0, 0.0, 0.1), inertia=np.eye(3) * 0.01)
    b.add_link("b", mass=0.5, com=(0.1, 0.0, 0.0), inertia=np.eye(3) * 0.002)
    b.add_joint("ab", "fixed", "a", "b", xyz=(0.0, 0.2, 0.3))
    return b.build()


def fd_model(name, dtype):
    return nv0_model().to(dtype=dtype) if name == "nv0" else get_model(name, dtype)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("name", ["talos", "sph", "nv0"])
def test_fd_lanes_every_batch(name, dtype):
    """aba, aba_solve, aba_jacobians and the f_ext paths of rnea, external_wrench, rnea_vjp, rnea_jacobians
    against the torch reference for batch sizes 0, 1, 3, W-1, W, W+1, 2W+1 (W: lanes of the loaded build);
    the every-joint-type model has a planar joint, nv0 has no moving joint."""
    m = fd_model(name, dtype)
    tol = 1e-13 if dtype == torch.float64 else 3e-5
    for N in fd_batches(dtype):
        x = fd_inputs(m, N, dtype, seed=100 + N)
        got, want = fd_kernels(m, x), fd_reference(m, x)
        assert_fd_solutions(got, want.pop("solutions"), tol)
        for k in ("qdd", "solve", "J", "fac"):
            del got[k]
        compare(got, want, tol)


def test_fd_lanes_equal_the_scalar_path():
    """A sample computed in a block of lanes equals the same sample computed alone (the one-sample path)."""
    m = get_model("sph")
    W = lane_width(torch.float64)
    N = 2 * W + 1
    x = fd_inputs(m, N, torch.float64, seed=17)
    full = fd_kernels(m, x)
    ref = fd_reference(m, x)["solutions"]
    for i in sorted({0, W - 1, W, N - 1}):
        one = fd_kernels(m, {k: (v[i:i + 1] if v.dim() > 1 else v) for k, v in x.items()})
        # the solves (qdd, M^-1 x, J): both backward-stable for the same M (entries differ by cond(M) eps)
        sample = tuple(r[i:i + 1] for r in ref)
        for got in (one, {k: v[i:i + 1] for k, v in full.items() if k in ("qdd", "solve", "J")}):
            assert_fd_solutions(got, sample, 1e-13)
        for k in one:
            if k in ("qdd", "solve", "J", "fac"):
                continue
            xs = one[k] if isinstance(one[k], tuple) else (one[k],)
            ys = full[k] if isinstance(full[k], tuple) else (full[k],)
            for a, b in zip(xs, ys):
                if b.numel():
                    assert_close(a, b[i:i + 1], 1e-13, k)


def test_fd_lanes_threads_bitwise():
    """1 and 2 threads give bitwise equal results for every forward-dynamics lane kernel."""
    m = get_model("talos")
    N = 4 * lane_width(torch.float64) + 3
    x = fd_inputs(m, N, torch.float64, seed=18)
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = fd_kernels(m, x)
        torch.set_num_threads(2)
        two = fd_kernels(m, x)
    finally:
        torch.set_num_threads(old)
    for k in one:
        xs = one[k] if isinstance(one[k], tuple) else (one[k],)
        ys = two[k] if isinstance(two[k], tuple) else (two[k],)
        for a, b in zip(xs, ys):
            assert torch.equal(a, b), k


def test_fd_lanes_singular_flag_is_per_lane():
    """A massless leaf in one lane of a block flags its joint and leaves the other lanes' qdd intact (the
    pivot is inverted as zero in that lane only): the other samples equal a batch without the bad one."""
    from torch_cmtm import _cpp_derivatives as cd
    from torch_cmtm.algorithms import forward_dynamics as fd

    b = tc.ModelBuilder(name="leaf")
    b.add_link("base")
    b.add_link("l1", mass=1.0, com=(0.1, 0, 0), inertia=np.eye(3) * 0.01)
    b.add_link("l2", mass=0.0, com=(0, 0, 0), inertia=np.zeros((3, 3)))
    b.add_joint("j1", "revolute", "base", "l1", axis=(0, 0, 1))
    b.add_joint("j2", "revolute", "l1", "l2", xyz=(0.2, 0, 0), axis=(0, 1, 0))
    m = b.build()
    W = lane_width(torch.float64)
    N = 2 * W + 1
    x = fd_inputs(m, N, torch.float64, seed=19)
    qdd, singular, _ = cd.aba(m, x["q"], x["qd"], x["tau"], x["ba"], fd.pivot_thresholds(m), None, False)
    assert singular.tolist() == [False, False, True]
    ref, _ = fd.aba(m, x["q"], x["qd"], x["tau"], x["ba"])
    assert_close(qdd, ref, 1e-13, "qdd with a singular leaf")
    assert torch.isfinite(qdd).all()


def test_fd_kernel_checks():
    """The forward-dynamics operators validate on their own: shapes, nb, and non-finite inputs (ValueError)."""
    from torch_cmtm.algorithms import forward_dynamics as fd

    m = get_model("sph")
    ints, reals = _cpp.packed(m)
    C = torch.ops.torch_cmtm
    x = fd_inputs(m, 5, torch.float64, seed=20)
    q, qd, tau, ba, fe = x["q"], x["qd"], x["tau"], x["ba"], x["fe"]
    thr = fd.pivot_thresholds(m)
    qdd, _, fac = C.aba(ints, reals, q, qd, tau, ba, thr, m.nb, fe, True)
    one = C.aba(ints, reals, q[2], qd[2], tau[2], ba[2], thr, m.nb, fe[2])[0]  # one state (nv,)
    assert one.shape == (m.nv,) and torch.equal(one, qdd[2]) if lane_width(torch.float64) == 1 else True
    tau1 = C.rnea(ints, reals, q[2], qd[2], qdd[2], ba[2], fe[2])
    assert tau1.shape == (m.nv,)
    with pytest.raises(RuntimeError, match="bodies"):
        C.aba(ints, reals, q, qd, tau, ba, thr, m.nb + 1)
    with pytest.raises(RuntimeError, match="f_ext has shape"):
        C.aba(ints, reals, q, qd, tau, ba, thr, m.nb, fe[:, :-1])
    with pytest.raises(RuntimeError, match="f_ext has shape"):
        C.rnea(ints, reals, q[2], qd[2], qdd[2], ba[2], fe)
    with pytest.raises(RuntimeError, match="f_ext has dtype"):
        C.rnea(ints, reals, q, qd, qdd, ba, fe.float())
    with pytest.raises(RuntimeError, match="pivot_min"):
        C.aba_jacobians(ints, reals, q, qd, tau, ba, thr[:-1], m.nb)
    with pytest.raises(RuntimeError, match="factors"):
        C.aba_solve(ints, reals, fac[:, :-1], x["x"])
    for name in ("q", "qd", "tau", "fe"):
        y = {k: v.clone() for k, v in x.items()}
        y[name].view(-1)[7] = float("nan") if name != "qd" else float("inf")
        with pytest.raises(ValueError, match="non-finite"):
            C.aba(ints, reals, y["q"], y["qd"], y["tau"], ba, thr, m.nb, y["fe"])
        with pytest.raises(ValueError, match="non-finite"):
            C.aba_jacobians(ints, reals, y["q"], y["qd"], y["tau"], ba, thr, m.nb, y["fe"])
    y = x["fe"].clone()
    y[1, 2, 3] = float("nan")
    for op in (C.rnea, C.external_wrench):
        with pytest.raises(ValueError, match="non-finite"):
            op(ints, reals, q, qd, qdd, ba, y)
    with pytest.raises(ValueError, match="non-finite"):
        C.rnea_vjp(ints, reals, q, qd, qdd, ba, qd, None, y)
    with pytest.raises(ValueError, match="non-finite"):
        C.rnea_jacobians(ints, reals, q, qd, qdd, ba, y)
    bad = x["x"].clone()
    bad[0, 0] = float("inf")
    with pytest.raises(ValueError, match="non-finite"):
        C.aba_solve(ints, reals, fac, bad)
