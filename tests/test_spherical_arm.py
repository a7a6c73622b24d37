"""The section-3.1 example (examples/spherical_arm.py): problem data and geometry against MuJoCo, the
momentum identity the construction relies on, the zero-momentum connection (angular momentum ~0, base
torque ~0 by torch_cmtm and by MuJoCo), the Magnus integration of the base against a fine reference,
and a shortened end-to-end run.

The full solve from random starts is the README command (``python examples/spherical_arm.py``, well
under 90 s on this 2-core machine); the end-to-end test here polishes its stored result
(``examples/data/spherical_arm_shape.pt``, written by that command's ``--save-shape``) through the
example's own final stage (``--quick``) and asserts every constraint on the saved output, recomputed
independently (torch_cmtm and MuJoCo inverse dynamics, MuJoCo kinematics, distances from scratch)."""
import os

import mujoco
import numpy as np
import pytest
import torch

import torch_cmtm as tc
from torch_cmtm import so3

from example_modules import load_example

sa = load_example("spherical_arm")
torch.set_num_threads(1)
D = torch.float64


@pytest.fixture(scope="module")
def model():
    return sa.build_model()


def _mj():
    mj = mujoco.MjModel.from_xml_path(sa.MJCF_PATH)
    mj.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT | mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    return mj, mujoco.MjData(mj)


def _mj_points(q):
    """Joint centres (T, 5, 3) and end effector (T, 3) by MuJoCo's kinematics."""
    mj, d = _mj()
    T = len(q)
    quats = so3.rotvec_to_quat(torch.as_tensor(q).reshape(T, 5, 3)).numpy().reshape(T, 20)
    body = [mj.body(f"link{k}").id for k in range(1, 6)]
    P, ee = np.zeros((T, 5, 3)), np.zeros((T, 3))
    for i in range(T):
        d.qpos[:] = quats[i]
        mujoco.mj_kinematics(mj, d)
        P[i], ee[i] = d.xpos[body], d.site_xpos[mj.site("ee").id]
    return P, ee


def _mj_angular_momentum(q, qd):
    """Angular momentum about the world origin (T, 3) by MuJoCo: subtree angular momentum about the
    subtree CoM plus c x m c_dot."""
    mj, d = _mj()
    T = len(q)
    quats = so3.rotvec_to_quat(torch.as_tensor(q).reshape(T, 5, 3)).numpy().reshape(T, 20)
    b = mj.body("link1").id
    out = np.zeros((T, 3))
    for i in range(T):
        d.qpos[:], d.qvel[:] = quats[i], qd[i]
        mujoco.mj_forward(mj, d)
        mujoco.mj_subtreeVel(mj, d)
        m = mj.body_subtreemass[b]
        out[i] = d.subtree_angmom[b] + np.cross(d.subtree_com[b], m * d.subtree_linvel[b])
    return out


def _seg_dist_np(P, segs):
    """Point-segment distances from scratch (numpy): (..., K, S)."""
    A, B = segs[:, 0], segs[:, 1]
    d = B - A
    rel = P[..., :, None, :] - A
    s = np.clip((rel * d).sum(-1) / (d * d).sum(-1), 0.0, 1.0)
    return np.linalg.norm(rel - s[..., None] * d, axis=-1)


def _random_shape_problem(model, N=200, seed=0, amp=0.3):
    """A (non-solution) shape: fold + random loop, like the example's stage-1 starts."""
    prob = sa.ArmProblem(model, N=N, batch=1)
    tf = np.linspace(0.0, 2.0, 801)
    prob.set_shape(tf, sa.initial_shape(tf, np.random.default_rng(seed), amp=amp)[None])
    return prob


