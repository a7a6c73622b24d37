"""Terms of torch_cmtm.costs: residuals vs independent computations (Pinocchio, numpy), gradcheck of every
term w.r.t. q / qd / qdd in float64, violation semantics, batch shapes and bad-input errors."""
import numpy as np
import pytest
import torch

import torch_cmtm as tc
from torch_cmtm.costs import (Box, Capsule, Context, JointPositionLimit, JointVelocityLimit, ObstacleDistance,
                              SelfCollision, Smoothness, Sphere, TorqueLimit, ViaPoint, WrenchLimit, ZMPSupport,
                              max_violation, total_penalty)

from oracles import assert_rel as _assert_rel

torch.set_num_threads(1)
D = torch.float64
# residuals against Pinocchio-based references, relative to max(1, scale); set ~100x above the worst error
# measured with `pytest tests/test_costs_terms.py --oracle-errors` (4.0e-16, WrenchLimit)
TOL = 5e-14


def assert_rel(ours, ref, tol, what):
    _assert_rel(ours, ref, tol, what, floor=1.0)

URDF = """<robot name="hopper">
  <link name="base"><inertial><origin xyz="0 0 0.05"/><mass value="3.0"/>
    <inertia ixx="0.05" ixy="0" ixz="0" iyy="0.04" iyz="0" izz="0.03"/></inertial></link>
  <link name="l1"><inertial><origin xyz="0 0.02 -0.1"/><mass value="1.0"/>
    <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.005"/></inertial></link>
  <link name="l2"><inertial><origin xyz="0.01 0 -0.12"/><mass value="0.8"/>
    <inertia ixx="0.008" ixy="0" ixz="0" iyy="0.008" iyz="0" izz="0.002"/></inertial></link>
  <link name="foot"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><origin xyz="0 0 -0.05"/>
    <axis xyz="0 0 1"/><limit lower="-1.0" upper="1.2" effort="12" velocity="3"/></joint>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/><origin xyz="0 0 -0.2" rpy="0.1 0 0"/>
    <axis xyz="0 1 0"/><limit lower="-0.5" upper="2.0" effort="8" velocity="4"/></joint>
  <joint name="ee" type="fixed"><parent link="l2"/><child link="foot"/><origin xyz="0 0 -0.25"/></joint>
</robot>"""


def arm(floating=False):
    """A 3-link arm with a spherical joint (for gradchecks)."""
    b = tc.ModelBuilder()
    b.add_link("base", mass=2.0, com=(0, 0, 0.05), inertia=np.diag([0.02, 0.02, 0.01]))
    b.add_link("l1", mass=1.0, com=(0, 0, 0.1), inertia=np.diag([0.01, 0.01, 0.002]))
    b.add_link("l2", mass=0.7, com=(0.0, 0.01, 0.1), inertia=np.diag([0.006, 0.006, 0.001]))
    b.add_link("l3", mass=0.5, com=(0.02, 0, 0.08), inertia=np.diag([0.004, 0.004, 0.001]))
    b.add_link("tip")
    b.add_joint("j1", "spherical", "base", "l1", xyz=(0, 0, 0.1))
    b.add_joint("j2", "revolute", "l1", "l2", xyz=(0, 0, 0.2), axis=(0, 1, 0), lower=-1, upper=1, effort=5,
                velocity=2)
    b.add_joint("j3", "revolute", "l2", "l3", xyz=(0, 0, 0.2), axis=(1, 0, 0), lower=-2, upper=2, effort=3,
                velocity=2)
    b.add_joint("jt", "fixed", "l3", "tip", xyz=(0, 0, 0.2))
    return b.build(floating_base=floating)


def states(model, shape, seed=0, scale=0.6):
    g = torch.Generator().manual_seed(seed)
    q = (torch.rand(shape + (model.nq,), generator=g, dtype=D) - 0.5) * 2 * scale
    qd = torch.randn(shape + (model.nv,), generator=g, dtype=D)
    qdd = torch.randn(shape + (model.nv,), generator=g, dtype=D)
    return q, qd, qdd


def gradcheck_term(model, term, q, qd, qdd, wrt=("q", "qd", "qdd"), fn="residual", **kw):
    """gradcheck of term.<fn> w.r.t. the listed state tensors (float64)."""
    base = {"q": q, "qd": qd, "qdd": qdd}
    names = list(wrt)

    def f(*xs):
        s = dict(base)
        s.update(zip(names, xs))
        return getattr(term, fn)(Context(model, s["q"], s["qd"], s["qdd"], **kw))

    inputs = tuple(base[n].clone().requires_grad_(True) for n in names)
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-6)


