"""The C++ extension ``torch_cmtm._C`` against the pure-torch reference (and Pinocchio for torques).

Every C++ function must give the reference's numbers to 1e-12 (float64) / ~1e-5 (float32) relative to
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

from oracles import load_pair, to_pin

torch.set_num_threads(1)

TOL = {torch.float64: 1e-12, torch.float32: 1e-5}
FORCED = os.environ.get("TORCH_CMTM_FORCE_TORCH", "0") not in ("", "0")


def test_extension_loaded():
    assert _cpp.load_error() is None, f"torch_cmtm._C failed to load: {_cpp.load_error()!r}"
    assert _cpp._C is not None
    assert _cpp.available() == (not FORCED)
    # the AVX2 + FMA build is the one taken where torch says the CPU supports it (a broken build of it
    # must not hide behind the portable one), and both builds give the same numbers
    capable = torch.backends.cpu.get_cpu_capability() in ("AVX2", "AVX512")
    assert _cpp.variant() == ("avx2" if capable else "portable")


def test_portable_and_avx2_builds_agree():
    if _cpp.variant() != "avx2":
        pytest.skip("the AVX2 build is not used on this CPU")
    import subprocess
    import sys
    code = ("import torch, sys; sys.path.insert(0, 'tests'); import torch_cmtm as tc; "
            "from torch_cmtm import _cpp; from oracles import load_pair, random_state; "
            "m, _ = load_pair('talos'); q, qd, qdd = (torch.tensor(x) for x in random_state(m, 8, seed=1)); "
            "torch.save((_cpp.variant(), tc.inverse_dynamics(m, q, qd, qdd), "
            "tc.inverse_dynamics_jacobians(m, q, qd, qdd)[0]), sys.argv[1])")
    import tempfile
    with tempfile.TemporaryDirectory() as d:
        outs = []
        for cap in ("", "default"):
            env = dict(os.environ, ATEN_CPU_CAPABILITY=cap) if cap else dict(os.environ)
            path = os.path.join(d, f"out{cap}.pt")
            subprocess.run([sys.executable, "-c", code, path], check=True, env=env,
                           cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
            outs.append(torch.load(path))
    assert [o[0] for o in outs] == ["avx2", "portable"]
    for a, b in zip(outs[0][1:], outs[1][1:]):
        assert torch.allclose(a, b, rtol=1e-12, atol=1e-9)


# ---- models -------------------------------------------------------------------------------------------

def spherical_model(dtype=torch.float64):
    """Floating base, spherical, revolute and prismatic joints, a fixed child (merged) and a branch."""
    b = tc.ModelBuilder(name="sph")
    rng = np.random.default_rng(3)
    for i in range(7):
        A = rng.normal(size=(3, 3))
        b.add_link(f"l{i}", mass=1.0 + i, com=rng.normal(size=3) * 0.1, inertia=A @ A.T * 0.01 + np.eye(3) * 0.01)
    b.add_link("tip", mass=0.3, com=(0.0, 0.0, 0.05), inertia=np.eye(3) * 1e-3)
    c, s = np.cos(0.3), np.sin(0.3)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    b.add_joint("s1", "spherical", "l0", "l1", xyz=(0, 0, 0.2), rot=rot)
    b.add_joint("r2", "revolute", "l1", "l2", xyz=(0.1, 0, 0.2), axis=(0, 1, 1))
    b.add_joint("s3", "spherical", "l2", "l3", xyz=(0, 0.1, 0.2))
    b.add_joint("p4", "prismatic", "l3", "l4", xyz=(0, 0, 0.1), axis=(1, 0, 1), rot=rot.T)
    b.add_joint("f5", "fixed", "l4", "tip", xyz=(0, 0, 0.1), rot=rot)
    b.add_joint("r5", "revolute", "l0", "l5", xyz=(0, 0.3, 0), axis=(1, 0, 0))
    b.add_joint("s6", "spherical", "l5", "l6", xyz=(0, 0.2, 0))
    return b.build(floating_base=True, dtype=dtype)


_MODELS = {}


def get_model(name, dtype=torch.float64):
    if name not in _MODELS:
        _MODELS[name] = spherical_model() if name == "sph" else load_pair(name)[0]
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
        assert_close(x, y, 1e-12, f"states[{i}]")


def test_base_acc_forms():
    """(6,), an expanded (..., 6) view (gravity), and a per-sample (..., 6) base acceleration."""
    m = get_model("talos")
    q, qd, qdd, _ = random_state(m, (2, 3), torch.float64, seed=6)
    g = torch.tensor([0.0, 0.0, 9.81, 0.0, 0.0, 0.0], dtype=torch.float64)
    per = torch.randn(2, 3, 6, dtype=torch.float64)
    row = torch.randn(3, 6, dtype=torch.float64)  # broadcasts over the leading batch dim
    for ba in (g, g.expand(2, 3, 6), per, row):
        want = ref_rnea(m, q, qd, qdd, ba.expand(2, 3, 6))
        assert_close(_cpp.rnea(m, q, qd, qdd, ba), want, 1e-12, "tau")
        assert_close(_cpp.external_wrench(m, q, qd, qdd, ba), ref_wrench(m, q, qd, qdd, ba.expand(2, 3, 6)),
                     1e-12, "F")


def test_non_contiguous_inputs():
    m = get_model("talos")
    g = torch.Generator().manual_seed(7)
    q = torch.randn(m.nq, 6, generator=g, dtype=torch.float64).T  # transposed view
    qd = torch.randn(12, m.nv, generator=g, dtype=torch.float64)[::2]  # strided rows
    qdd = torch.randn(6, 2 * m.nv, generator=g, dtype=torch.float64)[:, ::2]  # strided columns
    ba = torch.randn(6, 12, generator=g, dtype=torch.float64)[:, ::2]
    assert not (q.is_contiguous() or qd.is_contiguous() or qdd.is_contiguous() or ba.is_contiguous())
    qc, qdc, qddc, bac = (x.contiguous() for x in (q, qd, qdd, ba))
    compare(all_outputs(m, q, qd, qdd, ba, _cpp), all_outputs(m, qc, qdc, qddc, bac, None), 1e-12)


def test_threads_identical():
    m = get_model("talos")
    q, qd, qdd, ba = random_state(m, (64,), torch.float64, seed=8)
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = all_outputs(m, q, qd, qdd, ba, _cpp)
        torch.set_num_threads(2)
        two = all_outputs(m, q, qd, qdd, ba, _cpp)
    finally:
        torch.set_num_threads(old)
    for k in one:
        xs = one[k] if isinstance(one[k], tuple) else (one[k],)
        ys = two[k] if isinstance(two[k], tuple) else (two[k],)
        for x, y in zip(xs, ys):
            assert torch.equal(x, y), k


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
        assert np.abs(tau[i] - want).max() <= 1e-10 * (1 + np.abs(want).max())
        H = _cpp.mass_matrix(m, q[i]).numpy()
        Hp = pin.crba(pm, pd, qp)
        Hp = np.triu(Hp) + np.triu(Hp, 1).T
        assert np.abs(H - Hp[np.ix_(P, P)]).max() <= 1e-10 * (1 + np.abs(Hp).max())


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
    ints, reals = _cpp.flat_model(m)
    q, qd, qdd, ba = random_state(m, (2,), torch.float64)
    C = _cpp._C
    with pytest.raises(RuntimeError, match="q has shape"):
        C.rnea(ints, reals, q[:, :-1], qd, qdd, ba)
    with pytest.raises(RuntimeError, match="2-D"):
        C.rnea(ints, reals, q[0], qd, qdd, ba)
    with pytest.raises(RuntimeError, match="qdd has shape"):
        C.rnea(ints, reals, q, qd, qdd[:1], ba)
    with pytest.raises(RuntimeError, match="qd has dtype"):
        C.forward(ints, reals, q, qd.float(), qdd, ba, True)
    with pytest.raises(RuntimeError, match="q must be float32 or float64"):
        C.mass_matrix(ints, reals, q.to(torch.int64))
    with pytest.raises(RuntimeError, match="base_acc has shape"):
        C.external_wrench(ints, reals, q, qd, qdd, ba[:1])
    with pytest.raises(RuntimeError, match="model reals have"):
        C.link_kinematics(ints, reals[:-1], q, qd, qdd)
    bad = ints.clone()
    bad[3 + 2] = 5  # body 2's parent after itself
    with pytest.raises(RuntimeError, match="depth-first"):
        C.rnea(bad, reals, q, qd, qdd, ba)
    bad = ints.clone()
    bad[3 + m.nb + 1] = 9  # unknown joint type
    with pytest.raises(RuntimeError, match="unknown joint type"):
        C.rnea(bad, reals, q, qd, qdd, ba)
    bad = ints.clone()
    bad[3 + 4 * m.nb] = m.nb  # a link on a body that does not exist
    with pytest.raises(RuntimeError, match="names body"):
        C.link_kinematics(bad, reals, q, qd, qdd)
    with pytest.raises(RuntimeError, match="int64"):
        C.mass_matrix(ints.int(), reals, q)


def test_model_cache_and_inertia_check():
    m = get_model("sph").to()
    assert m._cpp is None
    first = _cpp.flat_model(m)
    assert _cpp.flat_model(m) is first and m._cpp is first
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