# ------------------------------------------------------------------------------------------------------
def test_obstacles_and_straight_poses(model):
    segs = sa.hoop_segments()
    assert segs.shape == (24, 2, 3)
    assert np.allclose(np.linalg.norm(segs[:, 1] - segs[:, 0], axis=-1), 0.4)
    Rx = so3.exp(torch.tensor([-np.pi / 2, 0, 0], dtype=D))
    Rz = so3.exp(torch.tensor([0, 0, -np.pi / 2], dtype=D))
    for R1, axis in ((torch.eye(3, dtype=D), 2), (Rx, 1), (Rz @ Rx, 0)):
        q = torch.zeros(15, dtype=D)
        q[:3] = so3.log(R1)
        P, ee = sa.arm_points(model, q)
        target = np.zeros(3)
        target[axis] = 1.0
        assert np.allclose(ee.numpy(), target, atol=1e-12)
        d = sa.segment_distance(P[1:], torch.as_tensor(segs[:, 0]), torch.as_tensor(segs[:, 1]))
        # joints 3 and 5 sit in the hoop planes on the axis, 0.2 m from the nearest centre lines
        assert abs(float(d.min()) - 0.2) < 1e-12
    q = torch.randn(6, 15, dtype=D, generator=torch.Generator().manual_seed(0))
    P, ee = sa.arm_points(model, q)
    Pm, eem = _mj_points(q.numpy())
    assert np.allclose(P.numpy(), Pm, atol=1e-12) and np.allclose(ee.numpy(), eem, atol=1e-12)
    assert np.allclose(sa.segment_distance(P[:, 1:], torch.as_tensor(segs[:, 0]), torch.as_tensor(segs[:, 1])).numpy(),
                       _seg_dist_np(Pm[:, 1:], segs), atol=1e-12)


def test_segment_distance_closed_form():
    A = torch.tensor([[0.0, 0.0, 0.0]], dtype=D)
    B = torch.tensor([[1.0, 0.0, 0.0]], dtype=D)
    P = torch.tensor([[0.5, 2.0, 0.0], [-3.0, 4.0, 0.0], [2.0, 0.0, 0.0]], dtype=D)
    assert torch.allclose(sa.segment_distance(P, A, B)[:, 0], torch.tensor([2.0, 5.0, 1.0], dtype=D))


def test_base_torque_is_momentum_rate(model):
    """No gravity: the base joint torque is R1^T dL/dt, L the angular momentum about the origin (MuJoCo)."""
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
        Lp = _mj_angular_momentum(*(x.numpy() for x in jt(t + h)[:2]))
        Lm = _mj_angular_momentum(*(x.numpy() for x in jt(t - h)[:2]))
    R1 = so3.exp(q[:, :3])
    dL = (R1.transpose(-1, -2) @ torch.as_tensor((Lp - Lm) / (2 * h))[..., None])[..., 0]
    assert torch.allclose(dL, tau[:, :3], atol=1e-6 * max(1.0, float(tau.abs().max())))
    # the example's own momentum formula agrees with MuJoCo's
    fk = tc.forward_kinematics(model, q, qd)
    L = [model.link(f"link{k}") for k in range(1, 6)]
    Lsa = sa.angular_momentum(model.M[[model.link_body[i] for i in L]], fk.R[:, L], fk.p[:, L], fk.v[:, L], fk.w[:, L])
    assert np.allclose(Lsa.numpy(), _mj_angular_momentum(q.numpy(), qd.numpy()), atol=1e-12)


def test_rot_rates_match_finite_differences():
    """psi = Jr(r) r_dot and psi_dot by central differences of R(t) = exp(r(t)), including r(t) through 0."""
    t = torch.linspace(-0.5, 0.5, 11, dtype=D)
    a = torch.tensor([0.7, -0.3, 0.5], dtype=D)
    b = torch.tensor([0.2, 0.9, -0.4], dtype=D)
    r = lambda s: s[:, None] * a + (s * s)[:, None] * b  # noqa: E731
    rd = lambda s: a + 2 * s[:, None] * b  # noqa: E731
    w, dw = sa.rot_rates(r(t), rd(t), (2 * b).expand(11, 3))
    h = 1e-5
    Rp, Rm, R0 = so3.exp(r(t + h)), so3.exp(r(t - h)), so3.exp(r(t))
    w_fd = so3.vex(R0.transpose(-1, -2) @ (Rp - Rm) / (2 * h))
    assert torch.allclose(w, w_fd, atol=1e-8)
    wp, _ = sa.rot_rates(r(t + h), rd(t + h), (2 * b).expand(11, 3))
    wm, _ = sa.rot_rates(r(t - h), rd(t - h), (2 * b).expand(11, 3))
    assert torch.allclose(dw, (wp - wm) / (2 * h), atol=1e-7)


