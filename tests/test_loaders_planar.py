"""The native planar joint (``PLANAR``: q = [x, y, theta], qd = [vx, vy, omega] local) against Pinocchio's
``JointModelPlanar`` (as a URDF root joint and as an inner URDF joint, plane normal z), against an equivalent
prismatic-prismatic-revolute chain (any plane normal), finite differences of the poses (the velocity
convention), ``gradcheck`` (both backends) and the C++ kernels against the torch reference."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import oracles as O
import torch_cmtm as tc
from torch_cmtm import _cpp, _cpp_derivatives as cd
from torch_cmtm.model import planar_basis

import pinocchio as pin

RTOL = 1e-10
T = lambda *xs: tuple(torch.as_tensor(x, dtype=torch.float64) for x in xs)


def _rel(ours, ref):
    ours = ours.detach().numpy() if isinstance(ours, torch.Tensor) else np.asarray(ours)
    ref = np.asarray(ref)
    return float(np.abs(ours - ref).max() / max(float(np.abs(ref).max()), 1e-12))


def _with_planar_root(path):
    """The URDF of ``path`` with a planar joint ``root_joint`` (normal z) from a new massless link to its root."""
    with open(path, "rb") as fh:
        text = fh.read().decode("utf-8")
    _, links, joints, _ = tc.loaders.urdf.read_urdf(path)
    root = ({L["name"] for L in links} - {j["child"] for j in joints}).pop()
    extra = (f'<link name="planar_world"/><joint name="root_joint" type="planar"><parent link="planar_world"/>'
             f'<child link="{root}"/><axis xyz="0 0 1"/></joint>')
    i = text.rindex("</robot>")
    return text[:i] + extra + text[i:]


INNER = """<?xml version="1.0" encoding="utf-8"?>
<robot name="inner_planar">
  <link name="base"><inertial><mass value="2.0"/><origin xyz="0.01 -0.02 0.05"/>
    <inertia ixx="0.03" ixy="0" ixz="0" iyy="0.04" iyz="0" izz="0.05"/></inertial></link>
  <link name="l1"><inertial><mass value="1.2"/><origin xyz="0 0.1 0.02" rpy="0.1 0.2 0.3"/>
    <inertia ixx="0.02" ixy="0.001" ixz="0" iyy="0.01" iyz="0.002" izz="0.015"/></inertial></link>
  <link name="l2"><inertial><mass value="0.8"/><origin xyz="0.05 0 -0.03"/>
    <inertia ixx="0.01" ixy="0" ixz="0.001" iyy="0.012" iyz="0" izz="0.006"/></inertial></link>
  <link name="l3"><inertial><mass value="0.5"/><origin xyz="0 0 0.1"/>
    <inertia ixx="0.004" ixy="0" ixz="0" iyy="0.004" iyz="0" izz="0.001"/></inertial></link>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><origin xyz="0 0 0.2" rpy="0.3 -0.2 0.1"/>
    <axis xyz="0 1 0"/><limit lower="-3" upper="3" effort="10" velocity="5"/></joint>
  <joint name="jp" type="planar"><parent link="l1"/><child link="l2"/><origin xyz="0.1 0.3 0" rpy="0 0.4 0.2"/>
    <axis xyz="0 0 1"/></joint>
  <joint name="j3" type="continuous"><parent link="l2"/><child link="l3"/><origin xyz="0.1 0 0.1"/>
    <axis xyz="1 0 0"/></joint>
