"""Analytic Jacobians (seed Eqs. 25-42) against Pinocchio, finite differences, gradcheck and the autograd twin."""
from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
import torch

import torch_cmtm as tc
from torch_cmtm import spatial
from torch_cmtm.algorithms import derivatives as der
from torch_cmtm.algorithms import dynamics as dyn
from torch_cmtm.algorithms.kinematics import body_states
from torch_cmtm.validation import gravity_acc

from oracles import ROBOTS, load_pair, random_state, rel_error, record, to_pin, v_perm

N_STATES = 6

# Tolerances on max |ours - ref| / max(1, max |ref|), ~100x above the worst errors measured with
# `pytest tests/test_jacobians.py --oracle-errors` (2-core Xeon, AVX2 build):
TOL_RNEA_DERIV = 1e-12   # computeRNEADerivatives and rnea (ERD robots, random MJCF trees): 1.0e-14
TOL_STATE_DERIV = 3e-13  # get{Velocity,Acceleration}Derivatives (LOCAL): 2.5e-15
TOL_GEOM_JAC = 1e-13     # getFrameJacobian (LOCAL, LOCAL_WORLD_ALIGNED, offset points): 6.7e-16
TOL_SAME = 1e-13         # one quantity by two of our routes (analytic vs twin, VJP vs full Jacobian, dense
                         # paper matrices vs structured forms, jacrev/vmap, batched vs single): <= 8.4e-16
TOL_FD = 3e-7            # central differences with eps 1e-6 (truncation and rounding): 2.3e-9
TOL_FLOAT32 = 2e-5       # float32 vs float64 torque Jacobians: 2.0e-7


def _rel(a, b, what):
    """``max |a - b| / max(1, max |b|)``, recorded under ``what`` (``pytest --oracle-errors``)."""
    return record(what, rel_error(a, b, floor=1.0))


@pytest.fixture(scope="module", params=list(ROBOTS))
def robot(request):
    return request.param, *load_pair(request.param)


def _assert_rnea_derivatives(m, pm, pd, P, ours, theirs):
    """Our (dtau_dq, dtau_dqd, dtau_dqdd) at one state against Pinocchio's computeRNEADerivatives."""
    pin.computeRNEADerivatives(pm, pd, *theirs)
    Mp = np.triu(pd.M) + np.triu(pd.M, 1).T
    dq, dqd, dqdd = tc.inverse_dynamics_jacobians(m, *(torch.tensor(x) for x in ours))
    assert _rel(dq, pd.dtau_dq[np.ix_(P, P)], "dtau_dq vs computeRNEADerivatives") < TOL_RNEA_DERIV
    assert _rel(dqd, pd.dtau_dv[np.ix_(P, P)], "dtau_dqd vs computeRNEADerivatives") < TOL_RNEA_DERIV
    assert _rel(dqdd, Mp[np.ix_(P, P)], "dtau_dqdd vs computeRNEADerivatives (M)") < TOL_RNEA_DERIV


def test_rnea_derivatives_match_pinocchio(robot):
    name, m, pm = robot
    pd = pm.createData()
    P = v_perm(m, pm)
    q, qd, qdd = random_state(m, N_STATES, seed=1)
    for i in range(N_STATES):
        qp, vp, ap = to_pin(m, pm, q[i], qd[i], qdd[i])
        _assert_rnea_derivatives(m, pm, pd, P, (q[i], qd[i], qdd[i]), (qp, vp, ap))
    # batched call equals the per-state ones
    J = tc.inverse_dynamics_jacobians(m, torch.tensor(q), torch.tensor(qd), torch.tensor(qdd))
    J1 = tc.inverse_dynamics_jacobians(m, torch.tensor(q[-1]), torch.tensor(qd[-1]), torch.tensor(qdd[-1]))
    for a, b in zip(J, J1):
        assert _rel(a[-1], b, "batched vs single-state Jacobians") < TOL_SAME


