"""The receding-horizon control example (examples/mpc.py): the MuJoCo plant against torch_cmtm's model, the
planner's start continuity and warm start, its Gauss-Newton Jacobians against autograd, and a 1-second
closed-loop run in MuJoCo whose log is checked for tracking and limits."""
import os
import subprocess
import sys

import mujoco
import numpy as np
import pytest
import torch

import torch_cmtm as tc
from example_modules import EXAMPLES, load_example

ps = load_example("panda_scene")
mpc = load_example("mpc")
D = torch.float64


@pytest.fixture(scope="module")
def model():
    return ps.load_panda()


@pytest.fixture(scope="module")
def planner(model):
    return mpc.MPCPlanner(model, torch.tensor(ps.Q_HOME, dtype=D), 0.02)


def test_mujoco_plant_is_the_model(model):
    """MuJoCo's reading of panda_collision.urdf (fingers locked, meshes removed) has torch_cmtm's rigid-body
    dynamics: mj_inverse with constraints disabled equals inverse_dynamics; the actuators are the URDF
    efforts; the hand body and obstacle are where the example says."""
    mj, ids = mpc.mujoco_model()
    assert mj.nu == 7 and np.allclose(mj.actuator_ctrlrange[:, 1], model.effort_limit.numpy())
    assert mj.opt.timestep == mpc.DT
    assert np.allclose(mj.geom_size[ids["obstacle"], 0], mpc.OBSTACLE_RADIUS)
    mj.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    d = mujoco.MjData(mj)
    rng = np.random.default_rng(7)
    q = rng.uniform(model.lower.numpy(), model.upper.numpy(), (12, 7))
    qd, qdd = rng.normal(size=(2, 12, 7))
    tau = tc.inverse_dynamics(model, torch.as_tensor(q), torch.as_tensor(qd), torch.as_tensor(qdd)).numpy()
    li = model.link("panda_link7")
    fk = tc.forward_kinematics(model, torch.as_tensor(q))
    for k in range(12):
        d.qpos[ids["qpos"]], d.qvel[ids["dof"]], d.qacc[ids["dof"]] = q[k], qd[k], qdd[k]
        mujoco.mj_inverse(mj, d)
        assert np.abs(d.qfrc_inverse[ids["dof"]] - tau[k]).max() < 1e-10 * max(1.0, np.abs(tau[k]).max())
        assert np.abs(d.xpos[ids["hand"]] - fk.p[k, li].numpy()).max() < 1e-12


def test_start_continuity_and_warm_start(planner, model):
    """A new plan starts exactly at the given (q, qd, qdd); the warm-start map reproduces the previous plan
    shifted by one period where that plan is defined."""
    g = torch.Generator().manual_seed(3)
    q = torch.tensor(ps.Q_HOME, dtype=D) + 0.1 * torch.randn(7, generator=g, dtype=D)
    qd, qdd = torch.randn(2, 7, generator=g, dtype=D)
    target = mpc.reference(planner.t.numpy())
    planner.replan(q, qd, qdd, target)
    for x, y in zip(planner.plan_state(0.0), (q, qd, qdd)):
        assert torch.allclose(x, y, atol=1e-12, rtol=0)
    C = planner.control_points
    tf = torch.linspace(0.0, planner.horizon, 26, dtype=D)
    inside = tf + planner.period <= planner.horizon
    direct = planner.spline.basis((tf + planner.period).clamp(max=planner.horizon), 0)[0] @ C
    assert torch.allclose((planner.B_shift @ C)[inside], direct[inside], atol=1e-13, rtol=0)