</robot>"""


def _pin_compare(m, pm, n_states, seed, backend):
    """tau, FK (poses, LOCAL v and a), mass matrix, RNEA derivatives and world link Jacobians vs Pinocchio."""
    pd = pm.createData()
    P = O.v_perm(m, pm)
    q, qd, qdd = O.random_state(m, n_states, seed=seed)
    tc.set_backend(backend)
    try:
        tau = tc.inverse_dynamics(m, *T(q, qd, qdd))
        fk = tc.forward_kinematics(m, *T(q, qd, qdd))
        H = tc.mass_matrix(m, T(q)[0])
        dq, dqd, _ = tc.inverse_dynamics_jacobians(m, *T(q, qd, qdd))
        last = m.link_names[-1]
        Jl = tc.link_jacobian(m, T(q)[0], last, frame="world")
    finally:
        tc.set_backend("auto")
    fid = pm.getFrameId(last, pin.BODY)
    for i in range(n_states):
        qp, vp, ap = O.to_pin(m, pm, q[i], qd[i], qdd[i])
        assert _rel(tau[i], pin.rnea(pm, pd, qp, vp, ap)[P]) < RTOL
        pin.computeRNEADerivatives(pm, pd, qp, vp, ap)
        assert _rel(dq[i], pd.dtau_dq[np.ix_(P, P)]) < RTOL
        assert _rel(dqd[i], pd.dtau_dv[np.ix_(P, P)]) < RTOL
        Hp = np.triu(pd.M) + np.triu(pd.M, 1).T
        assert _rel(H[i], Hp[np.ix_(P, P)]) < RTOL
        pin.forwardKinematics(pm, pd, qp, vp, ap)
        pin.updateFramePlacements(pm, pd)
        for li, name in enumerate(m.link_names):
            if name == "planar_world":  # the link _with_planar_root added (Pinocchio's universe)
                continue
            f = pm.getFrameId(name, pin.BODY)
            V, A = pin.getFrameVelocity(pm, pd, f, pin.LOCAL), pin.getFrameAcceleration(pm, pd, f, pin.LOCAL)
            assert _rel(fk.R[i, li], pd.oMf[f].rotation) < RTOL
            assert _rel(fk.p[i, li], pd.oMf[f].translation) < RTOL
            assert _rel(torch.cat((fk.v[i, li], fk.w[i, li])), V.vector) < RTOL
            assert _rel(torch.cat((fk.dv[i, li], fk.dw[i, li])), A.vector) < RTOL
        pin.computeJointJacobians(pm, pd, qp)
        Jp = pin.getFrameJacobian(pm, pd, fid, pin.LOCAL_WORLD_ALIGNED)[:, P]
        assert _rel(Jl[i], Jp) < RTOL


@pytest.mark.parametrize("backend", ["auto", "torch"])
@pytest.mark.parametrize("robot", ["panda_description/urdf/panda.urdf", "anymal_b_simple_description/robots/anymal.urdf"])
def test_planar_root_joint_vs_pinocchio(robot, backend):
    """A planar root joint (``pin.buildModelFromUrdf(path, pin.JointModelPlanar())``) = ours from the URDF
    with a planar joint ``root_joint`` to the root link."""
    path = O.erd_path(robot)
    m = tc.load_urdf(_with_planar_root(path))
    pm = pin.buildModelFromUrdf(path, pin.JointModelPlanar())
    assert m.joint_types[0] == "planar" and m.q_slice("root_joint") == slice(0, 3)
    assert (m.nq, m.nv) == (pm.nv, pm.nv) and pm.nq == pm.nv + 1
    _pin_compare(m, pm, 3, seed=3, backend=backend)


@pytest.mark.parametrize("floating", [False, True])
@pytest.mark.parametrize("backend", ["auto", "torch"])
def test_inner_planar_joint_vs_pinocchio(backend, floating, tmp_path):
    """Pinocchio's URDF parser reads an inner planar joint (normal z) too."""
    path = tmp_path / "inner.urdf"
    path.write_text(INNER)
    m = tc.load_urdf(path, floating_base=floating)
    assert m.joint_types[-3:] == ["revolute", "planar", "revolute"] and m.nv == 5 + 6 * floating
    pm = pin.buildModelFromUrdf(str(path), *([pin.JointModelFreeFlyer()] if floating else []))
    _pin_compare(m, pm, 4, seed=5 + floating, backend=backend)