def test_link_state_jacobians_match_pinocchio(robot):
    """Eq. (27) against getJointVelocityDerivatives / getJointAccelerationDerivatives (LOCAL)."""
    name, m, pm = robot
    pd = pm.createData()
    P = v_perm(m, pm)
    q, qd, qdd = random_state(m, 3, seed=2)
    for i in range(3):
        qp, vp, ap = to_pin(m, pm, q[i], qd[i], qdd[i])
        pin.computeForwardKinematicsDerivatives(pm, pd, qp, vp, ap)
        J = tc.link_state_jacobians(m, torch.tensor(q[i]), torch.tensor(qd[i]), torch.tensor(qdd[i])).numpy()
        checked = 0
        for jname in m.joint_names:
            if not pm.existJointName(jname):
                continue
            b = m._body_of_joint(jname)
            # the link whose frame is the body frame (the joint's child link)
            cands = [k for k, lb in enumerate(m.link_body) if lb == b and np.allclose(m.link_p[k], 0)
                     and np.allclose(m.link_R[k], np.eye(3))]
            if not cands:
                continue
            k = cands[0]
            jid = pm.getJointId(jname)
            v_dq, v_dv = pin.getJointVelocityDerivatives(pm, pd, jid, pin.LOCAL)
            _, a_dq, a_dv, a_da = pin.getJointAccelerationDerivatives(pm, pd, jid, pin.LOCAL)
            assert _rel(J[k, 0, 6:12], v_dq[:, P], "link dv/dq vs getJointVelocityDerivatives") < TOL_STATE_DERIV
            assert _rel(J[k, 1, 6:12], v_dv[:, P], "link dv/dqd vs getJointVelocityDerivatives") < TOL_STATE_DERIV
            assert _rel(J[k, 0, 12:], a_dq[:, P], "link d(dv)/dq vs getJointAccelerationDerivatives") < TOL_STATE_DERIV
            assert _rel(J[k, 1, 12:], a_dv[:, P], "link d(dv)/dqd vs getJointAccelerationDerivatives") < TOL_STATE_DERIV
            assert _rel(J[k, 2, 12:], a_da[:, P], "link d(dv)/dqdd vs getJointAccelerationDerivatives") < TOL_STATE_DERIV
            checked += 1
        assert checked >= 5


def test_pose_jacobian_is_body_jacobian(robot):
    name, m, pm = robot
    pd = pm.createData()
    P = v_perm(m, pm)
    q, qd, qdd = random_state(m, 1, seed=3)
    qp, _, _ = to_pin(m, pm, q[0])
    pin.computeJointJacobians(pm, pd, qp)
    pin.updateFramePlacements(pm, pd)
    J = tc.link_state_jacobians(m, torch.tensor(q[0])).numpy()
    for k, ln in enumerate(m.link_names):
        if not pm.existFrame(ln):
            continue
        Jf = pin.getFrameJacobian(pm, pd, pm.getFrameId(ln), pin.LOCAL)
        assert _rel(J[k, 0, :6], Jf[:, P], "pose Jacobian vs getFrameJacobian(LOCAL)") < TOL_GEOM_JAC


def test_dense_paper_matrices_equal_structured_forms():
    """X^ = S_b^-1 X_rel^-1 S_p (Eq. 25) and J_(b,b) = S_b^-1 S(vj, aj) G_b (Eq. 27) equal the sparse
    forms used by the recursions."""
    m, _ = load_pair("talos")
    q, qd, qdd = (torch.tensor(x[0]) for x in random_state(m, 1, seed=4))
    bs = body_states(m, q, qd, qdd, gravity_acc(m, None, q))
    J = der.state_jacobians(m, bs, qd)
    for b in range(1, m.nb):
        par = m.parent[b]
        s, n = m.q_start[b], m.nqj[b]
        Arel = spatial.A(bs.pr[b], bs.Rr[b])
        vj = m.K[b] @ qd[s:s + n]
        aj = m.K[b] @ qdd[s:s + n]
        Xrel_inv = spatial.cmtm_inv(Arel, vj, aj)
        Xhat = spatial.S_inv(bs.v[b], bs.a[b]) @ Xrel_inv @ spatial.S(bs.v[par], bs.a[par])
        # propagate the parent's Jacobian columns of an ancestor dof through the dense X^
        cols = slice(0, m.q_start[par] + m.nqj[par])
        Jp = torch.cat([J[par, i, :, cols] for i in range(3)], -1)
        Jb = torch.cat([J[b, i, :, cols] for i in range(3)], -1)
        assert _rel(Xhat @ Jp, Jb, "dense X^ (Eq. 25) vs structured recursion") < TOL_SAME
        G = torch.block_diag(m.K[b], m.K[b], m.K[b])
        Jbb = spatial.S_inv(bs.v[b], bs.a[b]) @ spatial.S(vj, aj) @ G
        Jbb_struct = torch.cat([J[b, i, :, s:s + n] for i in range(3)], -1)
        assert _rel(Jbb, Jbb_struct, "dense J_(b,b) (Eq. 27) vs structured") < TOL_SAME


