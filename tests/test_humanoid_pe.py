"""The section-3.2 example (examples/humanoid_pe.py): its pieces against closed forms and oracles, and a
shortened end-to-end run.

The full optimisation from random starts is the README command (``python examples/humanoid_pe.py``); the
end-to-end test here polishes its stored result (``examples/data/humanoid_pe_solution.npz``, written by that
command's ``--save-solution``) through ``--quick`` and checks the saved trajectory independently of the
example's code: the ground reaction, ZMP and joint torques by Pinocchio's floating-base RNEA with the stance
sole held fixed (the base motion solved from the sole's zero velocity and acceleration), the joint limits
from Pinocchio's reading of the URDF, the capsule clearances by Pinocchio's frame placements and a numpy
segment distance; then MuJoCo's verdict (recomputed from the simulation logs) and that the optimised
trajectory identifies the base parameters better than the initial one."""
import os

import numpy as np
import pytest
import torch

import torch_cmtm as tc
from example_modules import load_example

import pinocchio as pin
import mujoco
torch.set_num_threads(1)


hp = load_example("humanoid_pe")


@pytest.fixture(scope="module")
def robots():
    try:
        return hp.robots_dir()
    except FileNotFoundError:
        pytest.skip("example-robot-data is not installed")


@pytest.fixture(scope="module")
def model(robots):
    return hp.load_model(robots)


@pytest.fixture(scope="module")
def pin_model(robots):
    return pin.buildModelFromUrdf(os.path.join(robots, hp.ROBOT), pin.JointModelFreeFlyer())


# ------------------------------------------------------------------------------------------------------
def test_segment_distance_matches_library_and_sampling():
    g = torch.Generator().manual_seed(0)
    X = torch.randn(2000, 4, 3, dtype=torch.float64, generator=g)
    X[:50, 3] = X[:50, 2] + 0.7 * (X[:50, 1] - X[:50, 0])  # parallel segments
    X[50:80, 2:] = X[50:80, :2] + torch.tensor([0.3, -0.2, 0.1], dtype=torch.float64)  # parallel, offset
    d = hp.segment_distance(X[:, 0], X[:, 1], X[:, 2], X[:, 3])
    ref = tc.costs.closed_form.dist_segment_segment(X[:, 0], X[:, 1], X[:, 2], X[:, 3])
    assert torch.allclose(d, ref, atol=1e-13, rtol=0)
    s = torch.linspace(0, 1, 401, dtype=torch.float64)
    A = X[:100, 0, None] + s[:, None] * (X[:100, 1] - X[:100, 0])[:, None]
    B = X[:100, 2, None] + s[:, None] * (X[:100, 3] - X[:100, 2])[:, None]
    brute = (A[:, :, None] - B[:, None]).norm(dim=-1).flatten(1).amin(1)
    assert (d[:100] <= brute + 1e-12).all() and (brute - d[:100]).max() < 1e-4
    x = [X[100:110, k].clone().requires_grad_() for k in range(4)]
    assert torch.autograd.gradcheck(hp.segment_distance, x)


