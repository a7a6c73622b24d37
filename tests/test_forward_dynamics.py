"""Forward dynamics (articulated-body algorithm), external wrenches, the forward-dynamics Jacobians and VJP,
the mass-matrix inverse and backward.

Oracles: Pinocchio (``aba``, ``rnea`` with ``fext``, ``computeMinverse``, ``computeABADerivatives``) on
Panda, Talos and G1 (floating base) and the spherical arm (``buildModelFromMJCF``); MuJoCo's ``mj_forward``
``qacc`` on random MJCF trees and on every gymnasium model (separate file); ``inverse_dynamics`` of the
result; central finite differences, ``torch.autograd.gradcheck`` (float64) and the autograd twin
(``set_gradient_mode("autograd")``); the C++ path against the torch reference. Relative tolerances are
relative to the largest magnitude of the compared quantity.
"""
from __future__ import annotations

import os

import numpy as np
import pytest
import torch

import torch_cmtm as tc
import oracles as O
from torch_cmtm import _cpp_derivatives as cd

import pinocchio as pin

ROBOTS = ["panda", "talos", "g1"]
SEEDS = {"panda": 11, "talos": 12, "g1": 13}
N = 6
BACKENDS = ["cpp", "torch"] if cd.available() else ["torch"]
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ARM = os.path.join(ROOT, "models", "spherical_arm.xml")


def rel(a, b) -> float:
    a = a.detach().double().numpy() if isinstance(a, torch.Tensor) else np.asarray(a, dtype=np.float64)
    b = b.detach().double().numpy() if isinstance(b, torch.Tensor) else np.asarray(b, dtype=np.float64)
    assert a.shape == b.shape, (a.shape, b.shape)
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))


@pytest.fixture(params=BACKENDS)
def backend(request):
    old = tc.get_backend()
    tc.set_backend(request.param)
    yield request.param
    tc.set_backend(old)


_PAIRS = {}


def pair(name):
    if name not in _PAIRS:
        _PAIRS[name] = O.load_pair(name)
    return _PAIRS[name]


def spherical_model():
    """Free base, spherical, prismatic (oblique axis), revolute and fixed joints (ModelBuilder)."""
    from test_cpp_derivatives import _spherical_model
    return _spherical_model()


def states(m, n, seed, f_ext=True):
    q, qd, tau = (torch.tensor(x) for x in O.random_state(m, n, seed=seed))
    g = torch.Generator().manual_seed(seed)
    fe = torch.randn(n, m.nb, 6, generator=g, dtype=torch.float64) * 5 if f_ext else None
    return q, qd, tau, fe


def pin_fext(m, pm, fe):
    """Pinocchio's per-joint fext list (joint frame = our body frame) from our (nb, 6) array."""
    out = [pin.Force.Zero() for _ in range(pm.njoints)]
    if fe is not None:
        for b, jn in enumerate(m.body_joint_names):
            if jn is not None:
                out[pm.getJointId(jn)] = pin.Force(np.asarray(fe[b], dtype=np.float64))
    return out


def pin_aba(m, pm, q, qd, tau, fe=None):
    """Pinocchio's aba and computeABADerivatives (ours ordering) for each state."""
    pd = pm.createData()
    P = O.v_perm(m, pm)
    qdd, dq, dv, Minv = [], [], [], []
    for i in range(q.shape[0]):
        qp, vp, _ = O.to_pin(m, pm, q[i].numpy(), qd[i].numpy())
        tp = np.zeros(pm.nv)
        tp[P] = tau[i].numpy()
        fx = pin_fext(m, pm, None if fe is None else fe[i].numpy())
        qdd.append(pin.aba(pm, pd, qp, vp, tp, fx)[P])
        a, b, c = pin.computeABADerivatives(pm, pd, qp, vp, tp, fx)
        c = np.triu(c) + np.triu(c, 1).T
        dq.append(a[np.ix_(P, P)]); dv.append(b[np.ix_(P, P)]); Minv.append(c[np.ix_(P, P)])
    return tuple(np.stack(x) for x in (qdd, dq, dv, Minv))


