"""Trajectory parameterisations: derivatives vs finite differences, boundary conditions, batch shapes,
rotation-vector rates vs R(t) = exp(r(t)), bad input."""
import math

import numpy as np
import pytest
import torch

import torch_cmtm as tc
from torch_cmtm import so3
from torch_cmtm.trajectory import BSpline, Fourier, JointTrajectory, Polynomial, bspline_basis, clamped_knots

torch.set_num_threads(1)
D = torch.float64


def _randomise(curve, seed=0):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in curve.parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=p.dtype))
    return curve


def _fd_check(curve, t0, t1, tol):
    t = torch.linspace(t0 + 0.01, t1 - 0.01, 37, dtype=D)
    h = 1e-5
    with torch.no_grad():
        y = curve(t, 3)
        yp = curve(t + h, 3)
        ym = curve(t - h, 3)
    for k in range(3):
        fd = (yp[k] - ym[k]) / (2 * h)
        scale = max(1.0, float(y[k + 1].abs().max()))
        assert torch.allclose(fd, y[k + 1], atol=tol * scale, rtol=0), (k, float((fd - y[k + 1]).abs().max()))


@pytest.mark.parametrize("degree", [3, 5, 7])
def test_bspline_derivatives_fd(degree):
    sp = _randomise(BSpline(4, 12, degree=degree, t_span=(0.0, 2.0), batch_shape=(2,)))
    _fd_check(sp, 0.0, 2.0, 1e-6)


def test_bspline_partition_of_unity_and_scipy():
    from scipy.interpolate import BSpline as SciB
    knots = clamped_knots(9, 4, (0.0, 3.0))
    t = np.linspace(0, 3, 101)
    N = bspline_basis(t, knots, 4, 3)
    assert np.allclose(N[0].sum(1), 1.0, atol=1e-13)
    c = np.random.default_rng(0).standard_normal(9)
    ref = SciB(knots, c, 4)
    for k in range(4):
        assert np.allclose(N[k] @ c, ref.derivative(k)(t) if k else ref(t), atol=1e-9)


def test_bspline_boundary_conditions_exact():
    s, e = torch.tensor([1.0, -2.0, 0.5], dtype=D), torch.tensor([0.3, 0.0, 4.0], dtype=D)
    sp = _randomise(BSpline(3, 10, degree=5, t_span=(0.0, 2.0), batch_shape=(4, 2), start=s, end=e,
                            start_zero_derivs=2, end_zero_derivs=2))
    t = torch.tensor([0.0, 2.0], dtype=D)
    y, yd, ydd, yddd = sp(t, 3)
    assert y.shape == (4, 2, 2, 3)
    assert torch.equal(y[..., 0, :], s.expand(4, 2, 3)) and torch.allclose(y[..., 1, :], e.expand(4, 2, 3), atol=1e-15)
    assert yd.abs().max() < 1e-12 and ydd.abs().max() < 1e-10
    assert yddd.abs().max() > 1e-3  # third derivative is not constrained
    # only free control points are parameters
    assert sp.free.shape == (4, 2, 10 - 6, 3)
    assert sum(p.numel() for p in sp.parameters()) == 4 * 2 * 4 * 3


def test_bspline_tied_free_end():
    sp = _randomise(BSpline(2, 8, degree=4, t_span=(0.0, 1.0), start_zero_derivs=1))
    y, yd = sp(torch.tensor([0.0], dtype=D), 1)
    assert yd.abs().max() < 1e-12
    assert torch.allclose(y[0], sp.start_free[0])


def test_bspline_fit_reproduces_spline():
    sp = _randomise(BSpline(3, 12, degree=5, t_span=(0.0, 1.0), start=torch.zeros(3), start_zero_derivs=2))
    t = torch.linspace(0, 1, 200, dtype=D)
    with torch.no_grad():
        y = sp(t, 0)[0]
    sp2 = BSpline(3, 12, degree=5, t_span=(0.0, 1.0), start=torch.zeros(3), start_zero_derivs=2)
    sp2.fit_(t, y)
    assert torch.allclose(sp2.free, sp.free, atol=1e-9)