def test_box_capsules_inside_the_box_and_cover_its_bulk():
    """The torso and pelvis capsules lie inside their box and fill two thirds of a near-cubic one (its edges
    are rounded off: the example calibrates each pair against the meshes and checks the meshes at the end)."""
    R = tc.so3.exp(torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64)).numpy()
    box = tc.costs.Box([0.1, -0.2, 0.3], [0.15, 0.23, 0.22], R)
    caps = hp.box_capsules(box)
    assert len(caps) == 2 and all(abs(c.radius - 0.15) < 1e-12 for c in caps)
    rng = np.random.default_rng(0)
    u = rng.uniform(-1, 1, (20000, 3)) * np.asarray(box.half_extents)
    pts = torch.as_tensor(box.center + u @ R.T)
    inside = torch.stack([c.signed_distance(pts) <= 0 for c in caps]).any(0)
    assert 0.65 < float(inside.double().mean()) < 0.7
    # every capsule lies inside the box: the box's signed distance of points on the capsules' surfaces <= 0
    for c in caps:
        d = rng.standard_normal((2000, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        s_ = rng.uniform(0, 1, (2000, 1))
        surf = c.p0 + s_ * (c.p1 - c.p0) + c.radius * d
        assert float(box.signed_distance(torch.as_tensor(surf)).max()) <= 1e-12


def test_standing_posture(model, robots):
    qs = hp.standing_posture(model, hp.half_sitting(model, robots))
    q = torch.as_tensor(qs)
    z = torch.zeros(model.nv, dtype=torch.float64)
    assert (q >= model.lower).all() and (q <= model.upper).all()
    assert tc.zmp(model, q, z, z).abs().max() < 1e-3  # the static ZMP at the sole centre
    fk = tc.forward_kinematics(model, q)
    p = fk.p[model.link(hp.SWING)]
    assert abs(float(p[2]) - hp.LIFT) < 5e-3 and abs(float(fk.R[model.link(hp.SWING)][2, 2]) - 1) < 1e-4
    assert (tc.inverse_dynamics(model, q, z, z).abs() <= model.effort_limit).all()


def test_ground_reaction_is_pinocchio_floating_base(model, pin_model):
    """The re-rooted model's external wrench and joint torques equal Pinocchio's floating-base RNEA with the
    stance sole held fixed and the ground reaction applied at the sole."""
    g = torch.Generator().manual_seed(3)
    q = 0.2 * torch.randn(4, model.nq, dtype=torch.float64, generator=g)
    qd = torch.randn(4, model.nv, dtype=torch.float64, generator=g)
    qdd = torch.randn(4, model.nv, dtype=torch.float64, generator=g)
    F = tc.external_wrench(model, q, qd, qdd).numpy()
    tau = tc.inverse_dynamics(model, q, qd, qdd).numpy()
    for i in range(4):
        Fp, taup = _pin_sole_fixed(model, pin_model, q[i].numpy(), qd[i].numpy(), qdd[i].numpy())
        assert np.abs(Fp - F[i]).max() < 1e-9 * max(1, np.abs(F[i]).max())
        assert np.abs(taup - tau[i]).max() < 1e-9 * max(1, np.abs(tau[i]).max())


def _pin_sole_fixed(model, pm, q, qd, qdd, data=None):
    """Pinocchio: world wrench at the sole (about the sole origin, which is the world origin) and the joint
    torques, for joint motion (q, qd, qdd) in ``model.joint_names`` order with the stance sole fixed."""
    d = pm.createData() if data is None else data
    qp, vp, ap = pin.neutral(pm), np.zeros(pm.nv), np.zeros(pm.nv)
    for k, n in enumerate(model.joint_names):
        j = pm.joints[pm.getJointId(n)]
        qp[j.idx_q], vp[j.idx_v], ap[j.idx_v] = q[k], qd[k], qdd[k]
    fid = pm.getFrameId(hp.STANCE)
    # base placement: the sole at the world origin
    pin.framesForwardKinematics(pm, d, qp)
    bMs = d.oMf[fid]  # base at identity: the sole in the base frame
    oMb = bMs.inverse()
    qp[:3] = oMb.translation
    qp[3:7] = pin.Quaternion(oMb.rotation).coeffs()
    # base velocity and acceleration: the sole's LOCAL twist and acceleration vanish
    J = pin.computeFrameJacobian(pm, d, qp, fid, pin.LOCAL)
    vp[:6] = -np.linalg.solve(J[:, :6], J[:, 6:] @ vp[6:])
    pin.forwardKinematics(pm, d, qp, vp, ap * np.r_[np.zeros(6), np.ones(pm.nv - 6)])
    a0 = pin.getFrameAcceleration(pm, d, fid, pin.LOCAL).vector
    ap[:6] = -np.linalg.solve(J[:, :6], a0)
    tb = pin.rnea(pm, d, qp, vp, ap)
    F = d.oMi[1].act(pin.Force(tb[:6])).vector
    jfoot = pm.frames[fid].parentJoint
    fext = [pin.Force.Zero() for _ in range(pm.njoints)]
    fext[jfoot] = d.oMi[jfoot].actInv(pin.Force(F))
    t = pin.rnea(pm, d, qp, vp, ap, fext)
    assert np.abs(t[:6]).max() < 1e-8 * max(1, np.abs(t).max())
    tau = np.array([t[pm.joints[pm.getJointId(n)].idx_v] for n in model.joint_names])
    return F, tau


def test_mujoco_model_matches(model, robots):
    """The MuJoCo model: same mass; at rest in the standing posture its contact forces carry the weight,
    equal to tc.external_wrench's static ground reaction."""
    qs = np.load(hp.SOLUTION_PATH)["q_stand"]
    geom = hp.geometry(model, robots, qs)
    mj = hp.mujoco_model(model, robots, geom, qs)
    assert abs(float(mj.body_subtreemass[0]) - model.total_mass) < 1e-9
    const = lambda tt: tuple(torch.as_tensor(qs).expand(len(tt), -1) if k == 0 else  # noqa: E731
                             torch.zeros(len(tt), model.nv, dtype=torch.float64) for k in range(3))
    log = hp.simulate(mj, model, const)
    z = torch.zeros(model.nv, dtype=torch.float64)
    F = tc.external_wrench(model, torch.as_tensor(qs), z, z).numpy()
    W = log["wrench"][1000:].mean(0)
    assert abs(W[2] - F[2]) < 1e-3 * F[2]
    assert np.abs(W[3:5] - F[3:5]).max() < 2.0  # Nm: the static moments (a ZMP within 2 mm)
    assert np.abs(log["q"] - qs).max() < 5e-3


def test_measure_recovers_derivatives():
    t = np.arange(8001) * 1e-3
    q = np.stack([0.3 * np.sin(2 * np.pi * 0.5 * t), 0.2 * np.cos(2 * np.pi * 1.1 * t)], -1)
    qd = np.stack([0.3 * np.pi * np.cos(2 * np.pi * 0.5 * t), -0.2 * 2.2 * np.pi * np.sin(2 * np.pi * 1.1 * t)], -1)
    qdd = np.stack([-0.3 * np.pi ** 2 * np.sin(2 * np.pi * 0.5 * t),
                    -0.2 * (2.2 * np.pi) ** 2 * np.cos(2 * np.pi * 1.1 * t)], -1)
    log = dict(t=t, q=q, tau=np.zeros((len(t), 2)), wrench=np.zeros((len(t), 6)))
    qm, qdm, qddm, tau, W = hp.measure(log, seed=0)
    mid = slice(50, -50)  # away from the filter's end transients
    assert np.abs(qm - q[::10])[mid].max() < 1e-4
    assert np.abs(qdm - qd[::10])[mid].max() < 2e-3
    assert np.abs(qddm - qdd[::10])[mid].max() < 5e-2
    # white noise reduced by the 10 Hz filter: sqrt(10 Hz / 500 Hz) = 0.14 of its standard deviation
    assert 0.08 < W.std(0)[0] / hp.NOISE["force"] < 0.3 and 0.08 < tau.std(0)[0] / hp.NOISE["torque"] < 0.3


# ------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def quick_run(tmp_path_factory, robots):
    assert os.path.exists(hp.SOLUTION_PATH), "shipped solution missing: run the example with --save-solution"
    d = tmp_path_factory.mktemp("humanoid")
    out = hp.run(["--quick", "--out", str(d / "pe.npz"), "--fig-dir", str(d / "figs"), "--no-progress"])
    return out, d


def test_quick_run_outputs(quick_run, model):
    out, d = quick_run
    assert out["feasible"] and out["mujoco_ok"]
    z = np.load(d / "pe.npz")
    assert set(z.files) == {"robot", "stance_link", "joint_names", "t", "q", "qd", "qdd", "q0", "qd0", "qdd0",
                            "zmp", "wrench"}
    assert str(z["robot"]) == "talos_data/robots/talos_reduced.urdf" and str(z["stance_link"]) == "left_sole_link"
    assert list(z["joint_names"]) == model.joint_names
    T = 801
    assert np.allclose(z["t"], np.linspace(0, 8, T))
    for k in ("q", "qd", "qdd", "q0", "qd0", "qdd0"):
        assert z[k].shape == (T, 32)
    assert z["zmp"].shape == (T, 2) and z["wrench"].shape == (T, 6)
    qs = np.load(hp.SOLUTION_PATH)["q_stand"]
    for q, qd, qdd in ((z["q"], z["qd"], z["qdd"]), (z["q0"], z["qd0"], z["qdd0"])):
        assert np.abs(q[[0, -1]] - qs).max() < 1e-12  # start and end in the standing posture, at rest
        assert np.abs(qd[[0, -1]]).max() < 1e-10 and np.abs(qdd[[0, -1]]).max() < 1e-9
    # the motion is substantial: every joint of the optimised trajectory moves (the shipped solution: at least
    # 0.039 rad peak to peak, median 0.15 rad, within the ZMP and friction limits of a 90 kg robot)
    span = np.ptp(z["q"], axis=0)
    assert span.min() > 0.02 and np.median(span) > 0.1
    for f in ("snapshots", "zmp", "wrench", "condition_number", "singular_values"):
        assert (d / "figs" / f"{f}.png").exists()


def test_quick_run_constraints_independent(quick_run, model, pin_model, robots):
    """Every constraint of the saved trajectory, recomputed with Pinocchio and numpy."""
    out, d = quick_run
    z = np.load(d / "pe.npz")
    q, qd, qdd = z["q"], z["qd"], z["qdd"]
    data = pin_model.createData()
    F = np.zeros((len(q), 6))
    tau = np.zeros_like(q)
    for i in range(len(q)):
        F[i], tau[i] = _pin_sole_fixed(model, pin_model, q[i], qd[i], qdd[i], data)
    zmp = np.stack((-F[:, 4] / F[:, 2], F[:, 3] / F[:, 2]), -1)
    assert np.abs(F - z["wrench"]).max() < 1e-8 and np.abs(zmp - z["zmp"]).max() < 1e-10
    assert np.abs(zmp[:, 0]).max() <= 0.04 and np.abs(zmp[:, 1]).max() <= 0.01
    assert np.abs(F[:, :2]).max() <= 20.0 and np.abs(F[:, 5]).max() <= 4.0 and F[:, 2].min() > 0
    pm = pin_model
    idx = [pm.joints[pm.getJointId(n)] for n in model.joint_names]
    lo = np.array([pm.lowerPositionLimit[j.idx_q] for j in idx])
    hi = np.array([pm.upperPositionLimit[j.idx_q] for j in idx])
    vmax = np.array([pm.velocityLimit[j.idx_v] for j in idx])
    emax = np.array([pm.effortLimit[j.idx_v] for j in idx])
    assert (q >= lo).all() and (q <= hi).all()
    assert (np.abs(qd) <= vmax).all()
    assert (np.abs(tau) <= emax).all()
    # collisions: capsules placed by Pinocchio's frames, numpy distances, the example's calibration
    geom = out["geom"]
    qs = np.load(hp.SOLUTION_PATH)["q_stand"]
    clear = _numpy_clearances(model, pm, geom, q)
    assert clear.min() >= 0.0
    # the free sole's corners above the floor
    fid = pm.getFrameId(hp.SWING)
    x0, x1, y0, y1 = geom.rect_swing
    corners = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]])
    low = []
    for i in range(0, len(q)):
        oMf = _pin_placements(model, pm, q[i], data)[fid]
        low.append((corners @ oMf.rotation.T + oMf.translation)[:, 2].min())
    assert min(low) > 0.0
    assert out["mesh_min"] > 0.0  # the collision meshes themselves (python-fcl) never touch
    assert np.all(q[0] == qs)


