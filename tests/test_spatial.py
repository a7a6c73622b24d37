"""The spatial algebra and SO(3) helpers against independent references (finite differences, matrix
exponentials, SciPy, Pinocchio), float64, including the identities docs/conventions.md lists."""
from __future__ import annotations

import numpy as np
import pinocchio as pin
import torch
from scipy.spatial.transform import Rotation as Rot

import torch_cmtm as tc
from torch_cmtm import so3, spatial as sp

DT = torch.float64


def rn(gen, *shape, scale=1.0):
    return scale * torch.randn(*shape, generator=gen, dtype=DT)


def rand_R(gen, *batch):
    """Random rotations by an independent route (QR of a Gaussian matrix, det +1)."""
    Q, Rr = torch.linalg.qr(rn(gen, *batch, 3, 3))
    Q = Q * torch.sign(torch.diagonal(Rr, dim1=-2, dim2=-1))[..., None, :]
    return Q * torch.det(Q)[..., None, None]


def se3_exp(xi):
    """SE(3) exponential of a body twist [v; w] by the 4x4 matrix exponential: returns (R, p)."""
    Tw = torch.zeros(xi.shape[:-1] + (4, 4), dtype=DT)
    Tw[..., :3, :3] = so3.skew(xi[..., 3:])
    Tw[..., :3, 3] = xi[..., :3]
    E = torch.linalg.matrix_exp(Tw)
    return E[..., :3, :3], E[..., :3, 3]


def compose(R1, p1, R2, p2):
    return R1 @ R2, p1 + (R1 @ p2[..., None])[..., 0]


def close(a, b, tol, what=""):
    err = float((a - b).abs().max())
    assert err <= tol, f"{what}: max error {err:.3e} > {tol:.1e}"


E6 = torch.eye(6, dtype=DT)


# ---- the identities of docs/conventions.md --------------------------------------------------------------
def test_cmtm_is_second_order_jet_of_A(gen):
    """X(A, v, dv) = [[A,0,0],[A_dot,A,0],[A_ddot/2,A_dot,A]] where A(t) = A0 Exp(t v + t^2/2 dv) is a
    curve with body twist v and twist rate dv at t = 0; A_dot, A_ddot by central differences."""
    B = 4
    R0, p0, v, dv = rand_R(gen, B), rn(gen, B, 3), rn(gen, B, 6), rn(gen, B, 6)
    h = 1e-4

    def A_at(t):
        Rt, pt = se3_exp(t * v + 0.5 * t * t * dv)
        return sp.A(*reversed(compose(R0, p0, Rt, pt)))

    Am, Ap, A0 = A_at(-h), A_at(h), A_at(0.0)
    A_dot = (Ap - Am) / (2 * h)
    A_ddot = (Ap - 2 * A0 + Am) / (h * h)
    X = sp.cmtm(sp.A(p0, R0), v, dv)
    Z = torch.zeros(B, 6, 6, dtype=DT)
    close(X[:, :6, :6], A0, 1e-12, "A")
    close(X[:, 6:12, :6], A_dot, 1e-7, "A_dot")
    close(X[:, 12:, :6], A_ddot / 2, 1e-5, "A_ddot / 2")
    for blk in [(slice(0, 6), slice(6, 12)), (slice(0, 6), slice(12, 18)), (slice(6, 12), slice(12, 18))]:
        close(X[:, blk[0], blk[1]], Z, 0.0, "zero blocks")
    close(X[:, 6:12, 6:12], A0, 1e-12, "diag")
    close(X[:, 12:, 6:12], X[:, 6:12, :6], 0.0, "Toeplitz")
    # and the closed forms of docs/conventions.md
    Vx = sp.motion_cross(v)
    close(A_dot, A0 @ Vx, 1e-7, "A_dot = A[v.]")
    close(A_ddot, A0 @ (sp.motion_cross(dv) + Vx @ Vx), 1e-5, "A_ddot = A([dv.] + [v.]^2)")


def test_A_and_motion_cross_are_adjoints(gen):
    """A(p, R) is the adjoint of the 4x4 pose, and [v.] the adjoint of the twist (A(Exp xi) = exp([xi.]))."""
    xi = rn(gen, 5, 6)
    R, p = se3_exp(xi)
    close(sp.A(p, R), torch.linalg.matrix_exp(sp.motion_cross(xi)), 1e-12, "A(Exp xi) = exp([xi .])")
    # A maps body twists to the parent: the world velocity of a point
    R, p, v = rand_R(gen, 3), rn(gen, 3, 3), rn(gen, 3, 6)
    Vw = sp.A(p, R) @ v[..., None]
    x_body = rn(gen, 3, 3)
    # point velocity from the body twist vs from the world twist
    pt_world = p + (R @ x_body[..., None])[..., 0]
    vel_b = (R @ (v[:, :3] + torch.linalg.cross(v[:, 3:], x_body))[..., None])[..., 0]
    vel_w = Vw[:, :3, 0] + torch.linalg.cross(Vw[:, 3:, 0], pt_world)
    close(vel_b, vel_w, 1e-12, "A maps twists")