# ---------------------------------------------------------------- oracles (Pinocchio) -------------------
@pytest.fixture(scope="module")
def hopper():
    import pinocchio as pin

    m = tc.load_urdf(URDF, floating_base=True)
    pm = pin.buildModelFromXML(URDF, pin.JointModelFreeFlyer())
    return m, pm


def _pin_eval(m, pm, q, qd, qdd):
    """Per sample: tau, world external wrench about the origin, and frame positions from Pinocchio."""
    import pinocchio as pin
    from oracles import to_pin, v_perm

    pd = pm.createData()
    P = v_perm(m, pm)
    flat = lambda x: x.reshape(-1, x.shape[-1]).numpy()
    taus, Fs, frames = [], [], []
    for qi, vi, ai in zip(flat(q), flat(qd), flat(qdd)):
        qp, vp, ap = to_pin(m, pm, qi, vi, ai)
        tau = pin.rnea(pm, pd, qp, vp, ap)
        pin.framesForwardKinematics(pm, pd, qp)
        taus.append(tau[P])
        oMb = pd.oMi[1]
        f, n = oMb.rotation @ tau[:3], oMb.rotation @ tau[3:6]
        Fs.append(np.concatenate((f, n + np.cross(oMb.translation, f))))
        frames.append({name: pd.oMf[pm.getFrameId(name)].translation.copy() for name in m.link_names})
    sh = q.shape[:-1]
    return (np.asarray(taus).reshape(sh + (-1,)), np.asarray(Fs).reshape(sh + (6,)), frames)


def test_torque_and_velocity_and_position_limits_vs_pinocchio(hopper):
    m, pm = hopper
    q, qd, qdd = states(m, (2, 3), seed=1)
    q[..., 2] += 0.5
    tau, F, _ = _pin_eval(m, pm, q, qd, qdd)
    ctx = Context(m, q, qd, qdd)
    # URDF effort limits: j1 12, j2 8; the free joint is unlimited
    g = TorqueLimit(m).residual(ctx).reshape(2, 3, 2).numpy()
    ref = np.abs(tau[..., [m.v_slice("j1").start, m.v_slice("j2").start]]) - np.array([12.0, 8.0])
    assert_rel(g, ref, TOL, "TorqueLimit vs Pinocchio")
    g = TorqueLimit(m, {"j2": 0.5}).residual(ctx).reshape(2, 3, 1).numpy()
    assert_rel(g[..., 0], np.abs(tau[..., m.v_slice("j2").start]) - 0.5, TOL, "TorqueLimit (dict) vs Pinocchio")
    g = TorqueLimit(m, 1.0).residual(ctx).reshape(2, 3, 2).numpy()  # float: every joint but the free one
    assert_rel(g, np.abs(tau[..., 6:]) - 1.0, TOL, "TorqueLimit (float) vs Pinocchio")
    gv = JointVelocityLimit(m).residual(ctx).reshape(2, 3, 2).numpy()
    assert np.abs(gv - (np.abs(qd[..., 6:].numpy()) - np.array([3.0, 4.0]))).max() < 1e-15
    gp = JointPositionLimit(m).residual(ctx).reshape(2, 3, 4).numpy()
    qn = q[..., 6:].numpy()
    ref = np.concatenate((qn - [1.2, 2.0], [-1.0, -0.5] - qn), -1)
    assert np.abs(gp - ref).max() < 1e-15
    assert np.allclose(pm.effortLimit[6:], [12, 8]) and np.allclose(pm.upperPositionLimit[7:], [1.2, 2.0])


def test_zmp_and_wrench_vs_pinocchio(hopper):
    m, pm = hopper
    q, qd, qdd = states(m, (2, 3), seed=2, scale=0.3)
    q[..., 2] += 0.6
    _, F, _ = _pin_eval(m, pm, q, qd, qdd)
    h = 0.05
    zx = -(F[..., 4] - h * F[..., 0]) / F[..., 2]
    zy = (F[..., 3] + h * F[..., 1]) / F[..., 2]
    poly = np.array([[-0.2, -0.1], [0.3, -0.15], [0.25, 0.2], [-0.1, 0.25]])
    ctx = Context(m, q, qd, qdd)
    g = ZMPSupport(m, poly, plane_height=h, margin=0.01).residual(ctx).reshape(2, 3, 4).numpy()
    for k in range(4):
        a, b = poly[k], poly[(k + 1) % 4]
        e = b - a
        n = np.array([e[1], -e[0]]) / np.linalg.norm(e)
        ref = n[0] * (zx - a[0]) + n[1] * (zy - a[1]) + 0.01
        assert_rel(g[..., k], ref, TOL, "ZMPSupport vs Pinocchio")
    lo = np.array([-np.inf, -5, 0, -np.inf, -np.inf, -1.0])
    up = np.array([np.inf, 5, 60, 2.0, np.inf, np.inf])
    gw = WrenchLimit(m, lo, up).residual(ctx).reshape(2, 3, 6).numpy()
    ref = np.concatenate((F[..., [1, 2, 3]] - up[[1, 2, 3]], lo[[1, 2, 5]] - F[..., [1, 2, 5]]), -1)
    assert_rel(gw, ref, TOL, "WrenchLimit vs Pinocchio")