def _pin_placements(model, pm, q, data):
    qp = pin.neutral(pm)
    for k, n in enumerate(model.joint_names):
        qp[pm.joints[pm.getJointId(n)].idx_q] = q[k]
    pin.framesForwardKinematics(pm, data, qp)
    sole = data.oMf[pm.getFrameId(hp.STANCE)].inverse()  # the stance sole is the world frame
    return [sole * M for M in data.oMf]


def _seg_dist_np(p1, q1, p2, q2):
    """Segment-segment distance by sampling one segment finely and projecting on the other (numpy)."""
    s = np.linspace(0, 1, 201)[:, None]
    P = p1 + s * (q1 - p1)
    d = q2 - p2
    t = np.clip(((P - p2) @ d) / (d @ d), 0, 1)
    return np.linalg.norm(P - p2 - t[:, None] * d, axis=1).min()


def _numpy_clearances(model, pm, geom, q, stride=4):
    data = pm.createData()
    out = []
    links = sorted(geom.capsules)
    for i in range(0, len(q), stride):
        P = _pin_placements(model, pm, q[i], data)
        world = {}
        for n in links:
            M = P[pm.getFrameId(n)]
            world[n] = [(c.p0 @ M.rotation.T + M.translation, c.p1 @ M.rotation.T + M.translation, c.radius)
                        for c in geom.capsules[n]]
        row = []
        for k, (a, b) in enumerate(geom.link_pairs):
            dmin = min(_seg_dist_np(*ca[:2], *cb[:2]) - ca[2] - cb[2] for ca in world[a] for cb in world[b])
            row.append(dmin - float(geom.offset[k]))
        out.append(row)
    # the sampled distance overestimates by < 1e-5 m; stride 4 leaves the in-between samples to the example
    return np.array(out) - 1e-5