def test_cmtm_composition(gen):
    B = 5
    R1, p1, v1, a1 = rand_R(gen, B), rn(gen, B, 3), rn(gen, B, 6), rn(gen, B, 6)
    R2, p2, v2, a2 = rand_R(gen, B), rn(gen, B, 3), rn(gen, B, 6), rn(gen, B, 6)
    X12 = sp.cmtm(sp.A(p1, R1), v1, a1) @ sp.cmtm(sp.A(p2, R2), v2, a2)
    A2i = sp.A_inv(p2, R2)
    u = (A2i @ v1[..., None])[..., 0]
    v = u + v2
    a = (A2i @ a1[..., None])[..., 0] + a2 + sp.cross_motion(u, v2)
    R, p = compose(R1, p1, R2, p2)
    close(X12, sp.cmtm(sp.A(p, R), v, a), 1e-11, "X1 X2 = X(A1 A2, A2^-1 v1 + v2, ...)")


def test_force_identity_eq35(gen):
    a, h = rn(gen, 6, 6), rn(gen, 6, 6)
    lhs = sp.motion_cross(a).transpose(-1, -2) @ h[..., None]
    rhs = sp.force_cross(h) @ a[..., None]
    close(lhs, rhs, 1e-13, "[a.]^T h = [h ^.] a")
    close(sp.cross_force_dual(a, h), lhs[..., 0], 1e-13, "cross_force_dual")


def test_D_matrix_eq19_by_finite_differences(gen):
    """f = M dv - [v.]^T M v: df/d(dv) = M and df/dv = -D with D = [(M v) ^.] + [v.]^T M."""
    m, c, Ic = torch.tensor(2.3, dtype=DT), rn(gen, 3), rn(gen, 3, 3)
    Ic = Ic @ Ic.T + torch.eye(3, dtype=DT)
    M = sp.inertia_matrix(m, c, Ic)
    v, dv = rn(gen, 6), rn(gen, 6)
    f = lambda v_, dv_: M @ dv_ - sp.motion_cross(v_).T @ M @ v_
    eps = 1e-6
    Jv = torch.stack([(f(v + eps * E6[k], dv) - f(v - eps * E6[k], dv)) / (2 * eps) for k in range(6)], -1)
    Jdv = torch.stack([(f(v, dv + eps * E6[k]) - f(v, dv - eps * E6[k])) / (2 * eps) for k in range(6)], -1)
    D = sp.force_cross(M @ v) + sp.motion_cross(v).T @ M
    close(Jv, -D, 1e-8, "df/dv = -D")
    close(Jdv, M, 1e-8, "df/ddv = M")


def test_eq15_variation_of_X(gen):
    """dX/ds = X [(S dx) ^.] along the curve (A0 Exp(s alpha), v + s dv_, dv + s ddv_) (Eqs. 11-15)."""
    B = 3
    R0, p0, v, dv = rand_R(gen, B), rn(gen, B, 3), rn(gen, B, 6), rn(gen, B, 6)
    dx = rn(gen, B, 18)

    def X_at(s):
        Rs, ps = se3_exp(s * dx[:, :6])
        R, p = compose(R0, p0, Rs, ps)
        return sp.cmtm(sp.A(p, R), v + s * dx[:, 6:12], dv + s * dx[:, 12:])

    h = 1e-5
    dX = (X_at(h) - X_at(-h)) / (2 * h)
    X = X_at(0.0)
    dxi = (sp.S(v, dv) @ dx[..., None])[..., 0]
    close(dX, X @ sp.xi_cross(dxi), 1e-7, "Eq. 15")


def test_S_is_invertible(gen):
    v, dv = rn(gen, 4, 6), rn(gen, 4, 6)
    Si = torch.linalg.inv(sp.S(v, dv))
    # the closed form: [[E,0,0],[[v.],E,0],[[dv.],[v.],2E]]
    close(Si[:, 12:, :6], sp.motion_cross(dv), 1e-12, "S^-1 bottom-left = [dv.]")
    close(Si[:, 6:12, :6], sp.motion_cross(v), 1e-12, "S^-1 [v.]")