def _models_for_gradcheck():
    b = tc.ModelBuilder(gravity=(0.3, -0.2, -9.81))
    b.add_link("base")
    b.add_link("l1", 1.2, (0.05, 0.0, 0.1), np.diag([0.02, 0.03, 0.01]))
    b.add_link("l2", 0.8, (0.0, 0.04, 0.1), np.diag([0.01, 0.012, 0.008]))
    b.add_link("l3", 0.5, (0.02, 0.0, 0.05), np.diag([0.004, 0.005, 0.003]))
    b.add_link("l4", 0.3, (0.0, 0.0, 0.05), np.diag([0.002, 0.002, 0.001]))
    b.add_joint("j1", "spherical", "base", "l1", xyz=(0.0, 0.0, 0.1))
    b.add_joint("j2", "revolute", "l1", "l2", xyz=(0.0, 0.1, 0.2), axis=(0.3, 0.5, 0.8))
    b.add_joint("j3", "prismatic", "l1", "l3", xyz=(0.1, 0.0, 0.2), axis=(1.0, 0.2, 0.0))
    b.add_joint("j4", "spherical", "l2", "l4", xyz=(0.0, 0.0, 0.2))
    fixed = b.build()
    floating = b.build(floating_base=True)
    return {"spherical_fixed": fixed, "spherical_floating": floating, "panda": load_pair("panda")[0]}


GRAD_MODELS = _models_for_gradcheck()


@pytest.mark.parametrize("mname", list(GRAD_MODELS))
def test_gradcheck_every_function(mname):
    m = GRAD_MODELS[mname]
    q, qd, qdd = (torch.tensor(x[0], requires_grad=True) for x in random_state(m, 1, seed=5))
    inputs = (q, qd, qdd)
    fns = {
        "forward_kinematics": lambda *a: tuple(tc.forward_kinematics(m, *a)),
        "inverse_dynamics": lambda *a: tc.inverse_dynamics(m, *a),
        "external_wrench": lambda *a: tc.external_wrench(m, *a),
        "zmp": lambda *a: tc.zmp(m, *a, plane_height=0.05),
        "center_of_mass": lambda *a: tc.center_of_mass(m, *a),
    }
    for fname, f in fns.items():
        assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-7, rtol=1e-6), fname


@pytest.mark.parametrize("robot_name", ["talos", "panda"])
def test_analytic_backward_equals_autograd_twin(robot_name, gen):
    m, _ = load_pair(robot_name)
    q, qd, qdd = (torch.tensor(x) for x in random_state(m, 4, seed=6))
    w = torch.randn(4, m.nv, generator=gen, dtype=torch.float64)

    def grads(mode):
        with tc.gradient_mode(mode):
            a, b, c = (x.clone().requires_grad_() for x in (q, qd, qdd))
            fk = tc.forward_kinematics(m, a, b, c)
            loss = (tc.inverse_dynamics(m, a, b, c) * w).sum() + fk.p.square().sum() + (fk.R * 0.3).sum() \
                + fk.w.sin().sum() + fk.dv.square().sum() + tc.zmp(m, a, b, c).sum() \
                + tc.center_of_mass(m, a, b, c)[2].sum()
            return torch.autograd.grad(loss, (a, b, c))

    ga, gt = grads("analytic"), grads("autograd")
    for x, y in zip(ga, gt):
        assert _rel(x, y, f"analytic backward vs autograd twin [{robot_name}]") < TOL_SAME