def test_gauss_newton_jacobians_match_autograd(planner, model):
    """The stacked Jacobian of the cost residuals and linearised constraints, assembled from
    link_jacobian and inverse_dynamics_jacobians, equals autograd's Jacobian of the same vectors."""
    g = torch.Generator().manual_seed(5)
    start = torch.tensor(ps.Q_HOME, dtype=D).expand(3, 7).clone()
    free = torch.tensor(ps.Q_HOME, dtype=D) + 0.3 * torch.randn(6, 7, generator=g, dtype=D)
    free[:, 1] += 0.6  # lean towards the obstacle and over the limits: every constraint group has rows
    free[-2:, 3] = -0.02  # elbow past its upper limit
    target = torch.as_tensor(mpc.reference(planner.t.numpy()))
    gn = planner.gn
    merit, (r, J, gg, G) = gn.evaluate(torch.cat((start, free), 0), target, True)

    def vec(x):
        _, (r2, _, g2, _) = gn.evaluate(torch.cat((start, x.reshape(free.shape)), 0), target, True)
        return torch.cat((r2, g2))
    Jad = torch.autograd.functional.jacobian(vec, free.reshape(-1))
    mine = torch.cat((J, G))
    assert mine.shape == Jad.shape
    assert (mine - Jad).abs().max() < 1e-12 * Jad.abs().max()
    # the merit is the terms' own: cost residuals squared plus the penalised constraints
    _, cons, _ = planner.problem.evaluate(*(Bk @ torch.cat((start, free), 0) for Bk in planner.B), target)
    assert all((c > 0).any() for c in cons.values())
    ref = float(r @ r) + mpc.W_PENALTY * sum(float(torch.relu(c).square().sum()) for c in cons.values())
    assert merit == pytest.approx(ref, rel=1e-13)
    # a Gauss-Newton call lowers the merit
    _, m2, _ = gn.step(start, free, target, 2)
    assert m2 < merit


@pytest.fixture(scope="module")
def closed_loop(tmp_path_factory):
    out = tmp_path_factory.mktemp("mpc") / "mpc.npz"
    env = dict(os.environ)
    root = os.path.dirname(EXAMPLES)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    r = subprocess.run([sys.executable, os.path.join(EXAMPLES, "mpc.py"), "--duration", "1.0", "--no-baseline",
                        "--out", str(out)], env=env, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout + r.stderr
    return np.load(out), r.stdout


def test_one_second_closed_loop(closed_loop, model):
    """1 s in MuJoCo, a push at 0.8 s: re-planned at 50 Hz, the hand on the moving target to < 1 mm once
    it has caught up (0.5-0.8 s), back within 5 cm after the push; the commanded torques within the
    URDF limits (never clipped), velocities within theirs but while pushed, no contact with the obstacle."""
    z, stdout = closed_loop
    t, q, qd, tau = z["t"], z["q"], z["qd"], z["tau"]
    assert t.shape == (1000,) and q.shape == qd.shape == tau.shape == (1000, 7)
    assert np.allclose(np.diff(t), mpc.DT)
    assert len(z["solve_time"]) == 50 and np.allclose(z["replan_t"], np.arange(50) * 0.02)
    # the logged qd is the rate of the logged q (MuJoCo's semi-implicit Euler: q_{k+1} = q_k + dt qd_{k+1})
    assert np.abs(q[1:] - q[:-1] - mpc.DT * qd[1:]).max() < 1e-12
    ee = tc.forward_kinematics(model, torch.as_tensor(q)).p[:, model.link(mpc.EE_LINK)].numpy()
    assert np.allclose(ee, z["ee"], atol=1e-12)
    err = np.linalg.norm(ee - z["target"], axis=-1)
    assert np.allclose(z["target"], mpc.reference(t))
    caught = (t >= 0.5) & (t < 0.8)
    assert err[caught].max() < 1e-3, err[caught].max()
    assert err[t >= 0.95].max() < 0.05
    lim = model.effort_limit.numpy()
    assert (np.abs(z["tau_cmd"]) <= lim).all() and np.array_equal(z["tau"], z["tau_cmd"])
    vel = (np.abs(qd) / model.velocity_limit.numpy()).max(-1)
    pushed = (t >= 0.8) & (t < 0.9)
    assert vel[~pushed].max() <= 1.0 and vel[pushed].max() < 1.1  # the push itself may speed the arm up
    assert (z["contacts"] == 0).all()
    assert np.linalg.norm(z["push"][(t >= 0.8) & (t < 0.9)], axis=-1).min() > 0
    assert "re-planning at 50 Hz" in stdout