def test_S_inverse(gen):
    v, dv = rn(gen, 4, 6), rn(gen, 4, 6)
    E18 = torch.eye(18, dtype=DT)
    close(sp.S(v, dv) @ sp.S_inv(v, dv), E18.expand(4, 18, 18), 1e-13, "S S^-1")
    close(sp.S_inv(v, dv) @ sp.S(v, dv), E18.expand(4, 18, 18), 1e-13, "S^-1 S")


# ---- structured forms = dense matrices ---------------------------------------------------------------
def test_structured_transforms_equal_dense(gen):
    R, p, v, h = rand_R(gen, 2, 3), rn(gen, 2, 3, 3), rn(gen, 2, 3, 6), rn(gen, 2, 3, 6)
    Am = sp.A(p, R)
    mv = lambda M, x: (M @ x[..., None])[..., 0]
    close(sp.A_inv(p, R), torch.linalg.inv(Am), 1e-12, "A_inv")
    close(sp.transform_motion(R, p, v), mv(Am, v), 1e-13, "transform_motion")
    close(sp.inv_transform_motion(R, p, v), mv(torch.linalg.inv(Am), v), 1e-12, "inv_transform_motion")
    close(sp.transform_force(R, p, h), mv(torch.linalg.inv(Am).transpose(-1, -2), h), 1e-12, "transform_force")
    close(sp.inv_transform_force(R, p, h), mv(Am.transpose(-1, -2), h), 1e-13, "inv_transform_force")
    close(sp.cross_motion(v, h), mv(sp.motion_cross(v), h), 1e-13, "cross_motion")
    X = sp.cmtm(Am, v, h)
    close(sp.cmtm_inv(Am, v, h), torch.linalg.inv(X), 1e-10, "cmtm_inv")
    close(so3.vex(so3.skew(v[..., :3])), v[..., :3], 0.0, "vex(skew)")
    close(so3.skew(v[..., :3]) @ h[..., :3, None], torch.linalg.cross(v[..., :3], h[..., :3])[..., None], 1e-14, "skew")


def test_inertia_matrix_vs_pinocchio(gen):
    m, c, Ic = 1.7, rn(gen, 3), rn(gen, 3, 3)
    Ic = Ic @ Ic.T
    ref = pin.Inertia(m, c.numpy(), Ic.numpy()).matrix()
    close(sp.inertia_matrix(torch.tensor(m, dtype=DT), c, Ic), torch.as_tensor(ref), 1e-13, "Eq. 16")


# ---- SO(3) --------------------------------------------------------------------------------------------------
def _rotvecs(gen):
    ax = rn(gen, 6, 3)
    ax = ax / ax.norm(dim=-1, keepdim=True)
    ang = torch.tensor([1e-9, 1e-5, 0.3, 1.7, np.pi - 1e-4, np.pi - 1e-7], dtype=DT)[:, None]
    return torch.cat((ax * ang, _in_ball(rn(gen, 20, 3))), 0)


def _in_ball(r):
    """Wrap rotation vectors to angle < pi (so log(exp(r)) = r)."""
    t = r.norm(dim=-1, keepdim=True)
    return r / t * torch.remainder(t, np.pi - 1e-3)


def test_exp_log_round_trip_and_scipy(gen):
    r = _rotvecs(gen)
    R = so3.exp(r)
    close(R, torch.as_tensor(Rot.from_rotvec(r.numpy()).as_matrix()), 1e-14, "exp vs scipy")
    close(R.transpose(-1, -2) @ R, torch.eye(3, dtype=DT).expand_as(R), 1e-14, "orthonormal")
    close(so3.log(R), r, 1e-9, "log(exp(r)) = r")  # near pi the angle is determined to ~eps / sin
    close(so3.log(R)[:2], r[:2], 1e-20, "log at tiny angles keeps relative precision")
    close(so3.log(R), torch.as_tensor(Rot.from_matrix(R.numpy()).as_rotvec()), 1e-9, "log vs scipy")
    # exactly pi, and identity
    Rpi = so3.exp(torch.tensor([0.0, 0.0, np.pi], dtype=DT))
    assert abs(float(so3.log(Rpi).norm()) - np.pi) < 1e-12
    close(so3.log(torch.eye(3, dtype=DT)), torch.zeros(3, dtype=DT), 0.0, "log(E)")


