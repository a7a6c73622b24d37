"""Regressors (joint torques, external wrench) and gradients w.r.t. the inertial parameters.

Oracles: our own inverse dynamics / external wrench (tau == Y phi, F_ex == Y_ex phi to 1e-12 relative),
Pinocchio's ``computeJointTorqueRegressor`` (columns matched by joint name through ``body_joint_names``),
the pure-torch reference and the autograd twin, ``torch.autograd.gradcheck`` (float64).
"""
from __future__ import annotations

import os

import numpy as np
import pytest
import torch

import torch_cmtm as tc
import oracles as O
from mjcf_gen import random_mjcf_tree
from torch_cmtm.algorithms import regressor as R

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ARM = os.path.join(ROOT, "models", "spherical_arm.xml")
RTOL = 1e-12


def rel_err(a, b) -> float:
    a, b = torch.as_tensor(a).detach().double(), torch.as_tensor(b).detach().double()
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-300))


def _states(model, n, seed):
    return tuple(torch.as_tensor(x) for x in O.random_state(model, n, seed=seed))


def _models():
    out = {name: O.load_pair(name)[0] for name in ("panda", "talos", "g1")}
    out["spherical_arm"] = tc.load_mjcf(ARM)
    for seed, n, fl, types in [(1, 8, False, ("ball", "hinge", "slide")), (2, 7, True, ("ball", "hinge", "slide")),
                               (3, 6, False, ("slide",)), (4, 6, True, ("ball",))]:
        out[f"tree{seed}"] = tc.load_mjcf(random_mjcf_tree(seed, n, types, floating=fl))
    return out


MODELS = _models()
NAMES = list(MODELS)


@pytest.fixture(params=NAMES)
def model(request):
    return MODELS[request.param]


@pytest.mark.parametrize("backend", ["auto", "torch"])
def test_regressor_times_parameters_is_dynamics(model, backend):
    """tau == Y phi and F_ex == Y_ex phi to 1e-12 (C++ kernel and torch reference)."""
    old = tc.get_backend()
    tc.set_backend(backend)
    try:
        q, qd, qdd = _states(model, 12, seed=11)
        phi = tc.inertial_parameters(model)
        Y = tc.joint_torque_regressor(model, q, qd, qdd)
        Yex = tc.external_wrench_regressor(model, q, qd, qdd)
        assert Y.shape == (12, model.nv, model.nb, 10) and Yex.shape == (12, 6, model.nb, 10)
        assert rel_err(torch.einsum("...vbk,bk->...v", Y, phi), tc.inverse_dynamics(model, q, qd, qdd)) < RTOL
        assert rel_err(torch.einsum("...sbk,bk->...s", Yex, phi), tc.external_wrench(model, q, qd, qdd)) < RTOL
        g = torch.tensor([0.3, -1.0, -7.0], dtype=torch.float64)
        Yg = tc.joint_torque_regressor(model, q, qd, qdd, gravity=g)
        tau_g = tc.inverse_dynamics(model, q, qd, qdd, gravity=g)
        assert rel_err(torch.einsum("...vbk,bk->...v", Yg, phi), tau_g) < RTOL
    finally:
        tc.set_backend(old)


def test_cpp_kernel_equals_torch_reference(model):
    if not tc._cpp_regressor.available():
        pytest.skip("C++ regressor kernels not built")
    q, qd, qdd = _states(model, 5, seed=12)
    for fn in (tc.joint_torque_regressor, tc.external_wrench_regressor):
        Yc = fn(model, q, qd, qdd)
        with tc.backend.gradient_mode("analytic"):
            old = tc.get_backend()
            tc.set_backend("torch")
            try:
                Yt = fn(model, q, qd, qdd)
            finally:
                tc.set_backend(old)
        assert rel_err(Yc, Yt) < 1e-14


def test_float32_and_batch_shapes(model):
    q, qd, qdd = _states(model, 6, seed=13)
    Y = tc.joint_torque_regressor(model, q.reshape(2, 3, -1), qd.reshape(2, 3, -1), qdd.reshape(2, 3, -1))
    assert Y.shape == (2, 3, model.nv, model.nb, 10)
    assert rel_err(Y.reshape(6, model.nv, model.nb, 10), tc.joint_torque_regressor(model, q, qd, qdd)) < 1e-15
    Y32 = tc.joint_torque_regressor(model, q.float(), qd.float(), qdd.float())
    assert Y32.dtype == torch.float32 and rel_err(Y32, Y.reshape(Y32.shape)) < 1e-5