# ---------------------------------------------------------------------------------------------- any normal
NORMALS = [(0, 0, 1), (0, 0, -1), (1, 0, 0), (0, 1, 0), (0.1, -0.95, 0.2), (0.3, 0.5, -0.8)]


def _planar_pair(n, floating=False):
    """(planar model, prismatic-prismatic-revolute twin) with the same links, origins and inertias."""
    rot = lambda r: tc.so3.exp(torch.tensor(r, dtype=torch.float64)).numpy()
    n = np.asarray(n, dtype=np.float64) / np.linalg.norm(n)
    u1, u2 = planar_basis(n)
    R0, p0 = rot((0.2, -0.1, 0.4)), np.array([0.1, -0.2, 0.3])

    def common(b):
        b.add_link("base", mass=1.5, com=(0.0, 0.02, 0.1), inertia=np.diag([0.02, 0.03, 0.04]))
        b.add_link("c", mass=1.1, com=(0.05, -0.03, 0.02), inertia=[[0.02, 0.001, 0], [0.001, 0.01, 0.002],
                                                                    [0, 0.002, 0.015]])
        b.add_link("d", mass=0.6, com=(0, 0, 0.1), inertia=np.diag([0.004, 0.005, 0.002]))
        b.add_joint("jd", "revolute", "c", "d", xyz=(0.0, 0.2, 0.1), rot=rot((0.3, 0, 0.2)), axis=(1, 0.5, 0))

    a = tc.ModelBuilder(name="planar")
    common(a)
    a.add_joint("jp", "planar", "base", "c", xyz=p0, rot=R0, axis=n)
    b = tc.ModelBuilder(name="ppr")
    common(b)
    b.add_link("h1", hidden=True).add_link("h2", hidden=True)
    b.add_joint("px", "prismatic", "base", "h1", xyz=p0, rot=R0, axis=u1)
    b.add_joint("py", "prismatic", "h1", "h2", axis=u2)
    b.add_joint("pz", "revolute", "h2", "c", axis=n)
    return a.build(floating_base=floating), b.build(floating_base=floating)


def _to_ppr(ma, mb, q, qd, qdd):
    """PPR coordinates of a planar state: same q, qd_xy = R2 v, qdd_xy = R2 a + omega R2' v."""
    s = ma.q_slice("jp")
    qb, qdb, qddb = q.clone(), qd.clone(), qdd.clone()
    th, w = q[..., s.start + 2], qd[..., s.start + 2]
    c, sn = torch.cos(th), torch.sin(th)
    vx, vy = qd[..., s.start], qd[..., s.start + 1]
    ax, ay = qdd[..., s.start], qdd[..., s.start + 1]
    qdb[..., s.start], qdb[..., s.start + 1] = c * vx - sn * vy, sn * vx + c * vy
    qddb[..., s.start] = c * ax - sn * ay + w * (-sn * vx - c * vy)
    qddb[..., s.start + 1] = sn * ax + c * ay + w * (c * vx - sn * vy)
    perm = [mb.q_slice(n).start for n in ("px", "py", "pz")]
    out = []
    for x in (qb, qdb, qddb):
        y = torch.empty_like(x)
        for name in ma.joint_names:
            if name == "jp":
                y[..., perm] = x[..., s]
            else:
                y[..., mb.q_slice(name)] = x[..., ma.q_slice(name)]
        out.append(y)
    return out, perm