def test_right_jacobian_by_finite_differences(gen):
    """R(r + e dr) = R(r) exp(e Jr(r) dr) + O(e^2): Jr by central differences of log(R^T R(r + e dr))."""
    r = torch.cat((_rotvecs(gen)[:5], _in_ball(rn(gen, 5, 3))))
    eps = 1e-6
    R = so3.exp(r)
    Jfd = torch.stack([(so3.log(R.transpose(-1, -2) @ so3.exp(r + eps * e))
                        - so3.log(R.transpose(-1, -2) @ so3.exp(r - eps * e))) / (2 * eps)
                       for e in torch.eye(3, dtype=DT)], -1)
    keep = r.norm(dim=-1) < np.pi - 1e-3  # the FD stencil crosses pi for the near-pi samples
    close(so3.right_jacobian(r)[keep], Jfd[keep], 1e-8, "Jr")
    # inverse: r(s) = log(exp(r) exp(s w)) has r'(0) = Jr^-1 w
    Jifd = torch.stack([(so3.log(R @ so3.exp(eps * e)) - so3.log(R @ so3.exp(-eps * e))) / (2 * eps)
                        for e in torch.eye(3, dtype=DT)], -1)
    close(so3.right_jacobian_inv(r)[keep], Jifd[keep], 1e-7, "Jr^-1")
    close(so3.right_jacobian_inv(r) @ so3.right_jacobian(r), torch.eye(3, dtype=DT).expand(len(r), 3, 3),
          1e-9, "Jr^-1 Jr")


def test_right_jacobian_dot_by_finite_differences(gen):
    r0 = torch.cat((torch.tensor([[1e-7, -2e-7, 3e-8], [1e-3, 0.0, 2e-3]], dtype=DT), _in_ball(rn(gen, 6, 3))))
    r1, r2 = rn(gen, 8, 3), rn(gen, 8, 3)
    h = 1e-5
    Jt = lambda t: so3.right_jacobian(r0 + t * r1 + t * t * r2)
    fd = (Jt(h) - Jt(-h)) / (2 * h)
    close(so3.right_jacobian_dot(r0, r1), fd, 1e-8, "Jr_dot")
    # and w_dot = Jr r_ddot + Jr_dot r_dot, with w = Jr(r) r_dot the local angular velocity
    w = lambda t: (Jt(t) @ (r1 + 2 * t * r2)[..., None])[..., 0]
    wdot_fd = (w(h) - w(-h)) / (2 * h)
    wdot = (so3.right_jacobian(r0) @ (2 * r2)[..., None] + so3.right_jacobian_dot(r0, r1) @ r1[..., None])[..., 0]
    close(wdot, wdot_fd, 1e-8, "w_dot")


def test_local_angular_velocity_is_right_jacobian_times_rate(gen):
    """R^T R_dot = [(Jr r_dot) x] (the convention the spherical/free joints rely on)."""
    r, rd = _in_ball(rn(gen, 6, 3)), rn(gen, 6, 3)
    h = 1e-6
    Rd = (so3.exp(r + h * rd) - so3.exp(r - h * rd)) / (2 * h)
    W = so3.exp(r).transpose(-1, -2) @ Rd
    close(so3.vex(W), (so3.right_jacobian(r) @ rd[..., None])[..., 0], 1e-8, "w = Jr r_dot")


def test_quaternion_round_trips_and_scipy(gen):
    r = _rotvecs(gen)
    qt = so3.rotvec_to_quat(r)
    sc = Rot.from_rotvec(r.numpy()).as_quat()  # x y z w
    ref = torch.as_tensor(np.concatenate((sc[:, 3:], sc[:, :3]), 1))
    ref = torch.where(ref[:, :1] < 0, -ref, ref)
    close(qt, ref, 1e-14, "rotvec_to_quat vs scipy")
    close(so3.quat_to_matrix(qt), so3.exp(r), 1e-14, "quat_to_matrix")
    close(so3.matrix_to_quat(so3.exp(r)), qt, 1e-12, "matrix_to_quat")
    close(so3.quat_to_rotvec(qt), r, 1e-9, "quat_to_rotvec")
    # the sign of the quaternion and its norm do not matter
    close(so3.quat_to_rotvec(-3.0 * qt), r, 1e-9, "quat_to_rotvec(-3 q)")
    close(so3.quat_to_matrix(-2.0 * qt), so3.exp(r), 1e-14, "quat_to_matrix(-2 q)")
    # all four branches of Shepperd's method: rotations by ~pi about each axis and the identity
    for R in [torch.eye(3, dtype=DT)] + [so3.exp((np.pi - 1e-3) * e) for e in torch.eye(3, dtype=DT)]:
        close(so3.quat_to_matrix(so3.matrix_to_quat(R)), R, 1e-14, "matrix -> quat -> matrix")