def test_fourier_and_polynomial_derivatives():
    f = _randomise(Fourier(3, 4, t_span=(0.5, 2.5), batch_shape=(3,)))
    _fd_check(f, 0.5, 2.5, 1e-6)
    p = _randomise(Polynomial(2, 6, t_span=(-1.0, 1.0), batch_shape=(2, 2)))
    _fd_check(p, -1.0, 1.0, 1e-6)
    # known closed forms
    f1 = Fourier(1, 1, t_span=(0.0, 2.0))
    with torch.no_grad():
        f1.coef.copy_(torch.tensor([[0.5], [0.0], [2.0]], dtype=D))
    t = torch.tensor([0.3], dtype=D)
    y, yd = f1(t, 1)
    assert torch.allclose(y, 0.5 + 2 * torch.sin(math.pi * t)[..., None])
    assert torch.allclose(yd, 2 * math.pi * torch.cos(math.pi * t)[..., None])


def test_times_outside_span_and_bad_input():
    sp = BSpline(2, 8, degree=3, t_span=(0.0, 1.0))
    with pytest.raises(ValueError, match="span"):
        sp(torch.tensor([-0.1, 0.5], dtype=D))
    with pytest.raises(ValueError, match="span"):
        sp(torch.tensor([1.2], dtype=D))
    with pytest.raises(ValueError, match="1-D"):
        sp(torch.zeros(2, 2, dtype=D))
    with pytest.raises(ValueError, match="order"):
        sp(torch.tensor([0.5], dtype=D), 4)
    with pytest.raises(ValueError, match="n_ctrl"):
        BSpline(2, 3, degree=3)
    with pytest.raises(ValueError, match="t_span"):
        BSpline(2, 8, degree=3, t_span=(1.0, 0.0))
    with pytest.raises(ValueError, match="start"):
        BSpline(2, 8, degree=3, start=torch.zeros(3))
    with pytest.raises(ValueError, match="end_zero_derivs"):
        BSpline(2, 8, degree=3, end_zero_derivs=3)
    with pytest.raises(ValueError, match="NaN"):
        sp(torch.tensor([float("nan")], dtype=D))


def _arm(free=False):
    b = tc.ModelBuilder(gravity=(0, 0, 0))
    b.add_link("base")
    b.add_link("l1", mass=1.0, com=(0.1, 0, 0.05), inertia=np.diag([0.01, 0.02, 0.03]))
    b.add_link("l2", mass=2.0, com=(0, 0.1, 0.1), inertia=np.diag([0.02, 0.02, 0.01]))
    b.add_link("l3", mass=0.5, com=(0, 0, 0.1), inertia=np.diag([0.01, 0.01, 0.01]))
    b.add_joint("j1", "spherical", "base", "l1")
    b.add_joint("j2", "revolute", "l1", "l2", xyz=(0, 0, 0.2), axis=(0, 1, 0))
    b.add_joint("j3", "spherical", "l2", "l3", xyz=(0, 0, 0.2))
    return b.build(floating_base=free)