@pytest.mark.parametrize("backend", ["auto", "torch"])
@pytest.mark.parametrize("floating", [False, True])
@pytest.mark.parametrize("n", NORMALS)
def test_planar_any_normal_equals_ppr_chain(n, floating, backend):
    """Poses and LOCAL twists/accelerations of every link, torques (tau_xy = R2^T tau_ppr_xy by power
    balance) and the external wrench equal those of the prismatic-prismatic-revolute twin."""
    ma, mb = _planar_pair(n, floating)
    assert ma.nv == mb.nv and set(ma.link_names) == set(mb.link_names)
    q, qd, qdd = T(*O.random_state(ma, 5, seed=11))
    (qb, qdb, qddb), perm = _to_ppr(ma, mb, q, qd, qdd)
    tc.set_backend(backend)
    try:
        fa, fb = tc.forward_kinematics(ma, q, qd, qdd), tc.forward_kinematics(mb, qb, qdb, qddb)
        ta, tb = tc.inverse_dynamics(ma, q, qd, qdd), tc.inverse_dynamics(mb, qb, qdb, qddb)
        Fa, Fb = tc.external_wrench(ma, q, qd, qdd), tc.external_wrench(mb, qb, qdb, qddb)
    finally:
        tc.set_backend("auto")
    ib = [mb.link(x) for x in ma.link_names]
    for k in ("R", "p", "v", "w", "dv", "dw"):
        assert _rel(getattr(fa, k), getattr(fb, k)[:, ib]) < RTOL, k
    s = ma.q_slice("jp")
    th = q[:, s.start + 2]
    c, sn = torch.cos(th), torch.sin(th)
    tx, ty = tb[:, perm[0]], tb[:, perm[1]]
    want = ta.clone()
    want[:, s.start], want[:, s.start + 1], want[:, s.start + 2] = c * tx + sn * ty, -sn * tx + c * ty, tb[:, perm[2]]
    for name in ma.joint_names:
        if name != "jp":
            want[:, ma.q_slice(name)] = tb[:, mb.q_slice(name)]
    assert _rel(ta, want) < RTOL
    assert _rel(Fa, Fb) < RTOL


def test_planar_basis_rule():
    """(u1, u2, n) right-handed and orthonormal; n = z gives (x, y) (Pinocchio); both branches."""
    for n in NORMALS + [(0, 0.99, 0.1), (0.42, 0.9, 0.1)]:
        n = np.asarray(n, float) / np.linalg.norm(n)
        u1, u2 = planar_basis(n)
        B = np.stack((u1, u2, n), 1)
        assert np.abs(B.T @ B - np.eye(3)).max() < 1e-15 and abs(np.linalg.det(B) - 1) < 1e-15
    u1, u2 = planar_basis(np.array([0.0, 0.0, 1.0]))
    assert np.array_equal(u1, [1, 0, 0]) and np.array_equal(u2, [0, 1, 0])


@pytest.mark.parametrize("n", [(0, 0, 1), (0.1, -0.95, 0.2), (0.3, 0.5, -0.8)])
def test_planar_velocity_convention_finite_differences(n):
    """qd = [R2(theta)^T (x_dot, y_dot); theta_dot] is the LOCAL twist of the child: central differences of
    the child's pose along q(t) = q + t (x_dot, y_dot, theta_dot) give the twist forward_kinematics reports."""
    ma, _ = _planar_pair(n)
    q = T(O.random_state(ma, 1, seed=4)[0][0])[0]
    s = ma.q_slice("jp")
    rate = torch.tensor([0.7, -1.3, 0.9], dtype=torch.float64)
    th = q[s.start + 2]
    R2t = torch.tensor([[torch.cos(th), torch.sin(th)], [-torch.sin(th), torch.cos(th)]], dtype=torch.float64)
    qd = torch.zeros(ma.nv, dtype=torch.float64)
    qd[s.start:s.start + 2], qd[s.start + 2] = R2t @ rate[:2], rate[2]
    qdot = torch.zeros(ma.nq, dtype=torch.float64)
    qdot[s] = rate
    h = 1e-6
    c = ma.link("c")
    fp, fm, f0 = (tc.forward_kinematics(ma, q + k * h * qdot) for k in (1, -1, 0))
    dR, dp = (fp.R[c] - fm.R[c]) / (2 * h), (fp.p[c] - fm.p[c]) / (2 * h)
    w = tc.so3.vex(f0.R[c].T @ dR)
    v = f0.R[c].T @ dp
    fk = tc.forward_kinematics(ma, q, qd)
    assert _rel(fk.v[c], v) < 1e-8 and _rel(fk.w[c], w) < 1e-8
    assert _rel(fk.w[c], rate[2] * torch.as_tensor(n, dtype=torch.float64) / np.linalg.norm(n)) < 1e-12