# ---------------------------------------------------------------------------------------------- values
@pytest.mark.parametrize("name", ROBOTS)
@pytest.mark.parametrize("with_fext", [False, True])
def test_forward_dynamics_matches_pinocchio(name, with_fext, backend):
    m, pm = pair(name)
    q, qd, tau, fe = states(m, N, SEEDS[name], with_fext)
    ref = pin_aba(m, pm, q, qd, tau, fe)[0]
    qdd = tc.forward_dynamics(m, q, qd, tau, f_ext=fe)
    assert rel(qdd, ref) < 1e-11
    # gravity override: the same with Pinocchio's gravity changed
    g = (0.5, -1.0, -3.0)
    pm2 = pm.copy()
    pm2.gravity = pin.Motion(np.array(g), np.zeros(3))
    assert rel(tc.forward_dynamics(m, q, qd, tau, gravity=g, f_ext=fe), pin_aba(m, pm2, q, qd, tau, fe)[0]) < 1e-11


@pytest.mark.parametrize("name", ROBOTS)
def test_inverse_of_forward_is_identity(name, backend):
    m, _ = pair(name)
    q, qd, tau, fe = states(m, N, SEEDS[name] + 1)
    for f in (None, fe):
        qdd = tc.forward_dynamics(m, q, qd, tau, f_ext=f)
        back = tc.inverse_dynamics(m, q, qd, qdd, f_ext=f)
        assert float((back - tau).abs().max()) <= 1e-12 * max(1.0, float(tau.abs().max()))


@pytest.mark.parametrize("name", ROBOTS)
def test_inverse_dynamics_with_fext_matches_pinocchio(name, backend):
    m, pm = pair(name)
    q, qd, qdd, fe = states(m, N, SEEDS[name] + 2)
    pd = pm.createData()
    P = O.v_perm(m, pm)
    tau = tc.inverse_dynamics(m, q, qd, qdd, f_ext=fe)
    ref = []
    for i in range(N):
        qp, vp, ap = O.to_pin(m, pm, q[i].numpy(), qd[i].numpy(), qdd[i].numpy())
        ref.append(pin.rnea(pm, pd, qp, vp, ap, pin_fext(m, pm, fe[i].numpy()))[P])
    assert rel(tau, np.stack(ref)) < 1e-12
    # the shared (nb, 6) form broadcasts over the batch
    assert rel(tc.inverse_dynamics(m, q, qd, qdd, f_ext=fe[0]), tc.inverse_dynamics(m, q, qd, qdd, f_ext=fe[0].expand_as(fe))) == 0


@pytest.mark.parametrize("name", ROBOTS)
def test_minverse_matches_pinocchio(name, backend):
    m, pm = pair(name)
    q = states(m, N, SEEDS[name] + 3)[0]
    pd = pm.createData()
    P = O.v_perm(m, pm)
    ref = []
    for i in range(N):
        Mi = pin.computeMinverse(pm, pd, O.to_pin(m, pm, q[i].numpy())[0])
        Mi = np.triu(Mi) + np.triu(Mi, 1).T
        ref.append(Mi[np.ix_(P, P)])
    assert rel(tc.mass_matrix_inverse(m, q), np.stack(ref)) < 1e-11


