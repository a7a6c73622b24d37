"""The learning-from-demonstration example (examples/learn_from_demonstration.py): the demonstrations (IK
through link_jacobian, the policy's spline family, their fits), the feasibility loss's analytic gradient
against finite differences, and a shortened training run whose saved held-out trajectories are checked
against Pinocchio: the dynamics-aware policy lowers the torque violations the imitation policy inherits
from the demonstrations."""
import os
import subprocess
import sys

import numpy as np
import pinocchio as pin
import pytest
import torch

import torch_cmtm as tc
from example_modules import EXAMPLES, load_example
from oracles import erd_path

ps = load_example("panda_scene")
lfd = load_example("learn_from_demonstration")
D = torch.float64


@pytest.fixture(scope="module")
def model():
    return ps.load_panda()


@pytest.fixture(scope="module")
def spline():
    return lfd.ControlPointSpline(torch.tensor(ps.Q_HOME, dtype=D), 2.0)


def test_min_jerk():
    s = torch.linspace(0.0, 1.0, 101, dtype=D)
    y = lfd.min_jerk(s)
    assert y[0] == 0 and y[-1] == 1 and (torch.diff(y) >= 0).all()
    assert lfd.min_jerk(torch.tensor([-0.5, 1.5], dtype=D)).tolist() == [0.0, 1.0]
    h = 1e-6
    for x in (0.0, 1.0):  # zero velocity and acceleration at both ends
        xs = torch.tensor([x - h, x, x + h], dtype=D).clamp(0, 1)
        ys = 10 * xs ** 3 - 15 * xs ** 4 + 6 * xs ** 5
        assert abs(float(ys[2] - ys[0])) / (2 * h) < 1e-5


def test_spline_family_rest_to_rest_and_fit(spline):
    """Start at rest in the ready pose, end at rest; fitting samples of a member returns its control points."""
    g = torch.Generator().manual_seed(0)
    free = torch.tensor(ps.Q_HOME, dtype=D) + 0.3 * torch.randn(4, spline.n_free, 7, generator=g, dtype=D)
    t = torch.linspace(0.0, 2.0, 201, dtype=D)
    q, qd, qdd = spline(free, t)
    assert torch.allclose(q[:, 0], torch.tensor(ps.Q_HOME, dtype=D), atol=1e-14)
    for x in (qd, qdd):
        assert x[:, 0].abs().max() < 1e-12 and x[:, -1].abs().max() < 1e-10
    assert torch.allclose(q[:, -1], free[:, -1], atol=1e-14)
    assert torch.allclose(spline.fit(t, q), free, atol=1e-9)
    # qd, qdd are the time derivatives of q (central differences, h = 1e-5 s)
    h = 1e-5
    tc_ = torch.tensor([0.31, 0.77, 1.13], dtype=D)
    qm, qdm, _ = spline(free, tc_ - h)
    qp, qdp, _ = spline(free, tc_ + h)
    _, qd0, qdd0 = spline(free, tc_)
    assert ((qp - qm) / (2 * h) - qd0).abs().max() < 1e-7 * qd0.abs().max()
    assert ((qdp - qdm) / (2 * h) - qdd0).abs().max() < 1e-6 * qdd0.abs().max()


