"""Models without moving joints (``nv == 0``): one rigid body, all-fixed trees, MJCF without joints.

Every public function works there (empty outputs of the right shape, link poses, CoM, the external
wrench of the static body), on both backends, batched and with gradients; oracles: Pinocchio (the body
merged into its universe; a free body with ``floating_base=True``) and MuJoCo."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import oracles as O
import torch_cmtm as tc

import pinocchio as pin

BOX = """<robot name="box"><link name="box">
  <inertial><origin xyz="0.05 -0.02 0.1" rpy="0.2 0.1 -0.3"/><mass value="2.5"/>
  <inertia ixx="0.03" ixy="0.001" ixz="-0.002" iyy="0.04" iyz="0.003" izz="0.05"/></inertial>
  <visual><geometry><box size="0.1 0.2 0.3"/></geometry></visual></link></robot>"""
FIXED_TREE = """<robot name="welded">
  <link name="a"><inertial><mass value="1.0"/><origin xyz="0 0 0.1"/>
    <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial></link>
  <link name="b"><inertial><mass value="0.5"/><origin xyz="0.1 0 0"/>
    <inertia ixx="0.002" ixy="0" ixz="0" iyy="0.003" iyz="0" izz="0.004"/></inertial></link>
  <link name="c"/>
  <joint name="ab" type="fixed"><parent link="a"/><child link="b"/><origin xyz="0 0.2 0.3" rpy="0.1 0.2 0.3"/></joint>
  <joint name="bc" type="fixed"><parent link="b"/><child link="c"/><origin xyz="0.4 0 0" rpy="0 0 1"/></joint>
</robot>"""

PUBLIC = ("forward_kinematics", "inverse_dynamics", "joint_forces", "external_wrench", "zmp", "center_of_mass",
          "mass_matrix", "bias_forces", "inverse_dynamics_jacobians", "external_wrench_jacobians", "zmp_jacobians",
          "link_state_jacobians", "center_of_mass_jacobians", "link_jacobian")


def _call(name, m, q):
    qd = torch.zeros_like(q)
    if name in ("mass_matrix",):
        return getattr(tc, name)(m, q)
    if name == "bias_forces":
        return tc.bias_forces(m, q, qd)
    if name == "link_jacobian":
        return tc.link_jacobian(m, q, m.link_names[-1])
    if name == "center_of_mass":
        return tc.center_of_mass(m, q, qd, qd)
    return getattr(tc, name)(m, q, qd, qd)


def _flat(out):
    if isinstance(out, torch.Tensor):
        return [out]
    return [t for x in out for t in _flat(x)]


@pytest.fixture(params=["box", "fixed_tree", "mjcf"])
def model(request):
    if request.param == "mjcf":
        return tc.load_mjcf("""<mujoco model="static"><worldbody><body name="b" pos="0.1 0.2 1" euler="0.1 0.2 0.3">
            <inertial pos="0 0 0.1" mass="1.5" diaginertia="0.1 0.2 0.3"/><site name="tip" pos="0 0 0.5"/>
            </body></worldbody></mujoco>""")
    return tc.load_urdf(BOX if request.param == "box" else FIXED_TREE)


@pytest.mark.parametrize("backend", ["auto", "torch"])
@pytest.mark.parametrize("batch", [(), (3,), (2, 2)])
def test_every_public_function_at_nv0(model, backend, batch):
    """Right shapes, finite values, identical on both backends' shapes; ZMP and CoM defined (mass > 0)."""
    assert model.nq == model.nv == 0
    q = torch.zeros(batch + (0,), dtype=torch.float64)
    tc.set_backend(backend)
    try:
        outs = {name: _call(name, model, q) for name in PUBLIC}
    finally:
        tc.set_backend("auto")
    L, nb = len(model.link_names), model.nb
    assert outs["forward_kinematics"].R.shape == batch + (L, 3, 3)
    assert outs["inverse_dynamics"].shape == batch + (0,)
    assert outs["bias_forces"].shape == batch + (0,)
    assert outs["mass_matrix"].shape == batch + (0, 0)
    assert outs["external_wrench"].shape == batch + (6,) and outs["zmp"].shape == batch + (2,)
    assert all(x.shape == batch + (nb, 6) for x in outs["joint_forces"])
    assert [x.shape for x in outs["inverse_dynamics_jacobians"]] == [batch + (0, 0)] * 3
    assert [x.shape for x in outs["external_wrench_jacobians"]] == [batch + (6, 0)] * 3
    assert [x.shape for x in outs["zmp_jacobians"]] == [batch + (2, 0)] * 3
    assert outs["link_state_jacobians"].shape == batch + (L, 3, 18, 0)
    assert [x.shape for x in outs["center_of_mass_jacobians"]] == [batch + (3, 3, 0)] * 3
    assert outs["link_jacobian"].shape == batch + (6, 0)
    for name, out in outs.items():
        assert all(bool(torch.isfinite(t).all()) for t in _flat(out)), name
    # a static body: the ZMP is the CoM's ground projection, the wrench holds the weight
    c = outs["center_of_mass"][0]
    m = model.total_mass
    torch.testing.assert_close(outs["zmp"], c[..., :2], atol=1e-12, rtol=0)
    F = outs["external_wrench"]
    torch.testing.assert_close(F[..., :3], torch.tensor([0, 0, 9.81 * m], dtype=torch.float64).expand_as(F[..., :3]),
                               atol=1e-12, rtol=0)
    torch.testing.assert_close(F[..., 3:], torch.linalg.cross(c, F[..., :3]), atol=1e-12, rtol=0)