def test_connection_zero_momentum_and_base_torque(model):
    """Along a random (non-solution) shape path, the produced (q, qd) carry ~no angular momentum (MuJoCo),
    while the shape motion alone carries plenty; tau_base ~ 0 by tc.inverse_dynamics AND mj_inverse,
    the other torques are not small."""
    prob = _random_shape_problem(model, N=200)
    s = prob.samples(0, 200)
    q, qd, qdd = s["q"], s["qd"], s["qdd"]
    L = _mj_angular_momentum(q, qd)
    qd_shape = qd.copy()
    qd_shape[:, :3] = 0
    L_shape = _mj_angular_momentum(q, qd_shape)
    assert np.abs(L_shape).max() > 0.1
    assert np.abs(L).max() < 1e-9 * np.abs(L_shape).max()
    tau = tc.inverse_dynamics(model, *(torch.as_tensor(x) for x in (q, qd, qdd))).numpy()
    tau_mj = sa.mujoco_inverse(q, qd, qdd)
    assert np.abs(tau_mj - tau).max() < 1e-9 * max(1.0, np.abs(tau).max())
    assert np.abs(tau[:, 3:]).max() > 1.0
    assert np.abs(tau[:, :3]).max() < 1e-5 * np.abs(tau[:, 3:]).max()
    assert np.abs(tau_mj[:, :3]).max() < 1e-5 * np.abs(tau[:, 3:]).max()
    # the optimiser's torques (base at identity orientation) equal those of the full q
    assert np.allclose(s["e"]["tau"][0].numpy(), tau, atol=1e-10)
    # qd's base part is the rate of the integrated orientation (central differences on the fine grid)
    f = prob.samples(0, 4000)
    R = torch.as_tensor(f["R1"])
    w_fd = so3.log(R[:-2].transpose(-1, -2) @ R[2:]).numpy() / (2 * 2.0 / 4000)
    assert np.abs(w_fd - f["qd"][1:-1, :3]).max() < 5e-3 * np.abs(f["qd"][:, :3]).max()