def test_demonstrations_follow_straight_reaches(model, spline):
    """The IK reproduces the minimum-jerk straight-line hand path with the hand orientation held, checked
    with Pinocchio's kinematics on its reduced model."""
    targets, free, ik_err, fit_err = lfd.make_demonstrations(model, 6, spline, 0.5, seed=3)
    assert targets.shape == (6, 3) and free.shape == (6, spline.n_free, 7)
    assert ik_err < 1e-3 and fit_err < 2e-2
    full = pin.buildModelFromUrdf(erd_path(ps.PANDA_URDF))
    red = pin.buildReducedModel(full, [full.getJointId(n) for n in ps.FINGER_JOINTS], pin.neutral(full))
    data, fid = red.createData(), red.getFrameId(lfd.EE_LINK)
    t = torch.linspace(0.0, 2.0, 201, dtype=D)
    q = spline(free, t)[0].numpy()
    pin.framesForwardKinematics(red, data, np.asarray(ps.Q_HOME))
    p0, R0 = data.oMf[fid].translation.copy(), data.oMf[fid].rotation.copy()
    for i in range(6):
        pin.framesForwardKinematics(red, data, q[i, -1])
        assert np.linalg.norm(data.oMf[fid].translation - targets[i].numpy()) < 2e-3   # spline fit included
        pin.framesForwardKinematics(red, data, q[i, 25])
        p = data.oMf[fid].translation
        # halfway through the 0.5 s reach (t = 0.25 s): on the segment p0 -> target, orientation kept
        d = targets[i].numpy() - p0
        off = (p - p0) - ((p - p0) @ d) / (d @ d) * d
        assert np.linalg.norm(off) < 2e-3
        assert np.abs(data.oMf[fid].rotation - R0).max() < 5e-3
    # targets outside the obstacle, in the region
    c = np.asarray(lfd.OBSTACLE_CENTER)
    assert (np.linalg.norm(targets.numpy() - c, axis=-1) > lfd.OBSTACLE_RADIUS + lfd.TARGET_CLEARANCE).all()


def test_feasibility_gradient_matches_finite_differences(model, spline):
    """The loss's gradient w.r.t. the control points (analytic backward through the cost terms, inverse
    dynamics and forward kinematics) against central differences, at a point where every group is active."""
    feas = lfd.FeasibilityLoss(model, ps.link_spheres(), lfd.costs.Sphere(lfd.OBSTACLE_CENTER, lfd.OBSTACLE_RADIUS))
    targets, free, _, _ = lfd.make_demonstrations(model, 12, spline, 0.25, seed=5)  # too fast: violations
    t = torch.linspace(0.0, 2.0, 21, dtype=D)
    with torch.no_grad():
        g0 = feas(*spline(free, t), targets)[2]
    hit = int(torch.nonzero((g0["clear"] > 0).any(-1))[0])  # a straight reach through the obstacle
    sel = [hit] + [i for i in range(12) if i != hit][:2]
    free = free[sel].clone()
    targets = targets[sel] + 0.05  # and the targets moved by 5 cm: the reach term is active too

    def loss(x):
        pen, smooth, g = feas(*spline(x, t), targets)
        return pen.sum() + smooth.sum(), g
    x = free.clone().requires_grad_()
    val, g = loss(x)
    for k in ("tau", "vel", "clear", "reach"):
        assert (g[k] > 0).any(), k
    val.backward()
    gen = torch.Generator().manual_seed(1)
    h = 1e-6
    for _ in range(6):
        v = torch.randn(free.shape, generator=gen, dtype=D)
        with torch.no_grad():
            fd = (loss(free + h * v)[0] - loss(free - h * v)[0]) / (2 * h)
        an = (x.grad * v).sum()
        assert abs(float(fd - an)) < 1e-6 * max(1.0, abs(float(an))), (float(fd), float(an))


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("lfd") / "lfd.npz"
    env = dict(os.environ)
    root = os.path.dirname(EXAMPLES)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    # big enough that the outcome below holds with a margin on every seed tried (0-7), not only on seed 0:
    # a shorter run (64 tasks, 100 epochs) left a held-out task 1.06-1.54x over its limit depending on
    # the seed and on the host's rounding
    args = ["--train", "256", "--heldout", "32", "--pretrain-epochs", "60", "--epochs", "120", "--batch", "32",
            "--samples", "101", "--eval-samples", "201", "--dyn-weight", "1e-4", "100", "--out", str(out)]
    r = subprocess.run([sys.executable, os.path.join(EXAMPLES, "learn_from_demonstration.py")] + args, env=env,
                       capture_output=True, text=True, timeout=1200)
    assert r.returncode == 0, r.stdout + r.stderr
    return np.load(out), r.stdout