def test_quick_run_mujoco_verdict(quick_run, model):
    out, d = quick_run
    for k, (rows, ok) in out["verdicts"].items():
        assert all(ok.values()), (k, rows)
    log = out["logs"]["optimised"]
    geom = out["geom"]
    z = np.load(d / "pe.npz")
    # recomputed from the raw MuJoCo log: foot slip and tilt, base height, ZMP of the contact forces
    Rs, ps = hp.link_transform(model, hp.STANCE_FOOT, hp.STANCE)
    R = log["foot_R"] @ Rs
    p = log["foot_p"] + log["foot_R"] @ ps
    assert np.linalg.norm(p[:, :2] - p[0, :2], axis=1).max() < 5e-3
    assert np.degrees(np.arccos(np.clip(R[:, 2, 2], -1, 1))).max() < 1.0
    fk = tc.forward_kinematics(model, torch.as_tensor(log["q_ref"]))
    assert np.abs(log["base"][:, 2] - fk.p[:, model.link("base_link"), 2].numpy()).max() < 0.02
    W = log["wrench"]
    assert W[:, 2].min() > 0
    zmp = np.stack((-W[:, 4] / W[:, 2], W[:, 3] / W[:, 2]), -1)
    x0, x1, y0, y1 = geom.rect
    assert (zmp[:, 0] > x0).all() and (zmp[:, 0] < x1).all() and (zmp[:, 1] > y0).all() and (zmp[:, 1] < y1).all()
    assert log["swing_contacts"].max() == 0
    # the measured ZMP follows the plan
    assert np.abs(zmp[::10] - z["zmp"]).max() < 0.02