def test_points_via_obstacles_selfcollision_vs_pinocchio(hopper):
    m, pm = hopper
    q, qd, qdd = states(m, (3, 2), seed=3)
    _, _, frames = _pin_eval(m, pm, q, qd, qdd)
    ctx = Context(m, q, qd, qdd)
    import pinocchio as pin

    pd = pm.createData()
    from oracles import to_pin

    off = np.array([0.02, -0.01, 0.03])
    world = []
    for qi in q.reshape(-1, m.nq).numpy():
        qp, _, _ = to_pin(m, pm, qi)
        pin.framesForwardKinematics(pm, pd, qp)
        world.append({n: pd.oMf[pm.getFrameId(n)].act(off) for n in ("l1", "l2", "foot")})
    foot = np.array([f["foot"] for f in frames]).reshape(3, 2, 3)
    assert_rel(ctx.point("foot"), foot, TOL, "Context.point vs Pinocchio")
    # via point at the last sample
    tgt = np.array([0.1, 0.2, -0.3])
    g = ViaPoint(m, "foot", (0, 0, 0), -1, tgt, tol=0.01).residual(ctx)
    assert g.shape == (3, 1)
    assert_rel(g[:, 0], np.linalg.norm(foot[:, -1] - tgt, axis=-1) - 0.01, TOL, "ViaPoint vs Pinocchio")
    # obstacle distances: closed form of numpy on Pinocchio's points
    pts = [("l1", off, 0.05), ("l2", off, 0.04), ("foot", off, 0.03)]
    obs = [Sphere([0.2, 0.1, -0.2], 0.1), Capsule([-0.3, 0, -0.4], [0.3, 0.1, -0.4], 0.05)]
    c = np.array([[w[n] for n in ("l1", "l2", "foot")] for w in world]).reshape(3, 2, 3, 3)
    r = np.array([0.05, 0.04, 0.03])
    d_s = np.linalg.norm(c - [0.2, 0.1, -0.2], axis=-1) - 0.1 - r
    a, b = np.array([-0.3, 0, -0.4]), np.array([0.3, 0.1, -0.4])
    t = np.clip(((c - a) @ (b - a)) / ((b - a) @ (b - a)), 0, 1)
    d_c = np.linalg.norm(c - a - t[..., None] * (b - a), axis=-1) - 0.05 - r
    ref = 0.02 - np.stack((d_s, d_c), -1).reshape(3, -1)
    for backend in ("auto", "fcl", "closed_form"):
        g = ObstacleDistance(m, pts, obs, margin=0.02, backend=backend).residual(ctx).numpy()
        assert g.shape == (3, 2 * 3 * 2)
        assert_rel(g, ref, TOL, f"ObstacleDistance ({backend}) vs Pinocchio points")
    sc = SelfCollision(m, pts, min_distance=0.01, exclude=[(0, 1)])
    assert sc.pairs == [(0, 2)]  # (0, 1) excluded; l2 and foot are one body (fixed joint)
    g = sc.residual(ctx).reshape(3, 2, -1).numpy()
    for k, (i, j) in enumerate(sc.pairs):
        ref = 0.01 - (np.linalg.norm(c[..., i, :] - c[..., j, :], axis=-1) - r[i] - r[j])
        assert_rel(g[..., k], ref, TOL, "SelfCollision vs Pinocchio points")


def test_context_fk_and_points_agree():
    m = arm()
    q, qd, qdd = states(m, (2, 3), seed=8)
    ctx = Context(m, q, qd, qdd)
    R, p = ctx.link_poses
    assert torch.allclose(ctx.fk.p, p, atol=1e-12) and torch.allclose(ctx.fk.R, R, atol=1e-12)
    i = m.link("l3")
    off = torch.tensor([0.01, 0.02, 0.03], dtype=D)
    assert torch.allclose(ctx.point("l3", off), p[..., i, :] + (R[..., i, :, :] @ off[:, None])[..., 0])
    assert torch.equal(ctx.point("tip"), p[..., m.link("tip"), :])