def test_spherical_arm_vs_pinocchio(backend):
    """The MJCF spherical arm (five ball joints) through Pinocchio's MJCF parser."""
    m = tc.load_mjcf(ARM)
    pm = pin.buildModelFromMJCF(ARM)
    q, qd, tau, fe = states(m, N, 21)
    pd = pm.createData()
    for g in (np.zeros(3), np.array([0.3, -1.0, -9.81])):
        pm.gravity.linear = g
        qdd = tc.forward_dynamics(m, q, qd, tau, gravity=torch.as_tensor(g), f_ext=fe)
        ref = np.zeros_like(qdd.numpy())
        for k in range(N):
            qp, vp, tp = np.zeros(pm.nq), np.zeros(pm.nv), np.zeros(pm.nv)
            for name in m.joint_names:
                j = pm.joints[pm.getJointId(name)]
                s = m.q_slice(name)
                wxyz = tc.so3.rotvec_to_quat(q[k, s]).numpy()
                qp[j.idx_q:j.idx_q + 4] = [wxyz[1], wxyz[2], wxyz[3], wxyz[0]]
                vp[j.idx_v:j.idx_v + 3] = qd[k, s].numpy()
                tp[j.idx_v:j.idx_v + 3] = tau[k, s].numpy()
            a = pin.aba(pm, pd, qp, vp, tp, pin_fext(m, pm, fe[k].numpy()))
            for name in m.joint_names:
                j = pm.joints[pm.getJointId(name)]
                ref[k, m.q_slice(name)] = a[j.idx_v:j.idx_v + 3]
        assert rel(qdd, ref) < 1e-11


@pytest.mark.parametrize("seed,n,floating", [(401, 8, False), (402, 7, True), (403, 9, True), (405, 8, True)])
def test_random_trees_vs_pinocchio(seed, n, floating, backend, tmp_path):
    """Random MJCF trees (tests/mjcf_gen.py, one joint per body: what Pinocchio's MJCF parser maps joint
    by joint) with external wrenches, against pinocchio.aba; hinge/slide qpos = q + qpos0 (the MJCF ref).
    Joints at the body origins (no anchors), so that our body frames are Pinocchio's joint frames (with an
    anchor, our body frame is the joint frame at the anchor: the MuJoCo test covers that through
    contact_wrench)."""
    import mujoco
    from mjcf_gen import random_mjcf_tree

    xml = random_mjcf_tree(seed, n, floating=floating, multi_joint=False, joint_pos=False)
    path = tmp_path / "tree.xml"
    path.write_text(xml)
    pm, m, mj = pin.buildModelFromMJCF(str(path)), tc.load_mjcf(xml), mujoco.MjModel.from_xml_string(xml)
    assert pm.nv == m.nv
    pm.gravity.linear = m.gravity.numpy()
    q, qd, tau, fe = states(m, 4, seed)
    qdd = tc.forward_dynamics(m, q, qd, tau, f_ext=fe)
    pd = pm.createData()
    ref = np.zeros(qdd.shape)
    for k in range(q.shape[0]):
        qp, vp, tp = np.zeros(pm.nq), np.zeros(pm.nv), np.zeros(pm.nv)
        for name, t in zip(m.joint_names, m.joint_types):
            j, s = pm.joints[pm.getJointId(name)], m.q_slice(name)
            if t in ("free", "spherical"):
                w = tc.so3.rotvec_to_quat(q[k, s][-3:]).numpy()
                qp[j.idx_q:j.idx_q + j.nq] = [*q[k, s][:-3].numpy(), w[1], w[2], w[3], w[0]]
            else:
                jid = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, name)
                qp[j.idx_q] = float(q[k, s][0]) + mj.qpos0[mj.jnt_qposadr[jid]]
            vp[j.idx_v:j.idx_v + j.nv] = qd[k, s].numpy()
            tp[j.idx_v:j.idx_v + j.nv] = tau[k, s].numpy()
        a = pin.aba(pm, pd, qp, vp, tp, pin_fext(m, pm, fe[k].numpy()))
        for name in m.joint_names:
            j = pm.joints[pm.getJointId(name)]
            ref[k, m.q_slice(name)] = a[j.idx_v:j.idx_v + j.nv]
    assert rel(qdd, ref) < 1e-11