def _fd_jacobian(f, x, eps=1e-6):
    cols = []
    for i in range(x.shape[-1]):
        e = torch.zeros_like(x)
        e[..., i] = eps
        cols.append((f(x + e) - f(x - e)) / (2 * eps))
    return torch.stack(cols, -1)


@pytest.mark.parametrize("mname", ["spherical_floating", "spherical_fixed"])
def test_wrench_and_zmp_jacobians_central_differences(mname):
    m = GRAD_MODELS[mname]
    q, qd, qdd = (torch.tensor(x[0]) for x in random_state(m, 1, seed=7))
    h = 0.07
    Jw = tc.external_wrench_jacobians(m, q, qd, qdd, tangent=False)
    Jz = tc.zmp_jacobians(m, q, qd, qdd, plane_height=h, tangent=False)
    for k, (fw, fz) in enumerate([
        (lambda x: tc.external_wrench(m, x, qd, qdd), lambda x: tc.zmp(m, x, qd, qdd, plane_height=h)),
        (lambda x: tc.external_wrench(m, q, x, qdd), lambda x: tc.zmp(m, q, x, qdd, plane_height=h)),
        (lambda x: tc.external_wrench(m, q, qd, x), lambda x: tc.zmp(m, q, qd, x, plane_height=h)),
    ]):
        x0 = (q, qd, qdd)[k]
        assert _rel(Jw[k], _fd_jacobian(fw, x0), f"wrench Jacobian vs central differences [{mname}]") < TOL_FD
        assert _rel(Jz[k], _fd_jacobian(fz, x0), f"ZMP Jacobian vs central differences [{mname}]") < TOL_FD


def test_zmp_matrix_reduces_to_eq42_at_h0():
    F = torch.tensor([1.0, -2.0, 30.0, 0.4, -0.7, 0.1], dtype=torch.float64)
    Z = der.zmp_matrix(F, 0.0)
    f3, f4, f5 = F[2], F[3], F[4]
    eq42 = torch.tensor([[0, 0, f5 / f3 ** 2, 0, -1 / f3, 0], [0, 0, -f4 / f3 ** 2, 1 / f3, 0, 0]], dtype=torch.float64)
    assert _rel(Z, eq42, "Z (h = 0) vs Eq. 42") < 1e-15


def test_com_jacobians_central_differences():
    m = GRAD_MODELS["spherical_floating"]
    q, qd, qdd = (torch.tensor(x[0]) for x in random_state(m, 1, seed=8))
    C = tc.center_of_mass_jacobians(m, q, qd, qdd, tangent=False)
    for o in range(3):
        out = lambda a, b, c: tc.center_of_mass(m, a, b, c)[o]
        for k, x0 in enumerate((q, qd, qdd)):
            f = [lambda x: out(x, qd, qdd), lambda x: out(q, x, qdd), lambda x: out(q, qd, x)][k]
            assert _rel(C[o][..., k, :, :], _fd_jacobian(f, x0), "CoM Jacobians vs central differences") < TOL_FD, (o, k)


def test_vjp_is_contraction_of_full_jacobian(robot, gen):
    name, m, pm = robot
    q, qd, qdd = (torch.tensor(x[0]) for x in random_state(m, 1, seed=9))
    bs = body_states(m, q, qd, qdd, gravity_acc(m, None, q))
    fr = dyn.body_forces(m, bs)
    J, W = der.dynamics_jacobians(m, bs, fr, qd)
    g, gw = torch.randn(m.nv, generator=gen, dtype=torch.float64), torch.randn(6, generator=gen, dtype=torch.float64)
    v = der.dynamics_vjp(m, bs, fr, qd, g, gw)
    for i in range(3):
        ref = g @ J[i] + gw @ W[i]
        assert _rel(v[i], ref, "VJP vs contracted full Jacobian") < TOL_SAME