@pytest.mark.parametrize("backend", ["auto", "torch"])
def test_nv0_gradients(model, backend):
    """Gradients flow (to empty tensors) through every differentiable output. (In the autograd twin the
    outputs do not depend on the empty inputs at all, so autograd records nothing: no graph to check.)"""
    tc.set_backend(backend)
    try:
        for mode in ("analytic", "autograd"):
            with tc.gradient_mode(mode):
                q = torch.zeros(4, 0, dtype=torch.float64, requires_grad=True)
                qd, qdd = torch.zeros(4, 0, dtype=torch.float64, requires_grad=True), torch.zeros(4, 0, dtype=torch.float64,
                                                                                                   requires_grad=True)
                fk = tc.forward_kinematics(model, q, qd, qdd)
                loss = (tc.inverse_dynamics(model, q, qd, qdd).sum() + tc.external_wrench(model, q, qd, qdd).sum()
                        + tc.zmp(model, q, qd, qdd).sum() + fk.p.sum() + fk.R.sum()
                        + tc.center_of_mass(model, q).sum())
                assert torch.isfinite(loss)
                if mode == "autograd" and not loss.requires_grad:
                    continue
                g = torch.autograd.grad(loss, (q, qd, qdd), allow_unused=True)
                assert all(x is None or x.shape == (4, 0) for x in g)
    finally:
        tc.set_backend("auto")


def test_nv0_against_pinocchio(tmp_path):
    """Link poses, CoM and the external wrench of the static models equal Pinocchio's (the bodies merged
    into its universe)."""
    for name, xml in (("box", BOX), ("welded", FIXED_TREE)):
        path = tmp_path / f"{name}.urdf"
        path.write_text(xml)
        m, pm = tc.load_urdf(path), pin.buildModelFromUrdf(str(path))
        assert pm.nv == 0 and m.nv == 0
        pd = pm.createData()
        qp = pin.neutral(pm)
        errs = O.compare_with_pinocchio(m, pm, 1, seed=0)
        assert max(errs.values()) < 1e-12, errs
        pin.rnea(pm, pd, qp, np.zeros(0), np.zeros(0))
        z = torch.zeros(0, dtype=torch.float64)
        assert O.rel_err(tc.external_wrench(m, z, z, z), O.pin_external_wrench(pm, pd)) < 1e-12
        # all the mass is in Pinocchio's universe (its centerOfMass divides by the zero mass of the rest)
        assert abs(pm.inertias[0].mass - m.total_mass) < 1e-12
        assert O.rel_err(tc.center_of_mass(m, z), pm.inertias[0].lever) < 1e-12