def test_fixed_base_body0_columns_are_zero():
    m = MODELS["panda"]
    q, qd, qdd = _states(m, 4, seed=14)
    Y = tc.joint_torque_regressor(m, q, qd, qdd)
    assert float(Y[..., 0, :].abs().max()) == 0.0
    assert float(tc.external_wrench_regressor(m, q, qd, qdd)[..., 0, :].abs().max()) > 0  # the base's weight


def test_floating_base_rows_are_base_wrench():
    m = MODELS["talos"]
    q, qd, qdd = _states(m, 4, seed=15)
    Y = tc.joint_torque_regressor(m, q, qd, qdd)
    Yex = tc.external_wrench_regressor(m, q, qd, qdd)
    # F_ex = A_base^-T (base wrench in the base frame), column by column
    fk = tc.forward_kinematics(m, q)
    Rb, pb = fk.R[:, m.link(m.root_link)], fk.p[:, m.link(m.root_link)]
    cols = Y[:, :6].flatten(-2).transpose(-1, -2)  # (n, ncol, 6)
    moved = tc.spatial.transform_force(Rb[:, None], pb[:, None], cols).transpose(-1, -2)
    assert rel_err(moved, Yex.flatten(-2)) < RTOL


@pytest.mark.parametrize("name", ["panda", "talos", "g1"])
def test_against_pinocchio(name):
    import pinocchio as pin
    m, pm = O.load_pair(name)
    pd = pm.createData()
    P = O.v_perm(m, pm)
    q, qd, qdd = O.random_state(m, 8, seed=16)
    Y = tc.joint_torque_regressor(m, *(torch.as_tensor(x) for x in (q, qd, qdd))).numpy()
    assert m.body_names[0] == m.root_link
    for i in range(8):
        Yp = pin.computeJointTorqueRegressor(pm, pd, *O.to_pin(m, pm, q[i], qd[i], qdd[i]))[P]
        ours = np.zeros((m.nv, pm.njoints - 1, 10))
        for b in range(m.nb):
            jn = m.body_joint_names[b]
            if jn is None:  # a fixed base's root link: Pinocchio's universe, no columns
                assert np.abs(Y[i][:, b]).max() == 0
                continue
            j = pm.getJointId(jn)
            # the body frame is the joint frame: the child link of the joint, as Pinocchio's
            assert pm.frames[pm.getFrameId(m.body_names[b])].parentJoint == j
            ours[:, j - 1] = Y[i][:, b]
        assert rel_err(torch.as_tensor(ours.reshape(m.nv, -1)), torch.as_tensor(Yp)) < RTOL


# ---- gradients w.r.t. (q, qd, qdd) ---------------------------------------------------------------------

@pytest.mark.parametrize("name", ["tree1", "tree2", "spherical_arm"])
@pytest.mark.parametrize("kind", ["torque", "wrench"])
def test_regressor_gradcheck(name, kind):
    m = MODELS[name]
    q, qd, qdd = _states(m, 2, seed=17)
    fn = tc.joint_torque_regressor if kind == "torque" else tc.external_wrench_regressor
    x = [t.clone().requires_grad_() for t in (q, qd, qdd)]
    assert O.scaled_gradcheck(lambda a, b, c: fn(m, a, b, c), x)