def test_cpp_matches_torch_reference():
    if not cd.available():
        pytest.skip("C++ aba kernel not built")
    for m in (pair("talos")[0], spherical_model()):
        for shape in [(), (3,), (2, 3)]:
            n = int(np.prod(shape)) if shape else 1
            q, qd, tau, fe = (x.reshape(shape + x.shape[1:]) for x in states(m, n, 31))
            out = {}
            for be in ("cpp", "torch"):
                tc.set_backend(be)
                out[be] = (tc.forward_dynamics(m, q, qd, tau, f_ext=fe),
                           tc.forward_dynamics_jacobians(m, q, qd, tau, f_ext=fe),
                           tc.mass_matrix_inverse(m, q))
            tc.set_backend("auto")
            assert out["cpp"][0].shape == shape + (m.nv,)
            assert rel(out["cpp"][0], out["torch"][0]) < 1e-12
            for a, b in zip(out["cpp"][1], out["torch"][1]):
                assert a.shape == shape + (m.nv, m.nv) and rel(a, b) < 1e-11
            assert rel(out["cpp"][2], out["torch"][2]) < 1e-11
    # the O(n) M^-1 solve from the factorisation the C++ forward saves (the backward of ForwardDynamicsFn)
    from torch_cmtm import backend as be
    m = pair("talos")[0]
    q, qd, tau, fe = states(m, 5, 33)
    qdd, fac = be.aba(m, q, qd, tau, tc.validation.gravity_acc(m, None, q), fe, save_factors=True)
    assert fac is not None and rel(qdd, tc.forward_dynamics(m, q, qd, tau, f_ext=fe)) == 0
    x = torch.randn(5, m.nv, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    ref = torch.linalg.solve(tc.mass_matrix(m, q), x)
    assert rel(be.minv_apply(m, q, x, factors=fac), ref) < 1e-11
    assert rel(be.minv_apply(m, q, x), ref) < 1e-11
    # non-contiguous inputs
    m = pair("panda")[0]
    q, qd, tau, _ = states(m, 8, 32)
    qt, qdt, taut = (x.T.contiguous().T for x in (q, qd, tau))
    assert not qt.is_contiguous()
    assert rel(tc.forward_dynamics(m, qt, qdt, taut), tc.forward_dynamics(m, q, qd, tau)) == 0


@pytest.mark.parametrize("name", ["panda", "talos"])
def test_float32(name, backend):
    m, _ = pair(name)
    q, qd, tau, fe = states(m, N, 41)
    ref = tc.forward_dynamics(m, q, qd, tau, f_ext=fe)
    out = tc.forward_dynamics(m, q.float(), qd.float(), tau.float(), f_ext=fe.float())
    assert out.dtype == torch.float32
    assert rel(out, ref) < 5e-4  # the mass matrix of Talos has condition ~1e5


# ---------------------------------------------------------------------------------------------- Jacobians
@pytest.mark.parametrize("name", ROBOTS)
def test_forward_dynamics_jacobians_match_pinocchio(name, backend):
    m, pm = pair(name)
    q, qd, tau, fe = states(m, 4, SEEDS[name] + 4)
    for f in (None, fe):
        ours = tc.forward_dynamics_jacobians(m, q, qd, tau, f_ext=f)
        ref = pin_aba(m, pm, q, qd, tau, f)[1:]
        for a, b, what in zip(ours, ref, ("dqdd_dq", "dqdd_dqd", "dqdd_dtau")):
            assert rel(a, b) < 1e-10, what


def test_forward_dynamics_jacobians_coordinates():
    """tangent=False equals autograd's Jacobian with respect to the rotation-vector coordinates."""
    m = spherical_model()
    q, qd, tau, fe = states(m, 1, 51)
    J = tc.forward_dynamics_jacobians(m, q[0], qd[0], tau[0], f_ext=fe[0], tangent=False)
    with tc.gradient_mode("autograd"):
        ref = torch.autograd.functional.jacobian(lambda a, b, c: tc.forward_dynamics(m, a, b, c, f_ext=fe[0]),
                                                 (q[0], qd[0], tau[0]))
    for a, b in zip(J, ref):
        assert rel(a, b) < 1e-10


# ---------------------------------------------------------------------------------------------- gradients
def _gradcheck(fn, inputs):
    return O.scaled_gradcheck(fn, [x.clone().requires_grad_() for x in inputs])


@pytest.mark.parametrize("which", ["spherical", "panda"])
def test_gradcheck_forward_dynamics(which, backend):
    m = spherical_model() if which == "spherical" else pair("panda")[0]
    q, qd, tau, fe = states(m, 2, 61)
    assert _gradcheck(lambda a, b, c, d: tc.forward_dynamics(m, a, b, c, f_ext=d), (q, qd, tau, fe))
    assert _gradcheck(lambda a, b, c: tc.forward_dynamics(m, a, b, c), (q, qd, tau))


@pytest.mark.parametrize("which", ["spherical", "panda"])
def test_gradcheck_inverse_dynamics_and_wrench_with_fext(which, backend):
    m = spherical_model() if which == "spherical" else pair("panda")[0]
    q, qd, qdd, fe = states(m, 2, 62)
    assert _gradcheck(lambda a, b, c, d: tc.inverse_dynamics(m, a, b, c, f_ext=d), (q, qd, qdd, fe))
    assert _gradcheck(lambda a, b, c, d: tc.external_wrench(m, a, b, c, f_ext=d), (q, qd, qdd, fe))


@pytest.mark.parametrize("which", ["spherical", "panda"])
def test_gradcheck_mass_matrix(which, backend):
    m = spherical_model() if which == "spherical" else pair("panda")[0]
    q = states(m, 2, 63)[0]
    assert _gradcheck(lambda a: tc.mass_matrix(m, a), (q,))


@pytest.mark.skipif(not cd.available(), reason="C++ kernels not built")
def test_gradcheck_mass_matrix_inverse():
    """MassMatrixInverseFn on a random floating MJCF tree (bodies of 0.3-3 kg: M^-1 within two decades),
    C++ forward: the torch reference's world-frame CRBA leaves ~1e-12 of rounding in M^-1 at a base 1 m from
    the origin, 1e-6 in central differences, too much for gradcheck's entrywise tolerance; the torch
    backward is checked against central differences of the C++ forward below."""
    import mujoco  # noqa: F401
    from mjcf_gen import random_mjcf_tree
    m = tc.load_mjcf(random_mjcf_tree(402, 7, floating=True, multi_joint=False))
    q = states(m, 2, 65)[0]
    assert _gradcheck(lambda a: tc.mass_matrix_inverse(m, a), (q,))


@pytest.mark.parametrize("which", ["spherical", "panda"])
def test_mass_matrix_inverse_gradient_by_finite_differences(which, backend):
    """d<G, M^-1>/dq against central differences, relative to the gradient's scale (M^-1 spans several
    decades here: light fingers, a light spherical link, so entrywise gradcheck tolerances do not fit)."""
    m = spherical_model() if which == "spherical" else pair("panda")[0]
    q = states(m, 1, 64)[0][0]
    G = torch.randn(m.nv, m.nv, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    f = lambda x: (tc.mass_matrix_inverse(m, x) * G).sum()
    x = q.clone().requires_grad_()
    g = torch.autograd.grad(f(x), x)[0]
    h = 1e-6
    tc.set_backend(BACKENDS[0])  # the differences from the most accurate forward (body-frame CRBA in C++)
    fd = torch.stack([(f(q + h * e) - f(q - h * e)) / (2 * h) for e in torch.eye(m.nq, dtype=torch.float64)])
    assert rel(g, fd) < 1e-7


def test_twin_agrees():
    """Analytic backward (ForwardDynamicsFn, MassMatrixFn) against autograd through the torch recursions."""
    for m in (spherical_model(), pair("talos")[0]):
        q, qd, tau, fe = states(m, 3, 71)
        G = torch.randn(3, m.nv, m.nv, generator=torch.Generator().manual_seed(1), dtype=torch.float64)

        def grads():
            x = [t.clone().requires_grad_() for t in (q, qd, tau, fe)]
            loss = tc.forward_dynamics(m, *x[:3], f_ext=x[3]).sin().sum() + (tc.mass_matrix(m, x[0]) * G).sum()
            return torch.autograd.grad(loss, x)

        g1 = grads()
        with tc.gradient_mode("autograd"):
            g2 = grads()
        for a, b in zip(g1, g2):
            assert rel(a, b) < 1e-10


def test_torch_func_jacrev_and_vmap():
    m = pair("panda")[0]
    q, qd, tau, _ = states(m, 2, 72)
    J = torch.func.jacrev(lambda x: tc.forward_dynamics(m, x, qd[0], tau[0]))(q[0])
    assert rel(J, tc.forward_dynamics_jacobians(m, q[0], qd[0], tau[0], tangent=False)[0]) < 1e-10
    V = torch.func.vmap(lambda a, b, c: tc.forward_dynamics(m, a, b, c))(q, qd, tau)
    assert rel(V, tc.forward_dynamics(m, q, qd, tau)) < 1e-12


def test_double_backward_refused():
    m = pair("panda")[0]
    q, qd, tau, _ = states(m, 1, 73)
    x = tau.clone().requires_grad_()
    with pytest.raises(RuntimeError, match="double backward"):
        torch.autograd.grad(tc.forward_dynamics(m, q, qd, x).square().sum(), x, create_graph=True)


# ---------------------------------------------------------------------------------------------- f_ext helper
def test_contact_wrench_world_force_at_a_point(backend):
    """F_ex with a contact force f at a world point x is F_ex without it minus [f; x x f]; the body row
    is the body-frame wrench about the body origin; point_local agrees with point_world."""
    m, _ = pair("talos")
    q, qd, qdd, _ = states(m, 3, 81)
    link = "left_sole_link"
    f = torch.tensor([[10.0, -4.0, 300.0]], dtype=torch.float64).expand(3, 3)
    fk = tc.forward_kinematics(m, q)
    local = torch.tensor([0.05, -0.02, 0.0], dtype=torch.float64)
    li = m.link(link)
    x = fk.p[:, li] + (fk.R[:, li] @ local)
    fe = tc.contact_wrench(m, q, link, f, point_world=x)
    assert fe.shape == (3, m.nb, 6)
    assert rel(fe, tc.contact_wrench(m, q, link, f, point_local=local)) < 1e-13
    others = [b for b in range(m.nb) if b != m.link_body[li]]
    assert float(fe[:, others].abs().max()) == 0
    F0 = tc.external_wrench(m, q, qd, qdd)
    F1 = tc.external_wrench(m, q, qd, qdd, f_ext=fe)
    assert rel(F1, F0 - torch.cat((f, torch.linalg.cross(x, f)), -1)) < 1e-12
    # differentiable in q (analytic forward-kinematics backward) and in the force
    qq, ff = q.clone().requires_grad_(), f.clone().requires_grad_()
    tc.forward_dynamics(m, qq, qd, qdd, f_ext=tc.contact_wrench(m, qq, link, ff)).sum().backward()
    assert qq.grad is not None and ff.grad is not None and torch.isfinite(qq.grad).all()


# ---------------------------------------------------------------------------------------------- bad input
@pytest.fixture(scope="module")
def romeo():
    return tc.load_urdf(O.erd_path("romeo_description/urdf/romeo.urdf"), floating_base=True)


def test_singular_mass_matrix_names_the_joints(romeo, backend):
    """Romeo's finger joints move massless bodies: Pinocchio's aba returns inf there; we raise."""
    q, qd, tau, _ = states(romeo, 2, 91, f_ext=False)
    calls = {"forward_dynamics": lambda: tc.forward_dynamics(romeo, q, qd, tau),
             "forward_dynamics_jacobians": lambda: tc.forward_dynamics_jacobians(romeo, q, qd, tau),
             "mass_matrix_inverse": lambda: tc.mass_matrix_inverse(romeo, q)}
    for fn, call in calls.items():
        with pytest.raises(ValueError, match=rf"{fn}: the mass matrix of model 'romeo' is singular.*"
                                             r"'LFinger12'.*'RThumb3'.*massless") as e:
            call()
        assert "LWristPitch" not in str(e.value) and "NaN" not in str(e.value)
    with pytest.raises(ValueError, match="singular"):
        tc.forward_dynamics(romeo, q.float(), qd.float(), tau.float())
    # the same model with the hands made rigid is fine
    pm = pin.buildModelFromUrdf(O.erd_path("romeo_description/urdf/romeo.urdf"), pin.JointModelFreeFlyer())
    assert not np.isfinite(pin.aba(pm, pm.createData(), pin.neutral(pm), np.zeros(pm.nv), np.ones(pm.nv))).all()


def test_bad_input():
    m = pair("panda")[0]
    q, qd, tau, fe = states(m, 2, 92)
    with pytest.raises(ValueError, match=r"forward_dynamics: tau has shape \(2, 8\), expected \(\.\.\., 9\)"):
        tc.forward_dynamics(m, q, qd, tau[:, :8])
    with pytest.raises(TypeError, match="forward_dynamics: tau is required"):
        tc.forward_dynamics(m, q, qd, None)
    with pytest.raises(TypeError, match="forward_dynamics: mixed dtypes: q is torch.float64 but tau is torch.float32"):
        tc.forward_dynamics(m, q, qd, tau.float())
    bad = tau.clone()
    bad[1, 3] = float("nan")
    with pytest.raises(ValueError, match="forward_dynamics: tau contains non-finite values"):
        tc.forward_dynamics(m, q, qd, bad)
    bad = fe.clone()
    bad[0, 2, 1] = float("inf")
    with pytest.raises(ValueError, match="forward_dynamics: f_ext contains non-finite values"):
        tc.forward_dynamics(m, q, qd, tau, f_ext=bad)
    with pytest.raises(ValueError, match=rf"inverse_dynamics: f_ext has shape \(2, {m.nb - 1}, 6\), expected "
                                         rf"\(\.\.\., {m.nb}, 6\).*'panda'"):
        tc.inverse_dynamics(m, q, qd, tau, f_ext=fe[:, 1:])
    with pytest.raises(ValueError, match="does not broadcast"):
        tc.forward_dynamics(m, q, qd, tau, f_ext=torch.zeros(3, m.nb, 6, dtype=torch.float64))
    with pytest.raises(TypeError, match="forward_dynamics: mixed dtypes: q is torch.float64 but f_ext is torch.float32"):
        tc.forward_dynamics(m, q, qd, tau, f_ext=fe.float())
    with pytest.raises(KeyError, match="unknown link 'nope'"):
        tc.contact_wrench(m, q, "nope", torch.zeros(3, dtype=torch.float64))
    with pytest.raises(ValueError, match="contact_wrench: force_world has shape \\(2,\\)"):
        tc.contact_wrench(m, q, "panda_hand", torch.zeros(2, dtype=torch.float64))
    with pytest.raises(ValueError, match="not both"):
        tc.contact_wrench(m, q, "panda_hand", torch.zeros(3, dtype=torch.float64), point_world=[0, 0, 0],
                          point_local=[0, 0, 0])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu():
    m = spherical_model()
    q, qd, tau, fe = states(m, 4, 93)
    ref = tc.forward_dynamics(m, q, qd, tau, f_ext=fe)
    x = [t.cuda().requires_grad_() for t in (q, qd, tau, fe)]
    out = tc.forward_dynamics(m, *x[:3], f_ext=x[3])
    assert out.device.type == "cuda" and rel(out.cpu(), ref) < 1e-12
    out.square().sum().backward()
    assert all(t.grad is not None and t.grad.device.type == "cuda" for t in x)
    J = tc.forward_dynamics_jacobians(m, *(t.cuda() for t in (q, qd, tau)))
    assert rel(J[0].cpu(), tc.forward_dynamics_jacobians(m, q, qd, tau)[0]) < 1e-10