def test_quick_run_identifies_better(quick_run):
    """The optimised trajectory's regressor is better conditioned, and the base parameters identified from its
    MuJoCo run are closer to the URDF's and predict the validation motion better, in (nearly) every noise
    realisation; the ground reaction alone (the seed's reference [4]) does not identify these 225 base
    parameters (condition number > 1e4)."""
    out, _ = quick_run
    o, i = out["ident"]["optimised"], out["ident"]["initial"]
    assert out["cond"]["optimised"] < 0.7 * out["cond"]["initial"]
    assert o["cond"] < i["cond"] and abs(o["cond"] / out["cond"]["optimised"] - 1) < 0.1
    assert o["param_error"] < i["param_error"] and o["rel_model"] < i["rel_model"]
    n = hp.N_NOISE
    better_params, better_model = out["better"]
    assert better_params >= n - 1 and better_model >= n - 1
    assert o["param_error"] < 0.2 and o["rel_model"] < 0.1
    assert out["ident"]["optimised (wrench only)"]["cond"] > 1e4


def test_infeasible_solution_is_reported_and_not_saved(tmp_path, capsys):
    sol = dict(np.load(hp.SOLUTION_PATH))
    qs = sol["q_stand"]
    sol["ctrl"] = qs + 3.0 * (sol["ctrl"] - qs)  # the same motion, three times larger
    path = tmp_path / "bad.npz"
    np.savez(path, **sol)
    out_file = tmp_path / "pe.npz"
    rc = hp.main(["--quick", "--solution", str(path), "--polish-iters", "0", "--out", str(out_file),
                  "--no-progress"])
    assert rc == 1
    assert not out_file.exists()
    text = capsys.readouterr().out
    assert "UNMET" in text and "ZMP" in text