@pytest.mark.parametrize("free", [False, True])
def test_joint_trajectory_rates_match_rotation_fd(free):
    model = _arm(free)
    sp = BSpline(model.nq, 10, degree=5, t_span=(0.0, 1.0), batch_shape=(2,))
    with torch.no_grad():
        sp.free.copy_(torch.randn(sp.free.shape, generator=torch.Generator().manual_seed(3), dtype=D) * 1.5)
    jt = JointTrajectory(model, sp)
    t = torch.linspace(0.05, 0.95, 13, dtype=D)
    h = 1e-5
    with torch.no_grad():
        q, qd, qdd = jt(t)
        qp, qdp, _ = jt(t + h)
        qm, qdm, _ = jt(t - h)
    assert q.shape == (2, 13, model.nq) and qd.shape == (2, 13, model.nv)
    # velocity derivative by FD of qd itself
    assert torch.allclose((qdp - qdm) / (2 * h), qdd, atol=1e-6)
    for name in model.joint_names:
        s = model.q_slice(name)
        jt_type = model.joint_types[model.joint_names.index(name)] if hasattr(model, "joint_types") else None
        rs = s if (s.stop - s.start) == 3 else (slice(s.start + 3, s.stop) if s.stop - s.start == 6 else None)
        if rs is None:
            assert torch.allclose(qd[..., s], (qp[..., s] - qm[..., s]) / (2 * h), atol=1e-6)
            continue
        R, Rp, Rm = so3.exp(q[..., rs]), so3.exp(qp[..., rs]), so3.exp(qm[..., rs])
        W = R.transpose(-1, -2) @ (Rp - Rm) / (2 * h)  # R^T R_dot = [psi x]
        vo = rs.start - s.start
        assert torch.allclose(so3.vex(W), qd[..., s][..., vo:vo + 3], atol=1e-6)
        assert (W + W.transpose(-1, -2)).abs().max() < 1e-6 * max(1.0, float(W.abs().max())) ** 3  # FD error h^2 |w|^3
        if s.stop - s.start == 6:  # free joint: v = R^T p_dot
            pdot = (qp[..., s.start:s.start + 3] - qm[..., s.start:s.start + 3]) / (2 * h)
            assert torch.allclose((R.transpose(-1, -2) @ pdot[..., None])[..., 0], qd[..., s][..., :3], atol=1e-6)
    # q, qd, qdd are consistent with the model's own kinematics: body velocity = FD of the pose
    fk = tc.forward_kinematics(model, q[0, 3], qd[0, 3], qdd[0, 3])
    fkp = tc.forward_kinematics(model, qp[0, 3])
    fkm = tc.forward_kinematics(model, qm[0, 3])
    pdot = (fkp.p - fkm.p) / (2 * h)
    assert torch.allclose((fk.R.transpose(-1, -2) @ pdot[..., None])[..., 0], fk.v, atol=1e-6)


def test_rotation_rates_gradient_finite_at_zero():
    model = _arm(False)
    sp = BSpline(model.nq, 8, degree=5, t_span=(0.0, 1.0), start=torch.zeros(model.nq), start_zero_derivs=2)
    jt = JointTrajectory(model, sp)
    q, qd, qdd = jt(torch.linspace(0, 1, 11, dtype=D))
    (qdd.square().sum() + qd.square().sum()).backward()
    assert torch.isfinite(sp.free.grad).all()


@pytest.mark.parametrize("free", [False, True])
def test_gradcheck_joint_trajectory(free, gen):
    """gradcheck of ``JointTrajectory`` itself: (q, qd, qdd) from a B-spline of rotation vectors (and a free
    joint's position and rotation vector) w.r.t. every parameter of the curve (free control points and a
    tied free start block), and the joint torques of those samples, through torch_cmtm's analytic backward
    of inverse dynamics and the rotation-vector chain rule."""
    model = _arm(free)
    sp = BSpline(model.nq, 7, degree=4, t_span=(0.0, 1.0), start_zero_derivs=1, end=torch.zeros(model.nq),
                 end_zero_derivs=1)
    jt = JointTrajectory(model, sp)
    names = [n for n, _ in jt.named_parameters()]
    assert names == ["curve.start_free", "curve.free"]
    params = tuple((torch.randn(p.shape, generator=gen, dtype=D) * 0.7).requires_grad_(True)
                   for p in jt.parameters())
    t = torch.linspace(0.05, 0.95, 5, dtype=D)

    def f(*xs):
        q, qd, qdd = torch.func.functional_call(jt, dict(zip(names, xs)), (t,))
        return q, qd, qdd, tc.inverse_dynamics(model, q, qd, qdd)

    assert torch.autograd.gradcheck(f, params, eps=1e-6, atol=1e-6)
    # and the curve really moves the joints: all four outputs depend on every parameter
    outs = f(*params)
    for o in outs:
        gs = torch.autograd.grad(o.square().sum(), params, retain_graph=True)
        assert all(float(g.abs().max()) > 1e-3 for g in gs)


def test_float32():
    sp = BSpline(3, 9, degree=5, t_span=(0.0, 1.0), dtype=torch.float32, start=torch.zeros(3), start_zero_derivs=2)
    y = sp(torch.linspace(0, 1, 5), 2)
    assert all(x.dtype == torch.float32 for x in y)


def test_joint_trajectory_bad_curve():
    model = _arm(False)
    with pytest.raises(ValueError, match="nq"):
        JointTrajectory(model, BSpline(model.nq + 1, 8, degree=3))
    with pytest.raises(ValueError, match="span"):
        Polynomial(2, 3, t_span=(0.0, 1.0))(torch.tensor([1.5], dtype=D))