# ---------------------------------------------------------------------------------------------- gradients
def _small(n=(0.3, 0.5, -0.8)):
    return _planar_pair(n, floating=True)[0]


@pytest.mark.parametrize("backend", ["auto", "torch"])
def test_planar_gradcheck(backend):
    """Analytic backward (coordinates [x, y, theta] of q) of inverse dynamics, the external wrench and the
    link kinematics: gradcheck in float64; the autograd twin gives the same gradients."""
    m = _small()
    q, qd, qdd = (x.requires_grad_() for x in T(*O.random_state(m, 2, seed=8)))
    tc.set_backend(backend)
    try:
        fns = {
            "tau": lambda a, b, c: tc.inverse_dynamics(m, a, b, c),
            "F": lambda a, b, c: tc.external_wrench(m, a, b, c),
            "fk": lambda a, b, c: tuple(tc.forward_kinematics(m, a, b, c)),
            "com": lambda a, b, c: tc.center_of_mass(m, a, b, c),
        }
        for name, f in fns.items():
            assert torch.autograd.gradcheck(f, (q, qd, qdd), eps=1e-6, atol=1e-7, rtol=1e-6), name
            out = f(q, qd, qdd)
            out = out if isinstance(out, tuple) else (out,)
            w = [torch.randn_like(o) for o in out]
            ga = torch.autograd.grad(sum((o * wi).sum() for o, wi in zip(out, w)), (q, qd, qdd))
            with tc.gradient_mode("autograd"):
                out2 = f(q, qd, qdd)
                out2 = out2 if isinstance(out2, tuple) else (out2,)
                gb = torch.autograd.grad(sum((o * wi).sum() for o, wi in zip(out2, w)), (q, qd, qdd))
            for x, y in zip(ga, gb):
                assert _rel(x, y) < 1e-11, name
    finally:
        tc.set_backend("auto")


def test_planar_jacobians_coordinates_finite_differences():
    """tangent=False Jacobians (w.r.t. [x, y, theta]) equal central differences of inverse dynamics."""
    m = _small()
    q, qd, qdd = T(*O.random_state(m, 1, seed=9))
    dq, _, _ = tc.inverse_dynamics_jacobians(m, q, qd, qdd, tangent=False)
    h = 1e-6
    fd = torch.stack([(tc.inverse_dynamics(m, q + h * e, qd, qdd) - tc.inverse_dynamics(m, q - h * e, qd, qdd))
                      / (2 * h) for e in torch.eye(m.nq, dtype=torch.float64)], -1)
    assert _rel(dq, fd) < 1e-7
    Jl = tc.link_state_jacobians(m, q, qd, qdd, tangent=False)
    assert Jl.shape[-1] == m.nq