def test_torch_func_jacrev_and_vmap():
    from torch.func import jacrev, vmap
    m = GRAD_MODELS["spherical_floating"]
    q, qd, qdd = (torch.tensor(x) for x in random_state(m, 3, seed=10))
    with tc.gradient_mode("autograd"):
        ref = torch.autograd.functional.jacobian(lambda a: tc.inverse_dynamics(m, a, qd[0], qdd[0]), q[0])
    jr = jacrev(lambda a: tc.inverse_dynamics(m, a, qd[0], qdd[0]))(q[0])
    assert _rel(jr, ref, "jacrev vs autograd twin") < TOL_SAME
    vm = vmap(lambda a, b, c: tc.inverse_dynamics(m, a, b, c))(q, qd, qdd)
    assert _rel(vm, tc.inverse_dynamics(m, q, qd, qdd), "vmap vs batched call") < TOL_SAME
    jz = vmap(jacrev(lambda a, b, c: tc.zmp(m, a, b, c)))(q, qd, qdd)
    for i in range(3):
        with tc.gradient_mode("autograd"):
            r = torch.autograd.functional.jacobian(lambda a: tc.zmp(m, a, qd[i], qdd[i]), q[i])
        assert _rel(jz[i], r, "vmap(jacrev(zmp)) vs autograd twin") < TOL_SAME


def test_double_backward_raises_clearly():
    m = GRAD_MODELS["panda"]
    q = torch.zeros(m.nq, dtype=torch.float64, requires_grad=True)
    tau = tc.inverse_dynamics(m, q, torch.ones(m.nv, dtype=torch.float64), torch.zeros(m.nv, dtype=torch.float64))
    with pytest.raises(RuntimeError, match="double backward"):
        torch.autograd.grad(tau.sum(), q, create_graph=True)


def test_gradient_mode_validation():
    with pytest.raises(ValueError, match="gradient mode"):
        tc.set_gradient_mode("numeric")


def test_float32_jacobians_close_to_float64():
    m, _ = load_pair("talos")
    q, qd, qdd = (torch.tensor(x[0]) for x in random_state(m, 1, seed=11))
    J64 = tc.inverse_dynamics_jacobians(m, q, qd, qdd)
    J32 = tc.inverse_dynamics_jacobians(m, q.float(), qd.float(), qdd.float())
    for a, b in zip(J32, J64):
        assert a.dtype == torch.float32
        assert _rel(a, b, "float32 vs float64 torque Jacobians") < TOL_FLOAT32


def _to_pin_mjcf(m, pm, q, qd, qdd, mj):
    """State map for Pinocchio's MJCF models: spherical and free joints carry quaternions (x, y, z, w);
    hinge/slide coordinates are MuJoCo's qpos (ours are ``qpos - qpos0``, the ``ref`` offset)."""
    import mujoco
    qp, vp, ap = pin.neutral(pm), np.zeros(pm.nv), np.zeros(pm.nv)
    for name, jt in zip(m.joint_names, m.joint_types):
        s = m.q_slice(name)
        j = pm.joints[pm.getJointId(name)]
        iq, iv = j.idx_q, j.idx_v
        if jt in ("spherical", "free"):
            r = q[s][-3:]
            w, x, y, z = tc.so3.rotvec_to_quat(torch.as_tensor(r)).numpy()
            if jt == "free":
                qp[iq:iq + 3] = q[s][:3]
                iq += 3
            qp[iq:iq + 4] = [x, y, z, w]
        else:
            jid = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, name)
            qp[iq] = q[s][0] + mj.qpos0[mj.jnt_qposadr[jid]]
        vp[iv:iv + j.nv] = qd[s]
        ap[iv:iv + j.nv] = qdd[s]
    return qp, vp, ap