def test_short_run_output_and_outcome(short_run, model):
    z, stdout = short_run
    assert str(z["robot"]) == ps.PANDA_URDF and str(z["ee_link"]) == lfd.EE_LINK
    t = z["t"]
    N, T = 32, 201
    assert t.shape == (T,) and np.allclose(t, np.linspace(0.0, 2.0, T))
    assert z["targets"].shape == (N, 3)
    assert z["obstacle_centers"].shape == (1, 3) and z["obstacle_radii"].shape == (1,)
    for name in ("imitation", "dynamics", "demo"):
        for k in ("q", "qd", "qdd"):
            assert z[f"{k}_{name}"].shape == (N, T, 7), (k, name)
    # torques from Pinocchio (reduced model of panda.urdf, fingers locked) on the saved trajectories
    full = pin.buildModelFromUrdf(os.path.join(ps.robots_dir(), str(z["robot"])))
    red = pin.buildReducedModel(full, [full.getJointId(n) for n in ps.FINGER_JOINTS], pin.neutral(full))
    data = red.createData()
    lim = model.effort_limit.numpy()
    worst = {}
    for name in ("demo", "imitation", "dynamics"):
        q, qd, qdd = (z[f"{k}_{name}"] for k in ("q", "qd", "qdd"))
        assert np.abs(q[:, 0] - np.asarray(ps.Q_HOME)).max() < 1e-12 and np.abs(qd[:, [0, -1]]).max() < 1e-9
        tau = np.array([[pin.rnea(red, data, q[i, k], qd[i, k], qdd[i, k]) for k in range(T)] for i in range(N)])
        tau_tc = tc.inverse_dynamics(model, *(torch.as_tensor(x) for x in (q, qd, qdd))).numpy()
        assert np.abs(tau - tau_tc).max() < 1e-10
        worst[name] = (np.abs(tau) / lim).max((1, 2))
    # the demonstrations are too fast on part of the workspace; imitation inherits it; the dynamics term
    # removes most of it
    assert (worst["demo"] > 1.02).mean() >= 0.15
    assert (worst["imitation"] > 1.02).mean() >= 0.15
    assert (worst["dynamics"] > 1.02).mean() <= 0.5 * (worst["imitation"] > 1.02).mean()
    assert worst["dynamics"].max() < min(1.1, worst["imitation"].max())
    # the velocities drop to about the limits, and the dynamics policy still goes to its targets (this short
    # run's median is 1.3-2.5 cm over seeds 0-7; the full run's is in the README)
    vel = {k: (np.abs(z[f"qd_{k}"]) / model.velocity_limit.numpy()).max((1, 2)) for k in ("imitation", "dynamics")}
    assert vel["imitation"].max() > 2.0 and vel["dynamics"].max() < 1.2
    p = tc.forward_kinematics(model, torch.as_tensor(z["q_dynamics"][:, -1])).p[:, model.link(lfd.EE_LINK)].numpy()
    assert np.median(np.linalg.norm(p - z["targets"], axis=-1)) < 0.04
    assert "held-out tasks" in stdout


def test_pure_torch_path_gives_the_same_loss(model, spline):
    """The loss and its gradient on the pure-torch path (what --device cuda runs) equal the C++ path's."""
    feas = lfd.FeasibilityLoss(model, ps.link_spheres(), lfd.costs.Sphere(lfd.OBSTACLE_CENTER, lfd.OBSTACLE_RADIUS))
    targets, free, _, _ = lfd.make_demonstrations(model, 4, spline, 0.3, seed=9)
    t = torch.linspace(0.0, 2.0, 41, dtype=D)
    out = {}
    for backend in ("auto", "torch"):
        tc.set_backend(backend)
        try:
            x = free.clone().requires_grad_()
            pen, smooth, _ = feas(*spline(x, t), targets)
            (pen.sum() + smooth.sum()).backward()
            m = lfd.evaluate(model, *(y.detach() for y in spline(x, t)), targets, spline(free, t)[0])
            out[backend] = (pen.detach(), x.grad, m)
        finally:
            tc.set_backend("auto")
    (p0, g0, m0), (p1, g1, m1) = out["auto"], out["torch"]
    assert torch.allclose(p0, p1, rtol=1e-10, atol=0) and torch.allclose(g0, g1, rtol=1e-9, atol=1e-9 * g0.abs().max())
    for k in m0:
        assert np.allclose(m0[k], m1[k], rtol=1e-10, atol=1e-12), k