def test_magnus_matches_fine_reference(model):
    """Base orientation by the example's 4th-order Magnus scheme (Hermite data: psi_1 and its exact rate
    at the samples) vs a reference: exponential midpoint rule (2nd order, a different scheme) on 40000
    steps of the same connection (itself within ~1e-7 of 80000 steps); the Magnus error shrinks ~16x
    when the step halves (400 -> 800 steps; 200 steps are within 2e-4)."""
    prob = _random_shape_problem(model, N=200)
    with torch.no_grad():
        Nref = 40000
        tm = (torch.arange(Nref, dtype=D) + 0.5) * (2.0 / Nref)
        r, rd, rdd = prob.spline(tm, 2)
        psi = prob.con(r, rd, rdd)["psi1"][0]
        steps = so3.exp(psi * (2.0 / Nref))
        Rref = sa.prefix_products(steps)[(Nref // 200) - 1::Nref // 200].numpy()   # t_k, k = 1..200
        R200 = prob.samples(0, 200)["R1"][1:]
        R400 = prob.samples(0, 400)["R1"][2::2]
        R800 = prob.samples(0, 800)["R1"][4::4]
    err200, err400, err800 = (np.abs(R - Rref).max() for R in (R200, R400, R800))
    total_turn = float(so3.log(torch.as_tensor(R200[-1])).norm())
    assert total_turn > 0.1  # the base really turns
    assert err200 < 2e-4 and err400 < 2e-5 and err800 < 1e-6, (err200, err400, err800)
    assert err200 / err400 > 10.0 and err400 / err800 > 10.0, (err200, err400, err800)


def test_hot_loop_takes_the_cpp_path(model, monkeypatch):
    """One objective evaluation of the optimiser (forward and backward) runs torch_cmtm's C++ kernels and
    analytic backward only: the pure-torch recursions are made to raise (tests/fastpath.py)."""
    if not tc._cpp.available():
        pytest.skip("C++ extension not available")
    from fastpath import forbid_torch_recursion
    prob = _random_shape_problem(model, N=40)
    forbid_torch_recursion(monkeypatch)
    cost, g = prob.fun()
    loss = cost.sum() + sum(torch.relu(v).square().sum() for v in g.values())
    loss.backward()
    for p in prob.params():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().max() > 0


def test_bad_grid_raises(model):
    with pytest.raises(ValueError, match="N must be even"):
        sa.ArmProblem(model, N=201)


# ------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    assert os.path.exists(sa.SHAPE_PATH), "shipped shape missing: run the example with --save-shape"
    d = tmp_path_factory.mktemp("arm")
    out = d / "traj.npz"
    rc = sa.main(["--quick", "--out", str(out), "--no-progress", "--fig-dir", str(d / "figs"), "--strict"])
    return rc, np.load(out), d


def test_shortened_run_meets_every_constraint(quick_run, model):
    """Polishing the stored solution through the example's final stage yields a trajectory that meets
    every constraint on its 401 saved samples, recomputed independently of the example's code."""
    rc, z, d = quick_run
    assert rc == 0
    t, q, qd, qdd, tau = z["t"], z["q"], z["qd"], z["qdd"], z["tau"]
    assert t.shape == (401,) and q.shape == qd.shape == qdd.shape == tau.shape == (401, 15)
    assert np.allclose(t, np.linspace(0.0, 2.0, 401))
    # boundary conditions: rest at both ends, start straight
    assert np.all(q[0] == 0) and np.abs(qd[[0, -1]]).max() < 1e-9 and np.abs(qdd[[0, -1]]).max() < 1e-9
    # base unwrapped: continuous rotation vectors
    assert np.linalg.norm(np.diff(q[:, :3], axis=0), axis=-1).max() < 0.5
    # torques: saved = torch_cmtm = MuJoCo, within the limits
    tau_tc = tc.inverse_dynamics(model, *(torch.as_tensor(x) for x in (q, qd, qdd))).numpy()
    tau_mj = sa.mujoco_inverse(q, qd, qdd)
    assert np.abs(tau_tc - tau).max() < 1e-9
    assert np.abs(tau_mj - tau).max() < 1e-9
    for tt in (tau_tc, tau_mj):
        assert np.abs(tt[:, :3]).max() < 1e-4 * sa.TAU_BASE  # ~0 by construction, limit 0.1 Nm
        assert np.abs(tt[:, 3:]).max() < sa.TAU_OTHER
    # geometry from scratch: MuJoCo kinematics, numpy distances
    P, ee = _mj_points(q)
    assert np.linalg.norm(ee[0] - [0, 0, 1]) <= sa.VIA_TOL
    assert np.linalg.norm(ee[200] - [0, 1, 0]) <= sa.VIA_TOL
    assert np.linalg.norm(ee[-1] - [1, 0, 0]) <= sa.VIA_TOL
    assert _seg_dist_np(P[:, 1:], sa.hoop_segments()).min() >= sa.CLEARANCE
    i, j = np.triu_indices(5, 1)
    assert np.linalg.norm(P[:, i] - P[:, j], axis=-1).min() >= sa.SELF_DIST
    # the arm's angular momentum stays ~0 (what makes tau_base small)
    assert np.abs(_mj_angular_momentum(q, qd)).max() < 1e-8
    # qd is the rate of q (base: central differences of the rotation samples, O(dt^2))
    R = so3.exp(torch.as_tensor(q[:, :3]))
    w_fd = so3.log(R[:-2].transpose(-1, -2) @ R[2:]).numpy() / (2 * (t[1] - t[0]))
    assert np.abs(w_fd - qd[1:-1, :3]).max() < 0.02 * np.abs(qd[:, :3]).max()
    # the example's own report agrees
    rows, ok = sa.constraint_report(model, t, q, qd, qdd)
    assert all(ok.values()), rows
    assert (d / "figs" / "base_torque.png").exists() and (d / "figs" / "snapshots.png").exists()


def test_refinement_reruns_stage_3_on_a_finer_grid(monkeypatch, tmp_path, capsys):
    """When the 4001-sample check finds a limit broken between the samples, stage 3 runs again from its
    solution on a grid twice as fine, at most ``--refine`` times, and not at all when the check passes
    (the stages are stubbed here: this checks the control flow, the full run checks the result)."""
    grids = []

    def fake_stage(prob, method, weights, outer, iters, verbose=True, inner="batched_lbfgs", stop=None):
        grids.append(prob.N)
        return sa.StageResult(converged=True, cost=torch.zeros(1), violation=torch.zeros(1), n_outer=1, n_evals=1), 0

    real = sa.constraint_report
    verdicts = iter([False, False, False])

    def report(model, t, q, qd, qdd, tau=None):
        rows, ok = real(model, t, q, qd, qdd, tau)
        if len(t) == 4001 and next(verdicts, True) is False:
            ok = dict(ok, **{"max |tau| joints 2-5 [Nm]": False})  # as if a torque peak fell between samples
        return rows, ok

    monkeypatch.setattr(sa, "solve_stage", fake_stage)
    monkeypatch.setattr(sa, "constraint_report", report)
    sa.main(["--quick", "--no-mujoco", "--no-progress", "--refine", "2"])
    assert grids == [400, 800, 1600]
    out = capsys.readouterr().out
    assert out.count("joints 2-5 [Nm] broken between the samples: stage 3 again") == 2
    assert "stage 3 again on 801 samples" in out and "stage 3 again on 1601 samples" in out
    grids.clear()
    verdicts = iter([])
    sa.main(["--quick", "--no-mujoco", "--no-progress"])
    assert grids == [400]  # the check passes: no refinement