@pytest.mark.parametrize("seed,floating", [(0, False), (1, True), (2, False), (3, True), (4, True)])
def test_rnea_derivatives_random_mjcf_trees_vs_pinocchio(seed, floating, tmp_path):
    from mjcf_gen import random_mjcf_tree
    xml = random_mjcf_tree(seed, 7, joint_types=("ball", "hinge", "slide"), floating=floating, multi_joint=False)
    path = tmp_path / "tree.xml"
    path.write_text(xml)
    import mujoco
    mj = mujoco.MjModel.from_xml_path(str(path))
    m = tc.load_mjcf(str(path))
    pm = pin.buildModelFromMJCF(str(path))
    pm.gravity.linear = m.gravity.numpy()
    pd = pm.createData()
    assert "spherical" in m.joint_types
    P = v_perm(m, pm)
    q, qd, qdd = random_state(m, 4, seed=seed)
    for i in range(4):
        qp, vp, ap = _to_pin_mjcf(m, pm, q[i], qd[i], qdd[i], mj)
        tau_p = pin.rnea(pm, pd, qp, vp, ap)
        tau = tc.inverse_dynamics(m, torch.tensor(q[i]), torch.tensor(qd[i]), torch.tensor(qdd[i]))
        assert _rel(tau, tau_p[P], "random MJCF tau vs pin.rnea") < TOL_RNEA_DERIV
        _assert_rnea_derivatives(m, pm, pd, P, (q[i], qd[i], qdd[i]), (qp, vp, ap))


@pytest.mark.parametrize("frame,pin_frame", [("world", "LOCAL_WORLD_ALIGNED"), ("local", "LOCAL")])
def test_link_jacobian_matches_pinocchio(robot, frame, pin_frame):
    name, m, pm = robot
    pd = pm.createData()
    P = v_perm(m, pm)
    q, _, _ = random_state(m, 3, seed=12)
    J = tc.link_jacobian(m, torch.tensor(q), m.link_names[-1], frame=frame).numpy()
    offset = np.array([0.05, -0.02, 0.1])
    Jo = tc.link_jacobian(m, torch.tensor(q), m.link_names[-1], offset=offset, frame=frame).numpy()
    for i in range(3):
        qp, _, _ = to_pin(m, pm, q[i])
        pin.computeJointJacobians(pm, pd, qp)
        pin.updateFramePlacements(pm, pd)
        fid = pm.getFrameId(m.link_names[-1])
        Jp = pin.getFrameJacobian(pm, pd, fid, getattr(pin.ReferenceFrame, pin_frame))
        assert _rel(J[i], Jp[:, P], "link_jacobian vs getFrameJacobian") < TOL_GEOM_JAC
        # a point offset on the link: add a frame there
        f = pm.frames[fid]
        pm2 = pin.Model(pm)
        fid2 = pm2.addFrame(pin.Frame("probe", f.parentJoint, fid, f.placement * pin.SE3(np.eye(3), offset),
                                      pin.FrameType.OP_FRAME))
        pd2 = pm2.createData()
        pin.computeJointJacobians(pm2, pd2, qp)
        pin.updateFramePlacements(pm2, pd2)
        Jp2 = pin.getFrameJacobian(pm2, pd2, fid2, getattr(pin.ReferenceFrame, pin_frame))
        assert _rel(Jo[i], Jp2[:, P], "link_jacobian of an offset point vs getFrameJacobian") < TOL_GEOM_JAC


def test_link_jacobian_matches_pytorch_kinematics_and_is_differentiable():
    import pytorch_kinematics as pk
    from oracles import erd_path
    path = erd_path(ROBOTS["panda"][0])
    m = tc.load_urdf(path)
    chain = pk.build_serial_chain_from_urdf(open(path, "rb").read(), "panda_link8").to(dtype=torch.float64)
    q = torch.tensor(random_state(m, 5, seed=13)[0])
    names = chain.get_joint_parameter_names()
    idx = [m.q_slice(n).start for n in names]
    Jpk = chain.jacobian(q[:, idx])
    J = tc.link_jacobian(m, q, "panda_link8")[..., idx]
    # pytorch_kinematics parses URDF origins in float32 (measured: 2.0e-8 from ours): this is a consistency
    # check of conventions; the float64 oracle is Pinocchio above
    assert _rel(J, Jpk, "link_jacobian vs pytorch_kinematics") < 2e-6
    x = q[0].clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda a: tc.link_jacobian(m, a, "panda_link8"), (x,))