def test_smoothness_value(gen):
    m = arm()
    q, qd, qdd = states(m, (2, 4))
    qddd = torch.randn(qdd.shape, generator=gen, dtype=D)
    ctx = Context(m, q, qd, qdd, qddd=qddd)
    assert torch.allclose(Smoothness(2, 0.5).penalty(ctx), 0.5 * qdd.square().mean((-2, -1)))
    assert torch.allclose(Smoothness(3).penalty(ctx), qddd.square().mean((-2, -1)))
    assert (Smoothness().violation(ctx) == 0).all() and not Smoothness().is_constraint


# ---------------------------------------------------------------- gradients -----------------------------
def _arm_terms(m):
    pts = [("l1", (0, 0, 0), 0.05), ("l2", (0, 0, 0), 0.05), ("l3", (0.01, 0, 0.05), 0.04), ("tip", (0, 0, 0), 0.03)]
    obs = [Sphere([0.25, 0.1, 0.4], 0.08), Capsule([-0.3, 0.3, 0.0], [-0.3, 0.3, 0.8], 0.05),
           Box([0.3, -0.3, 0.3], [0.05, 0.1, 0.2])]
    return {
        "torque": TorqueLimit(m, 0.5),
        "pos": JointPositionLimit(m, lower=-0.3, upper=0.3),
        "vel": JointVelocityLimit(m, 0.5),
        "via": ViaPoint(m, "tip", (0, 0, 0.01), 1, [0.2, 0.1, 0.5], tol=0.01),
        "obst": ObstacleDistance(m, pts, obs, margin=0.1),
        "obst_fcl": ObstacleDistance(m, pts, obs, margin=0.1, backend="fcl"),
        "obst_mesh": ObstacleDistance(m, pts, [tc.costs.Mesh(__import__("trimesh").creation.icosphere(
            subdivisions=2, radius=0.1).apply_translation([0.2, -0.1, 0.45]))], margin=0.1),
        "self": SelfCollision(m, pts, min_distance=0.5),
        "smooth": Smoothness(2, 2.0),
    }


@pytest.mark.parametrize("name", ["torque", "pos", "vel", "via", "obst", "obst_fcl", "obst_mesh", "self",
                                  "smooth"])
def test_gradcheck_arm(name):
    m = arm()
    q, qd, qdd = states(m, (2,), seed=4)
    term = _arm_terms(m)[name]
    gradcheck_term(m, term, q, qd, qdd)
    gradcheck_term(m, term, q, qd, qdd, fn="penalty")


def test_gradcheck_zmp_wrench_floating():
    m = arm(floating=True)
    q, qd, qdd = states(m, (2,), seed=5, scale=0.3)
    zs = ZMPSupport(m, [[-0.05, -0.05], [0.05, -0.05], [0.05, 0.05], [-0.05, 0.05]], plane_height=-0.1)
    wl = WrenchLimit(m, [-1, -1, 30, -0.5, -0.5, -0.5], [1, 1, 50, 0.5, 0.5, 0.5])
    for t in (zs, wl):
        gradcheck_term(m, t, q, qd, qdd)
        gradcheck_term(m, t, q, qd, qdd, fn="penalty")


# ---------------------------------------------------------------- semantics and shapes ------------------
def test_violation_and_penalty_semantics():
    m = arm()
    q, qd, qdd = states(m, (2, 3), seed=6)
    ctx = Context(m, q, qd, qdd)
    for name, t in _arm_terms(m).items():
        g = t.residual(ctx)
        assert g.shape[:-1] == (2,)
        if t.is_constraint:
            assert torch.allclose(t.violation(ctx), torch.relu(g).amax(-1))
            assert torch.allclose(t.penalty(ctx), torch.relu(g).square().sum(-1))
    # feasible -> 0 exactly
    loose = [TorqueLimit(m, 1e6), JointPositionLimit(m, -10.0, 10.0), JointVelocityLimit(m, 1e3),
             ViaPoint(m, "tip", (0, 0, 0), 0, [0, 0, 0], tol=10.0),
             ObstacleDistance(m, [("tip", (0, 0, 0), 0.01)], [Sphere([5, 5, 5], 0.1)]),
             SelfCollision(m, [("l1", (0, 0, 0), 0.0), ("tip", (0, 0, 0), 0.0)], min_distance=0.0)]
    for t in loose:
        assert (t.violation(ctx) == 0).all() and (t.penalty(ctx) == 0).all(), t
    assert (max_violation(loose, ctx) == 0).all()
    tight = _arm_terms(m)
    assert (max_violation(list(tight.values()), ctx) > 0).all()
    tp = total_penalty([tight["torque"], tight["smooth"]], ctx, [2.0, 1.0])
    assert torch.allclose(tp, 2 * tight["torque"].penalty(ctx) + tight["smooth"].penalty(ctx))