def test_one_body_floating_base_is_a_free_body(tmp_path):
    """``floating_base=True`` on a one-body file: a 6-dof free body, equal to Pinocchio's free-flyer model
    (torques = the body's wrench, poses, LOCAL velocities and accelerations), and Newton-Euler by hand."""
    path = tmp_path / "box.urdf"
    path.write_text(BOX)
    m = tc.load_urdf(path, floating_base=True)
    assert (m.nq, m.nv, m.joint_types) == (6, 6, ["free"])
    pm = pin.buildModelFromUrdf(str(path), pin.JointModelFreeFlyer())
    errs = O.compare_with_pinocchio(m, pm, 4, seed=1)
    assert max(errs.values()) < 1e-12, errs
    # Newton-Euler of one body: tau = M a - [v .]^T M v - M B g in the body frame
    q, qd, qdd = (torch.as_tensor(x) for x in O.random_state(m, 3, seed=2))
    tau = tc.inverse_dynamics(m, q, qd, qdd)
    M = m.M[0]
    R = tc.so3.exp(q[:, 3:])
    g_body = (R.transpose(-1, -2) @ torch.tensor([0, 0, -9.81], dtype=torch.float64)[:, None])[..., 0]
    a = qdd - torch.cat((g_body, torch.zeros_like(g_body)), -1)
    want = (M @ a[..., None])[..., 0] - tc.spatial.cross_force_dual(qd, (M @ qd[..., None])[..., 0])
    torch.testing.assert_close(tau, want, atol=1e-12, rtol=0)
    H = tc.mass_matrix(m, q)
    torch.testing.assert_close(H, M.expand(3, 6, 6), atol=1e-12, rtol=0)


def test_mjcf_without_joints_against_mujoco():
    """An MJCF with static bodies only (nv = 0): body and site poses equal MuJoCo's xpos/xmat; an empty
    world (no bodies) loads too, with no mass (CoM refuses with a clear error)."""
    import mujoco
    xml = """<mujoco><worldbody><body name="b" pos="0.1 0.2 1" euler="0.1 0.2 0.3">
      <inertial pos="0 0 0.1" mass="1.5" diaginertia="0.1 0.2 0.3"/><site name="tip" pos="0 0 0.5"/>
      <body name="c" pos="0 1 0" quat="0.9 0.1 0.3 0.2"><geom type="sphere" size="0.1"/></body></body>
      </worldbody></mujoco>"""
    mj = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(mj)
    mujoco.mj_forward(mj, d)
    m = tc.load_mjcf(mj)
    assert m.nv == mj.nv == 0
    fk = tc.forward_kinematics(m, torch.zeros(0, dtype=torch.float64))
    for i, n in enumerate(["world", "b", "c"]):
        assert O.rel_err(fk.p[m.link(n)], d.xpos[i]) < 1e-12 and O.rel_err(fk.R[m.link(n)], d.xmat[i].reshape(3, 3)) < 1e-12
    assert O.rel_err(fk.p[m.link("tip")], d.site_xpos[0]) < 1e-12
    empty = tc.load_mjcf("<mujoco/>")
    assert (empty.nb, empty.nv) == (1, 0)
    assert tc.inverse_dynamics(empty, *([torch.zeros(0, dtype=torch.float64)] * 3)).shape == (0,)
    with pytest.raises(ValueError, match="has no mass"):
        tc.center_of_mass(empty, torch.zeros(0, dtype=torch.float64))
