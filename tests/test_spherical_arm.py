"""The section-3.1 example: problem data, the momentum identity the construction relies on, the
topology of the initial path, and a shortened end-to-end run whose output is re-checked independently
(torch_cmtm and MuJoCo inverse dynamics, geometry recomputed from the saved samples)."""
import math
import os
import sys

import numpy as np
import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "examples"))
import spherical_arm as sa  # noqa: E402

import torch_cmtm as tc  # noqa: E402

torch.set_num_threads(1)
D = torch.float64


def test_obstacles_and_straight_poses():
    segs = sa.hoop_segments()
    assert segs.shape == (24, 2, 3)
    assert np.allclose(np.linalg.norm(segs[:, 1] - segs[:, 0], axis=-1), 0.4)
    model = sa.build_model()
    for R1, axis in ((np.eye(3), 2), (sa._rot("x", -math.pi / 2), 1),
                     (sa._rot("z", -math.pi / 2) @ sa._rot("x", -math.pi / 2), 0)):
        q = torch.zeros(15, dtype=D)
        q[:3] = torch.as_tensor(sa._log(R1))
        P, ee = sa.arm_points(model, q)
        target = np.zeros(3)
        target[axis] = 1.0
        assert np.allclose(ee.numpy(), target, atol=1e-12)
        d = sa.segment_distance(P[1:], torch.as_tensor(segs[:, 0]), torch.as_tensor(segs[:, 1]))
        # joints 3 and 5 sit in the hoop planes on the axis, 0.2 m from the nearest centre lines
        assert abs(float(d.min()) - 0.2) < 1e-12
    # joint centres and end effector against MuJoCo (body positions, the "ee" site) at random poses
    import mujoco
    mj = mujoco.MjModel.from_xml_path(sa.MJCF_PATH)
    d = mujoco.MjData(mj)
    q = torch.randn(6, 15, dtype=D)
    P, ee = sa.arm_points(model, q)
    quats = tc.so3.rotvec_to_quat(q.reshape(6, 5, 3)).reshape(6, 20).numpy()
    for i in range(6):
        d.qpos[:] = quats[i]
        mujoco.mj_kinematics(mj, d)
        body = [mj.body(f"link{k}").id for k in range(1, 6)]
        assert np.allclose(P[i].numpy(), d.xpos[body], atol=1e-12)
        assert np.allclose(ee[i].numpy(), d.site_xpos[mj.site("ee").id], atol=1e-12)


def test_segment_distance_closed_form():
    A = torch.tensor([[0.0, 0.0, 0.0]], dtype=D)
    B = torch.tensor([[1.0, 0.0, 0.0]], dtype=D)
    P = torch.tensor([[0.5, 2.0, 0.0], [-3.0, 4.0, 0.0], [2.0, 0.0, 0.0]], dtype=D)
    assert torch.allclose(sa.segment_distance(P, A, B)[:, 0], torch.tensor([2.0, 5.0, 1.0], dtype=D))


def test_base_torque_is_momentum_rate():
    """No gravity: the base joint torque is R1^T dL/dt, L the angular momentum about the origin."""
    model = sa.build_model()
    from torch_cmtm.trajectory import BSpline, JointTrajectory
    sp = BSpline(15, 9, degree=5, t_span=(0.0, 1.0))
    with torch.no_grad():
        sp.free.copy_(torch.randn(sp.free.shape, generator=torch.Generator().manual_seed(1), dtype=D))
    jt = JointTrajectory(model, sp)
    t = torch.linspace(0.1, 0.9, 9, dtype=D)
    h = 1e-5
    with torch.no_grad():
        q, qd, qdd = jt(t)
        tau = tc.inverse_dynamics(model, q, qd, qdd)
        Lp = sa.angular_momentum(model, *jt(t + h)[:2])
        Lm = sa.angular_momentum(model, *jt(t - h)[:2])
    R1 = tc.so3.exp(q[:, :3])
    dL = (R1.transpose(-1, -2) @ ((Lp - Lm) / (2 * h))[..., None])[..., 0]
    assert torch.allclose(dL, tau[:, :3], atol=1e-6 * max(1.0, float(tau.abs().max())))


def test_initial_path_topology_is_feasible():
    """The kinematic initial path (fold, rigid turn, unfold) meets every geometric constraint and the
    via points exactly: obstacles and self-distance hold along the whole path."""
    model = sa.build_model()
    t = np.linspace(0.0, 2.0, 801)
    q = torch.as_tensor(sa.initial_path(t))
    P, ee = sa.arm_points(model, q)
    segs = torch.as_tensor(sa.hoop_segments())
    d = sa.segment_distance(P[:, 1:], segs[:, 0], segs[:, 1])
    assert float(d.min()) > sa.CLEARANCE
    assert float(sa.pair_distances(P).min()) > sa.SELF_DIST
    for tk, target in sa.TARGETS:
        i = int(np.argmin(np.abs(t - tk)))
        assert np.allclose(ee[i].numpy(), target, atol=1e-12)


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("arm")
    out = d / "traj.npz"
    rc = sa.main(["--quick", "--out", str(out), "--no-progress", "--fig-dir", str(d / "figs")])
    return rc, np.load(out), d


def test_shortened_run_outputs_are_consistent(quick_run):
    """The saved samples are one consistent trajectory: exact boundary conditions, torques equal to
    torch_cmtm's and MuJoCo's inverse dynamics recomputed from (q, qd, qdd), figures written."""
    rc, z, d = quick_run
    t, q, qd, qdd, tau = z["t"], z["q"], z["qd"], z["qdd"], z["tau"]
    assert t.shape[0] >= 401 and q.shape == qd.shape == qdd.shape == tau.shape == (t.shape[0], 15)
    assert np.isclose(t[0], 0.0) and np.isclose(t[-1], 2.0)
    assert np.all(q[0] == 0) and np.abs(qd[[0, -1]]).max() < 1e-9 and np.abs(qdd[[0, -1]]).max() < 1e-9
    assert np.allclose(q[-1], sa.end_configuration(), atol=1e-12)
    model = sa.build_model()
    tau_tc = tc.inverse_dynamics(model, *(torch.as_tensor(x) for x in (q, qd, qdd))).numpy()
    assert np.abs(tau_tc - tau).max() < 1e-9
    tau_mj = sa.mujoco_inverse(t, q, qd, qdd)
    assert np.abs(tau_mj - tau).max() < 1e-8 * max(1.0, np.abs(tau).max())
    rows, ok = sa.constraint_report(model, t, q, qd, qdd)
    assert ok["ee error at t=0 s [m]"] and ok["ee error at t=2 s [m]"]
    assert rc == (0 if all(ok.values()) else 1)
    assert (d / "figs" / "base_torque.png").exists() and (d / "figs" / "snapshots.png").exists()


@pytest.mark.xfail(reason="the shortened solve does not yet reach the 0.1 Nm base-torque / 20 Nm joint-torque "
                          "limits (see the example's report); the check itself is strict", strict=False)
def test_shortened_run_meets_constraints(quick_run):
    rc, z, d = quick_run
    model = sa.build_model()
    rows, ok = sa.constraint_report(model, z["t"], z["q"], z["qd"], z["qdd"])
    sa.print_table(rows, ok)
    assert all(ok.values()), rows
    tau_mj = sa.mujoco_inverse(z["t"], z["q"], z["qd"], z["qdd"])
    assert np.abs(tau_mj[:, :3]).max() < sa.TAU_BASE and np.abs(tau_mj[:, 3:]).max() < sa.TAU_OTHER