@pytest.mark.skipif(not (_cpp.available() and cd.available()), reason="C++ extension not available")
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_planar_cpp_matches_torch(dtype):
    """Every C++ kernel with a planar joint (general normal, both planar_basis branches) equals the torch
    reference: forward states, rnea, wrench, mass matrix, full Jacobians, VJPs, coordinate map."""
    from torch_cmtm.algorithms import derivatives as der
    from torch_cmtm.algorithms import dynamics as dyn
    from torch_cmtm.algorithms.kinematics import body_states
    from torch_cmtm.autograd import tangent_to_coordinate_grad

    tol = 1e-12 if dtype == torch.float64 else 2e-4
    for n in ((0.3, 0.5, -0.8), (0.1, -0.95, 0.2)):
        m = _small(n).to(dtype)
        q, qd, qdd = (x.to(dtype) for x in T(*O.random_state(m, 4, seed=12)))
        ba = torch.tensor([0, 0, 9.81, 0, 0, 0], dtype=dtype)
        bs_c, fr_c = _cpp.forward(m, q, qd, qdd, ba, True)
        bs_t = body_states(m, q, qd, qdd, ba.expand(4, 6))
        fr_t = dyn.body_forces(m, bs_t)
        for x, y in zip(tuple(bs_c) + tuple(fr_c), tuple(bs_t) + tuple(fr_t)):
            assert _rel(x.double(), y.double()) < tol
        assert _rel(_cpp.rnea(m, q, qd, qdd, ba), dyn.torques_from(m, fr_t.fj)) < tol
        assert _rel(_cpp.mass_matrix(m, q), dyn.mass_matrix_from(m, body_states(m, q, 0 * qd, 0 * qd, 0 * ba.expand(4, 6)))) < tol
        J_c = cd.dynamics_jacobians(m, bs_t, fr_t, qd)
        J_t = der.dynamics_jacobians(m, bs_t, fr_t, qd)
        for x, y in zip(J_c, J_t):
            assert _rel(x, y) < tol
        assert _rel(cd.state_jacobians(m, bs_t, qd), der.state_jacobians(m, bs_t, qd)) < tol
        g_tau, g_F = torch.randn(4, m.nv, dtype=dtype), torch.randn(4, 6, dtype=dtype)
        for x, y in zip(cd.dynamics_vjp(m, bs_t, fr_t, qd, g_tau, g_F), der.dynamics_vjp(m, bs_t, fr_t, qd, g_tau, g_F)):
            assert _rel(x, y) < tol
        g = torch.randn(4, m.nv, dtype=dtype)
        tc.set_backend("torch")
        try:
            ref = tangent_to_coordinate_grad(m, q, g)
        finally:
            tc.set_backend("auto")
        assert _rel(cd.coordinate_grad(m, q, g), ref) < tol


# ---------------------------------------------------------------------------------------------- the rest
def test_planar_trajectory_velocities():
    """JointTrajectory on a planar joint: qd and qdd are what forward kinematics needs to reproduce the
    LOCAL twist and acceleration obtained by differentiating the curve's poses in time."""
    from torch_cmtm.trajectory import JointTrajectory, Polynomial

    m = _small((0, 0, 1))
    g = torch.Generator().manual_seed(3)
    curve = Polynomial(m.nq, 4, t_span=(0.0, 1.0), init=0.5 * torch.randn(5, m.nq, generator=g, dtype=torch.float64))
    traj = JointTrajectory(m, curve)
    h = 1e-4
    t = torch.tensor([0.4 - h, 0.4, 0.4 + h], dtype=torch.float64)
    with torch.no_grad():
        q, qd, qdd = traj(t)
        fk = tc.forward_kinematics(m, q, qd, qdd)
    c = m.link("c")
    R, p = fk.R[:, c], fk.p[:, c]
    w = tc.so3.vex(R[1].T @ (R[2] - R[0]) / (2 * h))
    v = R[1].T @ (p[2] - p[0]) / (2 * h)
    assert _rel(fk.w[1, c], w) < 1e-7 and _rel(fk.v[1, c], v) < 1e-7
    tw = torch.cat((fk.v[:, c], fk.w[:, c]), -1)
    acc = (tw[2] - tw[0]) / (2 * h)  # body-frame derivative of the body twist
    assert _rel(torch.cat((fk.dv[1, c], fk.dw[1, c])), acc) < 1e-6


def test_planar_structure_repr_and_reroot():
    m = tc.load_urdf(INNER)
    assert tc.PLANAR == 5 and m.jtype[m._body_of_joint("jp")] == tc.PLANAR
    assert "1 planar" in repr(m) and m.q_slice("jp") == slice(1, 4)
    assert torch.equal(m.axis[m._body_of_joint("jp")], torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    with pytest.raises(tc.ModelError, match="cannot re-root across planar joint 'jp'"):
        tc.load_urdf(INNER, root_link="l3")
    mr = tc.load_urdf(INNER, root_link="l1")  # not across the planar joint: fine
    assert mr.root_link == "l1" and "planar" in mr.joint_types