@pytest.mark.parametrize("name", ["talos", "tree2", "spherical_arm"])
@pytest.mark.parametrize("kind", ["torque", "wrench"])
@pytest.mark.parametrize("backend", ["auto", "torch"])
def test_regressor_backward_equals_twin(name, kind, backend):
    """The analytic backward (closed form + kinematics VJP; C++ kernel or torch reference) equals autograd
    through the recursion."""
    m = MODELS[name]
    q, qd, qdd = _states(m, 3, seed=18)
    fn = tc.joint_torque_regressor if kind == "torque" else tc.external_wrench_regressor
    G = torch.randn(fn(m, q, qd, qdd).shape, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    grads = {}
    old = tc.get_backend()
    tc.set_backend(backend)
    try:
        for mode in ("analytic", "autograd"):
            x = [t.clone().requires_grad_() for t in (q, qd, qdd)]
            with tc.gradient_mode(mode):
                (fn(m, *x) * G).sum().backward()
            grads[mode] = [t.grad for t in x]
        x32 = [t.float().requires_grad_() for t in (q, qd, qdd)]
        (fn(m, *x32) * G.float()).sum().backward()
    finally:
        tc.set_backend(old)
    for a, b, c in zip(grads["analytic"], grads["autograd"], x32):
        assert rel_err(a, b) < 1e-12
        assert rel_err(c.grad, b) < 1e-4


def test_regressor_vjp_equals_autograd_of_closed_form():
    m = MODELS["g1"]
    q, qd, qdd = _states(m, 3, seed=19)
    from torch_cmtm.algorithms.kinematics import body_states
    from torch_cmtm.validation import gravity_acc
    bs = body_states(m, q, qd, qdd, gravity_acc(m, None, q))
    for kind in R.KINDS:
        st = [t.clone().requires_grad_() for t in (bs.R, bs.p, bs.v, bs.a)]
        Y = R.regressor_from_states(m, bs._replace(R=st[0], p=st[1], v=st[2], a=st[3]), kind)
        G = torch.randn_like(Y)
        ref = torch.autograd.grad((Y * G).sum(), st)
        for a, b in zip(R.regressor_vjp(m, bs, G, kind), ref):
            assert rel_err(a, b) < 1e-13


def test_jacrev_and_vmap():
    m = MODELS["tree2"]
    q, qd, qdd = _states(m, 2, seed=20)
    J = torch.func.jacrev(lambda x: tc.joint_torque_regressor(m, x, qd[0], qdd[0]))(q[0])
    with tc.gradient_mode("autograd"):
        Jt = torch.func.jacrev(lambda x: tc.joint_torque_regressor(m, x, qd[0], qdd[0]))(q[0])
    assert rel_err(J, Jt) < 1e-12


# ---- parameters and gradients w.r.t. them ---------------------------------------------------------------

def test_parameters_round_trip(model):
    phi = tc.inertial_parameters(model)
    assert phi.shape == (model.nb, 10)
    assert rel_err(R.inertia_from_parameters(phi), model.M) < 1e-15
    m2 = model.with_inertial_parameters(phi)
    assert m2 is not model and m2.body_names == model.body_names and rel_err(m2.M, model.M) < 1e-15
    q, qd, qdd = _states(model, 3, seed=21)
    assert rel_err(tc.inverse_dynamics(m2, q, qd, qdd), tc.inverse_dynamics(model, q, qd, qdd)) < 1e-15


def test_with_inertial_parameters_leaves_the_model_alone():
    m = MODELS["panda"]
    M0 = m.M.clone()
    q, qd, qdd = _states(m, 3, seed=22)
    tau0 = tc.inverse_dynamics(m, q, qd, qdd)
    phi = tc.inertial_parameters(m) * 1.5
    m2 = m.with_inertial_parameters(phi)
    assert torch.equal(m.M, M0)
    assert rel_err(tc.inverse_dynamics(m2, q, qd, qdd), 1.5 * tau0) < 1e-13  # dynamics linear in phi
    assert rel_err(tc.inverse_dynamics(m, q, qd, qdd), tau0) == 0.0
    assert rel_err(tc.mass_matrix(m2, q), 1.5 * tc.mass_matrix(m, q)) < 1e-13
    m32 = m2.to(torch.float32)  # caches follow the model
    assert rel_err(tc.inverse_dynamics(m32, q.float(), qd.float(), qdd.float()), 1.5 * tau0) < 1e-5


def test_with_inertial_parameters_bad_input():
    m = MODELS["panda"]
    phi = tc.inertial_parameters(m)
    with pytest.raises(ValueError, match=r"shape \(9, 10\).*\(nb, 10\) = \(10, 10\)"):
        m.with_inertial_parameters(phi[1:])
    with pytest.raises(TypeError, match="floating-point"):
        m.with_inertial_parameters(phi.long())
    bad = phi.clone()
    bad[3, 4] = float("nan")
    with pytest.raises(ValueError, match="non-finite.*panda_link3"):
        m.with_inertial_parameters(bad)
    with pytest.raises(TypeError, match="tensor"):
        m.with_inertial_parameters("heavy")


def test_physical_consistency_names_the_body():
    m = MODELS["panda"]
    assert tc.physical_consistency(m).problems == []
    phi = tc.inertial_parameters(m).clone()
    phi[2, 0] = -1.0
    phi[4, 4:] = torch.tensor([0.1, 0, 0.1, 0, 0, 0.5])  # I_zz > I_xx + I_yy about the origin and the CoM
    phi[5, 1:] = torch.tensor([0, 0, 0, -0.1, 0, 0.1, 0, 0, 0.1])  # not positive definite
    c = tc.physical_consistency(phi, m.body_names)
    assert c.consistent.tolist() == [True, True, False, True, False, False, True, True, True, True]
    assert any(p.startswith("panda_link2: mass -1") for p in c.problems)
    assert any(p.startswith("panda_link4: triangle inequality violated") for p in c.problems)
    assert any(p.startswith("panda_link5: inertia about the CoM is not positive definite") for p in c.problems)
    with pytest.raises(ValueError, match="panda_link2.*panda_link4.*panda_link5"):
        tc.identification.check_physical_consistency(phi, "fit", m.body_names)


def _phi_case(name):
    m = MODELS[name]
    q, qd, qdd = _states(m, 2, seed=23)
    return m, q, qd, qdd, tc.inertial_parameters(m).clone()


@pytest.mark.parametrize("name", ["tree2", "panda"])
def test_gradcheck_wrt_parameters(name):
    """tau, F_ex, ZMP, CoM (with its rates), the mass matrix, bias forces and joint forces (with and without
    external wrenches) of ``model.with_inertial_parameters(phi)`` are differentiable w.r.t. phi (and jointly
    with q)."""
    m, q, qd, qdd, phi = _phi_case(name)
    fns = {
        "tau": lambda mm, a: tc.inverse_dynamics(mm, a, qd, qdd),
        "F_ex": lambda mm, a: tc.external_wrench(mm, a, qd, qdd),
        "zmp": lambda mm, a: tc.zmp(mm, a, qd, qdd, plane_height=0.1),
        "com": lambda mm, a: torch.cat(tc.center_of_mass(mm, a, qd, qdd), -1),
        "M": lambda mm, a: tc.mass_matrix(mm, a),
        "nle": lambda mm, a: tc.bias_forces(mm, a, qd),
        "joint_forces": lambda mm, a: torch.cat(tc.joint_forces(mm, a, qd, qdd), -1),
        "tau_fext": lambda mm, a: tc.inverse_dynamics(mm, a, qd, qdd, f_ext=f_ext),
        "joint_forces_fext": lambda mm, a: torch.cat(tc.joint_forces(mm, a, qd, qdd, f_ext=f_ext), -1),
    }
    f_ext = 0.5 * torch.randn(q.shape[:-1] + (m.nb, 6), dtype=torch.float64, generator=torch.Generator().manual_seed(5))
    for key, f in fns.items():
        p = phi.clone().requires_grad_()
        assert O.scaled_gradcheck(lambda x: f(m.with_inertial_parameters(x), q), (p,)), key
        p = phi.clone().requires_grad_()
        a = q.clone().requires_grad_()
        assert O.scaled_gradcheck(lambda x, y: f(m.with_inertial_parameters(x), y), (p, a)), key + " (phi, q)"


@pytest.mark.parametrize("name", ["tree2", "panda", "talos"])
def test_forward_dynamics_parameter_gradient_equals_twin(name):
    """Forward dynamics (with external wrenches) and M^-1 of ``model.with_inertial_parameters(phi)``: the
    analytic gradients w.r.t. (phi, q) (``d qdd = -M^-1 Y dphi``, ``d M^-1 = -M^-1 dM M^-1``), along random
    cotangents, equal autograd through the torch articulated-body algorithm and the torch inverse, to 1e-10
    relative. (Their
    finite differences are too noisy for gradcheck's absolute tolerance: M is ill-conditioned on these
    models, ``|qdd|`` reaches 1e2.)"""
    m, q, qd, qdd, phi = _phi_case(name)
    f_ext = 0.5 * torch.randn(q.shape[:-1] + (m.nb, 6), dtype=torch.float64, generator=torch.Generator().manual_seed(5))
    tau = tc.inverse_dynamics(m, q, qd, qdd)
    fns = {"qdd": lambda mm, a: tc.forward_dynamics(mm, a, qd, tau, f_ext=f_ext),
           "Minv": lambda mm, a: tc.mass_matrix_inverse(mm, a)}
    gen = torch.Generator().manual_seed(11)
    for key, f in fns.items():
        for trial in range(3):  # vector-Jacobian products along random cotangents
            G = None
            grads = {}
            for mode in ("analytic", "autograd"):
                p, a = phi.clone().requires_grad_(), q.clone().requires_grad_()
                with tc.gradient_mode(mode):
                    y = f(m.with_inertial_parameters(p), a)
                    if G is None:
                        G = torch.randn(y.shape, dtype=y.dtype, generator=gen)
                    grads[mode] = torch.autograd.grad((y * G).sum(), (p, a))
            for ga, gt, what in zip(grads["analytic"], grads["autograd"], ("phi", "q")):
                scale = gt.abs().max()
                assert scale > 0
                assert (ga - gt).abs().max() <= 1e-10 * scale, (key, what, float((ga - gt).abs().max() / scale))
    # and the phi-gradient of qdd against central differences along a random direction (relative)
    d = torch.randn(phi.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(9)) * 1e-3
    p = phi.clone().requires_grad_()
    g = torch.randn(q.shape[:-1] + (m.nv,), dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    (fns["qdd"](m.with_inertial_parameters(p), q) * g).sum().backward()
    h = 1e-4
    fd = ((fns["qdd"](m.with_inertial_parameters(phi + h * d), q)
           - fns["qdd"](m.with_inertial_parameters(phi - h * d), q)) * g).sum() / (2 * h)
    assert abs(float((p.grad * d).sum()) - float(fd)) <= 1e-6 * abs(float(fd))


def test_parameter_gradient_equals_regressor():
    """d(g . tau)/dphi = g . Y exactly (tau = Y phi), with the analytic q-gradient kept."""
    m, q, qd, qdd, phi = _phi_case("talos")
    g = torch.randn(q.shape[0], m.nv, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    p = phi.clone().requires_grad_()
    a = q.clone().requires_grad_()
    (tc.inverse_dynamics(m.with_inertial_parameters(p), a, qd, qdd) * g).sum().backward()
    Y = tc.joint_torque_regressor(m, q, qd, qdd)
    assert rel_err(p.grad, torch.einsum("nv,nvbk->bk", g, Y)) < 1e-13
    a2 = q.clone().requires_grad_()
    (tc.inverse_dynamics(m, a2, qd, qdd) * g).sum().backward()
    assert rel_err(a.grad, a2.grad) < 1e-13


def test_parameter_gradient_of_one_state_call():
    """A single-state call with no state gradient (the batch-1 fast path of inverse_dynamics) still carries
    the gradient w.r.t. phi when the inertias require grad."""
    m, q, qd, qdd, phi = _phi_case("panda")
    p = phi.clone().requires_grad_()
    tau = tc.inverse_dynamics(m.with_inertial_parameters(p), q[0], qd[0], qdd[0])
    assert tau.requires_grad
    tau.sum().backward()
    assert rel_err(p.grad, tc.joint_torque_regressor(m, q[0], qd[0], qdd[0]).sum(0)) < 1e-13


def test_jacobians_wrt_parameters():
    """The Jacobian functions are linear in phi too: their gradients w.r.t. phi (through the torch reference)."""
    m, q, qd, qdd, phi = _phi_case("tree1")
    for fn in (lambda mm: tc.inverse_dynamics_jacobians(mm, q, qd, qdd)[0],
               lambda mm: tc.external_wrench_jacobians(mm, q, qd, qdd)[1],
               lambda mm: tc.center_of_mass_jacobians(mm, q, qd, qdd)[2]):
        p = phi.clone().requires_grad_()
        assert torch.autograd.gradcheck(lambda x: fn(m.with_inertial_parameters(x)), (p,), eps=1e-6, atol=1e-8,
                                        rtol=1e-6)


def test_cost_terms_get_parameter_gradients():
    """Costs built on the public functions (costs.Context) differentiate w.r.t. phi as well."""
    m, q, qd, qdd, phi = _phi_case("panda")
    from torch_cmtm.costs.base import Context
    p = phi.clone().requires_grad_()
    ctx = Context(m.with_inertial_parameters(p), q[None], qd[None], qdd[None])
    ctx.tau.square().sum().backward()
    Y = tc.joint_torque_regressor(m, q, qd, qdd)
    tau = tc.inverse_dynamics(m, q, qd, qdd)
    assert rel_err(p.grad, torch.einsum("nv,nvbk->bk", 2 * tau, Y)) < 1e-12


def test_portable_and_avx2_builds_agree():
    """The regressor kernels (forward and backward) give the same numbers in both builds of the extension."""
    if tc._cpp.variant() != "avx2":
        pytest.skip("the AVX2 build is not used on this CPU")
    import subprocess
    import sys
    import tempfile
    code = ("import sys, torch, torch_cmtm as tc; from torch_cmtm import _cpp; from oracles import load_pair, "
            "random_state; m, _ = load_pair('talos'); "
            "q, qd, qdd = (torch.tensor(x) for x in random_state(m, 4, seed=1)); "
            "x = q.clone().requires_grad_(); Y = tc.joint_torque_regressor(m, x, qd, qdd); "
            "(Y * torch.arange(Y.numel(), dtype=Y.dtype).reshape(Y.shape).sin()).sum().backward(); "
            "torch.save((_cpp.variant(), Y.detach(), x.grad, tc.external_wrench_regressor(m, q, qd, qdd)), "
            "sys.argv[1])")
    env0 = dict(os.environ, PYTHONPATH=os.pathsep.join([ROOT, os.path.join(ROOT, "tests"),
                                                       os.environ.get("PYTHONPATH", "")]))
    with tempfile.TemporaryDirectory() as d:
        outs = []
        for cap in ("", "default"):
            env = dict(env0, ATEN_CPU_CAPABILITY=cap) if cap else env0
            path = os.path.join(d, f"out{cap}.pt")
            subprocess.run([sys.executable, "-c", code, path], check=True, env=env, cwd=ROOT)
            outs.append(torch.load(path))
    assert [o[0] for o in outs] == ["avx2", "portable"]
    for a, b in zip(outs[0][1:], outs[1][1:]):
        assert rel_err(a, b) < 1e-13


@pytest.mark.parametrize("backend", ["auto", "torch"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_regressor_out(backend, dtype):
    """``out=``: the kernels (and the torch path) write the regressor into a caller's buffer, bitwise the
    fresh result, batch dimensions kept; the buffer is returned and reused across calls."""
    from torch_cmtm.identification.regressor import regressor
    m = MODELS["talos"].to(dtype)
    q, qd, qdd = (x.to(dtype).reshape(2, 3, -1) for x in _states(m, 6, seed=31))
    with tc.use_backend(backend):
        for fn, rows in ((tc.joint_torque_regressor, m.nv), (tc.external_wrench_regressor, 6)):
            buf = torch.full((2, 3, rows, m.nb, 10), float("nan"), dtype=dtype)
            Y = fn(m, q, qd, qdd)
            assert fn(m, q, qd, qdd, out=buf) is buf
            assert torch.equal(buf, Y)
            q2 = q.flip(0)
            fn(m, q2, qd, qdd, out=buf)  # reused
            assert torch.equal(buf, fn(m, q2, qd, qdd))
        buf = torch.empty((2, 3, m.nv + 6, m.nb, 10), dtype=dtype)
        assert torch.equal(regressor(m, q, qd, qdd, "both", out=buf), regressor(m, q, qd, qdd, "both"))


def test_regressor_out_bad_input():
    m = MODELS["panda"]
    q, qd, qdd = _states(m, 4, seed=2)
    good = torch.empty(4, m.nv, m.nb, 10, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"out has shape \(4, 7, 9, 10\)|out has shape"):
        tc.joint_torque_regressor(m, q, qd, qdd, out=good[:, :, :-1])
    with pytest.raises(TypeError, match="out is torch.float32"):
        tc.joint_torque_regressor(m, q, qd, qdd, out=good.float())
    with pytest.raises(ValueError, match="contiguous"):
        tc.joint_torque_regressor(m, q, qd, qdd, out=good.transpose(0, 1).contiguous().transpose(0, 1))
    with pytest.raises(TypeError, match="must be a torch.Tensor"):
        tc.joint_torque_regressor(m, q, qd, qdd, out=good.numpy())
    with pytest.raises(RuntimeError, match="not differentiable"):
        tc.joint_torque_regressor(m, q.clone().requires_grad_(), qd, qdd, out=good)
    with torch.no_grad():
        tc.joint_torque_regressor(m, q.clone().requires_grad_(), qd, qdd, out=good)
    assert torch.equal(good, tc.joint_torque_regressor(m, q, qd, qdd))