def test_so3_float32(gen):
    r = _in_ball(rn(gen, 10, 3)).float()
    R = so3.exp(r)
    assert R.dtype == torch.float32
    close(so3.log(R).double(), r.double(), 1e-5, "float32 round trip")
    close(so3.exp(torch.full((3,), 1e-5)).double(), torch.eye(3, dtype=DT), 1e-4, "float32 tiny angle")


# ---- the recursion equals the dense CMTM chain product ---------------------------------------------------------
def _small_chain():
    b = tc.ModelBuilder(name="chain")
    rv = lambda *x: so3.exp(torch.tensor(x, dtype=DT)).numpy()
    for n in ("b0", "b1", "b2", "b3", "b4"):
        b.add_link(n, mass=1.0)
    b.add_joint("j1", "revolute", "b0", "b1", xyz=(0.1, 0.0, 0.3), rot=rv(0.2, -0.1, 0.4), axis=(1, 1, 0))
    b.add_joint("j2", "prismatic", "b1", "b2", xyz=(0.0, 0.2, 0.0), rot=rv(0.0, 0.5, 0.0), axis=(0, 0, 1))
    b.add_joint("j3", "fixed", "b2", "b3", xyz=(0.0, 0.0, 0.1), rot=rv(0.3, 0.0, 0.0))
    b.add_joint("j4", "spherical", "b3", "b4", xyz=(0.05, 0.0, 0.0), rot=rv(0.0, 0.0, -0.7))
    return b.build(floating_base=True)


def test_recursion_equals_dense_cmtm_product(gen):
    m = _small_chain()
    q, qd, qdd = rn(gen, 3, m.nq), rn(gen, 3, m.nv), rn(gen, 3, m.nv)
    fk = tc.forward_kinematics(m, q, qd, qdd)
    Xfk = fk.X  # (3, L, 18, 18)
    Z3 = torch.zeros(3, dtype=DT)
    X_body = []
    for b in range(m.nb):
        s, n = m.q_start[b], m.nqj[b]
        t = m.jtype[b]
        qb, vb, ab = q[:, s:s + n], qd[:, s:s + n], qdd[:, s:s + n]
        # the joint's relative motion, built here from its definition (not from joint_transform)
        if t == tc.FREE:
            Rj, pj = so3.exp(qb[:, 3:]), qb[:, :3]
            K = torch.eye(6, dtype=DT)
        elif t == tc.REVOLUTE:
            Rj, pj = so3.exp(qb * m.axis[b]), Z3.expand(3, 3)
            K = torch.cat((Z3, m.axis[b]))[:, None]
        elif t == tc.PRISMATIC:
            Rj, pj = torch.eye(3, dtype=DT).expand(3, 3, 3), qb * m.axis[b]
            K = torch.cat((m.axis[b], Z3))[:, None]
        elif t == tc.SPHERICAL:
            Rj, pj = so3.exp(qb), Z3.expand(3, 3)
            K = torch.cat((torch.zeros(3, 3, dtype=DT), torch.eye(3, dtype=DT)))
        else:
            raise AssertionError("no fixed joints between bodies except the root")
        zero = torch.zeros(3, 6, dtype=DT)
        X0 = sp.cmtm(sp.A(m.p0[b], m.R0[b]).expand(3, 6, 6), zero, zero)
        Xj = sp.cmtm(sp.A(pj, Rj), (K @ vb[..., None])[..., 0], (K @ ab[..., None])[..., 0])
        Xrel = X0 @ Xj
        X_body.append(Xrel if m.parent[b] < 0 else X_body[m.parent[b]] @ Xrel)
    for i, name in enumerate(m.link_names):
        b = m.link_body[i]
        zero = torch.zeros(3, 6, dtype=DT)
        Xl = X_body[b] @ sp.cmtm(sp.A(m.link_p[i], m.link_R[i]).expand(3, 6, 6), zero, zero)
        close(Xfk[:, i], Xl, 1e-12, f"link {name}")
    assert len(m.link_names) == 5 and m.nb == 4  # b3 merged into b2's body


def test_so3_derivatives_have_finite_gradients_at_zero():
    """The small-angle branches must not leak NaN gradients from the unused large-angle branch."""
    rd = torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64)
    for f in (so3.exp, so3.right_jacobian, so3.right_jacobian_inv, lambda r: so3.right_jacobian_dot(r, rd)):
        r = torch.zeros(3, dtype=torch.float64, requires_grad=True)
        f(r).sum().backward()
        assert torch.isfinite(r.grad).all()
    r = torch.tensor([1e-9, -2e-9, 0.5e-9], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: so3.right_jacobian_dot(x, rd), (r,))