@pytest.mark.parametrize("shape", [(3,), (2, 3), (2, 2, 3)])
def test_batch_shapes_and_float32(shape):
    m = arm(floating=True)
    q, qd, qdd = states(m, shape, seed=7, scale=0.3)
    terms = list(_arm_terms(m).values()) + [
        ZMPSupport(m, [[-1, -1], [1, -1], [1, 1], [-1, 1]], plane_height=-0.1),
        WrenchLimit(m, [-1, -1, 30, -0.5, -0.5, -0.5], [1, 1, 50, 0.5, 0.5, 0.5])]
    ctx = Context(m, q, qd, qdd)
    ctx32 = Context(m, q.float(), qd.float(), qdd.float())
    # reference: evaluate each (batch) problem separately
    flat = q.reshape(-1, *q.shape[-2:]), qd.reshape(-1, *q.shape[-2:]), qdd.reshape(-1, *q.shape[-2:])
    for t in terms:
        g = t.residual(ctx)
        assert g.shape[:-1] == shape[:-1]
        assert t.penalty(ctx).shape == shape[:-1] and t.violation(ctx).shape == shape[:-1]
        g32 = t.residual(ctx32)
        assert g32.dtype == torch.float32
        assert (g32.double() - g).abs().max() <= 2e-4 * (1 + g.abs().max())
        sep = torch.stack([t.residual(Context(m, a[None], b[None], c[None]))[0] for a, b, c in zip(*flat)])
        assert (sep.reshape(g.shape) - g).abs().max() < 1e-12


# ---------------------------------------------------------------- bad input -----------------------------
def test_bad_inputs():
    m = arm()
    q, qd, qdd = states(m, (3,))
    with pytest.raises(ValueError, match="unknown link 'nope'"):
        ViaPoint(m, "nope", (0, 0, 0), 0, [0, 0, 0])
    with pytest.raises(ValueError, match="unknown link"):
        ObstacleDistance(m, [("nope", (0, 0, 0), 0.1)], [Sphere([0, 0, 0], 0.1)])
    with pytest.raises(ValueError, match="empty obstacle"):
        ObstacleDistance(m, [("tip", (0, 0, 0), 0.1)], [])
    with pytest.raises(ValueError, match="empty list"):
        SelfCollision(m, [])
    with pytest.raises(ValueError, match="shape"):
        TorqueLimit(m, torch.ones(3))
    with pytest.raises(ValueError, match="unknown joint"):
        TorqueLimit(m, {"jx": 1.0})
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        TorqueLimit(m, {"j1": [1.0, 2.0]})
    with pytest.raises(ValueError, match=">= 0"):
        JointVelocityLimit(m, -1.0)
    with pytest.raises(ValueError, match="lower > upper"):
        JointPositionLimit(m, lower=1.0, upper=0.0)
    with pytest.raises(ValueError, match="clockwise"):
        ZMPSupport(m, [[0, 0], [0, 1], [1, 1], [1, 0]])
    with pytest.raises(ValueError, match="convex"):
        ZMPSupport(m, [[0, 0], [1, 0], [0.4, 0.4], [0, 1]])
    with pytest.raises(ValueError, match="self-intersecting"):
        star = [[np.cos(a), np.sin(a)] for a in np.arange(5) * 4 * np.pi / 5]
        ZMPSupport(m, star)
    with pytest.raises(ValueError, match=r"\(k, 2\)"):
        ZMPSupport(m, [[0, 0], [1, 0]])
    with pytest.raises(ValueError, match=r"shape \(6,\)"):
        WrenchLimit(m, np.zeros(5), np.ones(6))
    with pytest.raises(ValueError, match="order"):
        Smoothness(order=1)
    with pytest.raises(ValueError, match="time axis"):
        Context(m, q[0])
    with pytest.raises(ValueError, match="needs qd"):
        TorqueLimit(m, 1.0).residual(Context(m, q))
    with pytest.raises(ValueError, match="needs qddd"):
        Smoothness(3).penalty(Context(m, q, qd, qdd))
    with pytest.raises(ValueError, match="out of range"):
        ViaPoint(m, "tip", (0, 0, 0), 5, [0, 0, 0]).residual(Context(m, q))
    with pytest.raises(ValueError, match="closed form"):
        import trimesh
        ObstacleDistance(m, [("tip", (0, 0, 0), 0.1)], [tc.costs.Mesh(trimesh.creation.box())],
                         backend="closed_form")
