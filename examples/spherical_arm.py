#!/usr/bin/env python
"""Dynamic collision-free motion of a redundant arm of five spherical joints (seed paper, section 3.1).

Five ball joints in series (links 0.2 m, 3 kg, CoM 0.1 m along z, I_c = diag(11.2, 11.2, 2.4)e-3), no
gravity. The end effector (tip of link 5) starts at rest at [0 0 1] (t = 0), passes [0 1 0] (t = 1 s)
and stops at [1 0 0] (t = 2 s) with zero joint velocities and accelerations. Six square hollow
obstacles (four cylinders, diameter 0.1 m, length 0.4 m, centre lines forming a 0.4 m square) sit at
0.4 m and 0.8 m along x, y and z. Constraints: |tau| < 0.1 Nm on the base joint, < 20 Nm on the
others; every joint centre 2..5 at least 0.15 m from every cylinder's centre line; joint centres
pairwise at least 0.1 m apart (constraints on the joint centres only, as the paper states them).

How this differs from the paper, honestly. The paper parameterises all five joints by B-splines of
rotation vectors and penalises the base torque. Here only the *shape* (joints 2..5, 12 rotation-vector
coordinates, a degree-5 B-spline with 64 control points, zero end velocities and accelerations by
construction, section 2.1) is a decision variable. The base joint is not a free B-spline: its local
angular velocity follows the zero-angular-momentum connection

    psi_1 = -G(s)^-1 L_s(s, s_dot)         (link-1 frame)

with G the locked inertia of the whole arm about the origin and L_s the angular momentum of the shape
motion with the base held. With no gravity the base torque is the rate of change of the arm's angular
momentum about the origin (checked in the tests), so tau_base = 0 by construction and the 0.1 Nm
constraint holds with a wide margin; what is left to the optimiser is the geometry and the via points,
i.e. choosing shape loops whose zero-momentum holonomy turns the arm z -> y -> x, like a falling cat
(the arm cannot simply swing - its angular momentum must stay ~0 - and no 0.2 m link can
cross a hoop's centre line, so the joints slide out through the holes, fold, and the folded arm
reorients by shape changes). The full-coordinate formulation with a penalised base torque stalled at
0.46 Nm here.

Evaluation (every term on torch_cmtm's C++ kernels and analytic backward, nothing but the samples):
G and L_s in closed form from one ``forward_kinematics`` of the shape (Eq. 10); the base rate exactly,
``psi_1_dot = -G^-1 b_1`` with ``b_1`` the base torque of ``inverse_dynamics`` at zero base
acceleration (Eqs. 18, 31, 36: the base torque is affine in the base acceleration, and zero along the
connection), so the residual base torque is round-off; the base orientation R_1 by a 4th-order Magnus
scheme on the samples' ``(psi_1, psi_1_dot)``; joint torques by ``inverse_dynamics``; distances to the
cylinder centre lines by inner products with the segments (:class:`SegmentDistances`).

Stages (torch_cmtm.optim, ``inner="batched_lbfgs"``: one L-BFGS per start, so starts of different
penalty scales do not slow each other down): (1) penalty method from random shape loops, 201 samples,
the starts split over two worker processes (both cores); (2, off by default) augmented Lagrangian on
201 samples; (3) augmented Lagrangian from the best start on 401 samples. Inside the optimiser the
limits are tightened by small margins so the true ones hold on every sample and, usually, between
samples; when the 4001-sample check finds one broken between the samples (a torque peak narrower than the
grid), stage 3 runs again from its solution on a grid twice as fine (``--refine``, at most twice). The
4001-sample check is printed.

    python examples/spherical_arm.py --out traj.npz --fig-dir figs
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time
from typing import NamedTuple

# torch's OpenMP threads sleep instead of spinning while they wait: with two threads on a loaded 2-core
# machine, spinning made a run ~10x slower here (set before torch is imported; an explicit value wins)
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402

import torch_cmtm as tc
from torch_cmtm import so3
from torch_cmtm.optim import augmented_lagrangian, penalty_method
from torch_cmtm.trajectory import BSpline

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

MJCF_PATH = os.path.join(ROOT, "models", "spherical_arm.xml")
SHAPE_PATH = os.path.join(ROOT, "examples", "data", "spherical_arm_shape.pt")
T_END = 2.0
TARGETS = ((0.0, (0.0, 0.0, 1.0)), (1.0, (0.0, 1.0, 0.0)), (2.0, (1.0, 0.0, 0.0)))
TAU_BASE, TAU_OTHER = 0.1, 20.0
CLEARANCE, SELF_DIST = 0.15, 0.1
VIA_TOL = 1e-3  # m: the via and end points are met to 1 mm
# optimiser margins: torques 3 % below the limit, clearance 0.5 % and self distance 1 % above it; the
# via and end points to 0.5 mm (the 400-step base orientation is within ~1e-5 of the 4000-step one)
MARGINS = dict(tau=0.03, clear=0.005, self=0.01, via=0.5e-3, end=0.5e-3)


# ------------------------------------------------------------------------------------------------------
# model and geometry
def build_model(dtype=torch.float64) -> tc.Model:
    """``models/spherical_arm.xml`` through ``load_mjcf`` (links link1..link5 and the "ee" site)."""
    return tc.load_mjcf(MJCF_PATH).to(dtype)


def hoop_segments() -> np.ndarray:
    """The 24 cylinder centre lines (24, 2, 3): for each axis a and centre c in (0.4, 0.8), a 0.4 m
    square in the plane x_a = c, each side a segment of length 0.4 m."""
    segs = []
    for a in range(3):
        u, v = [i for i in range(3) if i != a]
        for c in (0.4, 0.8):
            for side in (-0.2, 0.2):
                for (fix, run) in ((u, v), (v, u)):
                    p0, p1 = np.zeros(3), np.zeros(3)
                    p0[a] = p1[a] = c
                    p0[fix] = p1[fix] = side
                    p0[run], p1[run] = -0.2, 0.2
                    segs.append((p0, p1))
    return np.array(segs)


def segment_distance(P: torch.Tensor, A: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
    """Distance from points P (..., K, 3) to segments [A, B] (S, 3): (..., K, S)."""
    d = B - A
    rel = P[..., :, None, :] - A
    s = ((rel * d).sum(-1) / (d * d).sum(-1)).clamp(0.0, 1.0)
    return (rel - s[..., None] * d).norm(dim=-1)


class SegmentDistances:
    """:func:`segment_distance` for fixed segments [A, B] (S, 3), vectorised for the optimiser: with
    ``d = B - A`` and ``s = clamp((P.d - A.d) / |d|^2, 0, 1)``, ``|P - A - s d|^2 = |P|^2 - 2 P.A + |A|^2
    - s (2 (P.d - A.d) - s |d|^2)``, i.e. two (3, S) matrix products and no (..., K, S, 3) intermediates.
    The expansion costs a few digits where |P|, |A| >> the distance (here both <= ~1 m against 0.15 m:
    ~1e-15 m)."""

    def __init__(self, A: torch.Tensor, B: torch.Tensor):
        self.A, self.d = A, B - A
        self.dd = (self.d * self.d).sum(-1)
        self.Ad = (A * self.d).sum(-1)
        self.AA = (A * A).sum(-1)

    def __call__(self, P: torch.Tensor) -> torch.Tensor:
        Pd = P @ self.d.T - self.Ad
        s = (Pd / self.dd).clamp(0.0, 1.0)
        sq = (P * P).sum(-1, keepdim=True) - 2 * (P @ self.A.T) + self.AA - s * (2 * Pd - s * self.dd)
        return sq.clamp(min=1e-30).sqrt()


def pair_distances(P: torch.Tensor) -> torch.Tensor:
    """Pairwise distances of the 5 joint centres, i < j: (..., 10)."""
    i, j = torch.triu_indices(5, 5, 1)
    return (P[..., i, :] - P[..., j, :]).norm(dim=-1)


def arm_points(model: tc.Model, q: torch.Tensor):
    """Joint centres 1..5 (..., 5, 3) and end effector (..., 3) in the world by ``forward_kinematics``
    (CMTM products, Eq. 10): the joint centre of link k is its frame origin, the end effector the "ee"
    site 0.2 m along link 5's z axis."""
    fk = tc.forward_kinematics(model, q)
    idx = [model.link(f"link{k}") for k in range(1, 6)]
    return fk.p[..., idx, :], fk.p[..., model.link("ee"), :]


# ------------------------------------------------------------------------------------------------------
# zero-momentum connection and Magnus integration
def rot_rates(r, rd, rdd):
    """Local angular velocity and acceleration of rotation vectors r(t): ``psi = Jr(r) r_dot``,
    ``psi_dot = Jr r_ddot + Jr_dot r_dot`` (section 2.1's rotation-vector parameterisation), with
    ``Jr = E - b [r x] + c [r x]^2`` applied by cross products (no 3x3 matrices): r, rd, rdd (..., 3)."""
    t2, t, small = so3._angle_coeffs(r)
    _, b, c = so3._sinc_terms(r)
    tt = t * t  # the safe angle squared (1 on the small branch)
    s, co = torch.sin(t), torch.cos(t)
    # d b / d(t^2), d c / d(t^2), with Taylor branches near zero (as so3.right_jacobian_dot)
    db = torch.where(small, -1.0 / 24 + t2 / 360, (t * s - 2 * (1 - co)) / (2 * tt * tt))
    dc = torch.where(small, -1.0 / 120 + t2 / 2520, (3 * s - t * co - 2 * t) / (2 * tt * tt * t))
    du = 2 * (r * rd).sum(-1, keepdim=True)  # d(t^2)/dt
    b, c, db, dc = b[..., None], c[..., None], db[..., None] * du, dc[..., None] * du
    cross = torch.linalg.cross
    r_rd, r_rdd = cross(r, rd), cross(r, rdd)
    r_r_rd = cross(r, r_rd)
    w = rd - b * r_rd + c * r_r_rd
    dw = rdd - b * r_rdd + c * cross(r, r_rdd) - db * r_rd + dc * r_r_rd + c * cross(rd, r_rd)
    return w, dw


def angular_momentum(M, R, p, v, w):
    """World angular momentum about the origin, ``sum_b R_b n_b + p_b x R_b f_b`` with
    ``[f_b; n_b] = M_b [v_b; w_b]`` (Eq. 16 inertia, body-frame twists): M (K, 6, 6), R (..., K, 3, 3),
    p, v, w (..., K, 3) -> (..., 3)."""
    h = (M @ torch.cat((v, w), -1)[..., None])[..., 0]
    f = (R @ h[..., :3, None])[..., 0]
    n = (R @ h[..., 3:, None])[..., 0]
    return (n + torch.linalg.cross(p, f, dim=-1)).sum(-2)


class Connection:
    """The zero-angular-momentum connection of the arm: for shapes r (..., 12) (rotation vectors of
    joints 2..5) and their first two derivatives, ``psi_1 = -G^-1 L_s`` in link 1's frame, where
    ``L_s`` is the angular momentum of the shape motion with the base at rest and identity orientation
    and ``G`` (..., 3, 3) the locked inertia of the whole arm about the origin (the base block of the
    mass matrix). Both come in closed form from one ``tc.forward_kinematics`` of ``q = (0, r)``,
    ``qd = (0, w)`` (C++ forward, analytic backward):

        L_s = sum_b R_b n_b + p_b x R_b f_b,   [f_b; n_b] = M_b [v_b; w_b]
        G = sum_b R_b Ibar_b R_b^T + m_b (|p_b|^2 E - p_b p_b^T) + 2 (u_b . p_b) E - p_b u_b^T - u_b p_b^T

    with ``Ibar_b`` the rotational inertia about the body origin and ``u_b = R_b m_b c_b`` (the lower
    right block of ``A_b^-T M_b A_b^-1``). Returns ``q``, the shape's local rates ``w, dw`` (..., 12),
    ``psi1`` (..., 3), ``G``, the base-frame joint centres ``P`` (..., 5, 3) and end effector ``ee``."""

    def __init__(self, model: tc.Model):
        self.model = model
        self.links = [model.link(f"link{k}") for k in range(1, 6)]
        self.ee = model.link("ee")
        self.M = model.M[[model.link_body[i] for i in self.links]]
        self.mass = self.M[:, 0, 0]
        self.mc = torch.stack((-self.M[:, 4, 2], self.M[:, 3, 2], -self.M[:, 3, 1]), -1)  # m c from [m c x]
        self.Ibar = self.M[:, 3:, 3:]

    def __call__(self, r, rd, rdd):
        sh = r.shape[:-1]
        w, dw = rot_rates(r.reshape(*sh, 4, 3), rd.reshape(*sh, 4, 3), rdd.reshape(*sh, 4, 3))
        w, dw = w.reshape(*sh, 12), dw.reshape(*sh, 12)
        z = r.new_zeros(*sh, 3)
        q = torch.cat((z, r), -1)
        fk = tc.forward_kinematics(self.model, q, torch.cat((z, w), -1))
        L = self.links
        R, p = fk.R[..., L, :, :], fk.p[..., L, :]
        # products with the constant per-body inertias and sums over bodies as einsums (batched matmuls)
        h = torch.einsum("kij,...kj->...ki", self.M, fk.twist[..., L, :])  # body momenta [f; n]
        f = torch.einsum("...kij,...kj->...ki", R, h[..., :3])
        n = torch.einsum("...kij,...kj->...ki", R, h[..., 3:])
        Ls = (n + torch.linalg.cross(p, f, dim=-1)).sum(-2)
        u = torch.einsum("...kij,kj->...ki", R, self.mc)
        RIR = torch.einsum("...kil,...kml->...im", torch.einsum("...kij,kjl->...kil", R, self.Ibar), R)
        A = self.mass[:, None] * p + u
        S = torch.einsum("...ki,...kj->...ij", A, p) + torch.einsum("...ki,...kj->...ij", p, u)
        trace = ((A + u) * p).sum((-1, -2))
        G = RIR - S + trace[..., None, None] * torch.eye(3, dtype=r.dtype, device=r.device)
        psi1 = -torch.linalg.solve(G, Ls[..., None])[..., 0]
        return dict(q=q, w=w, dw=dw, psi1=psi1, G=G, P=p, ee=fk.p[..., self.ee, :])


def prefix_products(E: torch.Tensor) -> torch.Tensor:
    """Inclusive prefix products ``E_0, E_0 E_1, ...`` of rotations (..., N, 3, 3) along dim -3 by a
    log-depth (Hillis-Steele) scan: no Python loop over the samples."""
    n, k = E.shape[-3], 1
    while k < n:
        E = torch.cat((E[..., :k, :, :], E[..., :-k, :, :] @ E[..., k:, :, :]), -3)
        k *= 2
    return E


def magnus4(w0: torch.Tensor, w1: torch.Tensor, d0: torch.Tensor, d1: torch.Tensor, dt: float) -> torch.Tensor:
    """4th-order Magnus step of ``R_dot = R [psi x]`` from the angular velocities ``w0, w1`` and their
    rates ``d0, d1`` at the two ends of the step (Hermite data: no samples inside the step):
    ``Omega = dt/2 (w0 + w1) + dt^2/12 (d0 - d1) + dt^2/12 (w0 x w1)``, ``R+ = R exp(Omega)``. The first two
    terms are the Hermite (corrected trapezoid) quadrature of ``int psi`` and the last the commutator term
    ``dt^3/12 a0 x a1`` of ``psi = a0 + a1 (t - t_mid)``, both with O(dt^5) local error."""
    om = 0.5 * dt * (w0 + w1) + (dt * dt / 12.0) * (d0 - d1 + torch.linalg.cross(w0, w1, dim=-1))
    return so3.exp(om)


# ------------------------------------------------------------------------------------------------------
# initial shapes with the right topology
def _smooth(u):
    u = np.clip(u, 0.0, 1.0)
    return u ** 3 * (10 - 15 * u + 6 * u * u)


def fold_shape(u, fold=math.radians(72.0), wb=(0.0, 0.21), wc=(0.11, 0.28)):
    """Accordion fold in the plane normal to a = (-1, 1, 0)/sqrt2 (link-1 frame) on phase-local times
    u: relative angles (2b, c - b, -2c, c) about a as rotation vectors (T, 12); joints 3 and 5 slide
    back along the hoop axis, joints 2 and 4 move towards the hoops' corners, where the holes are widest."""
    a = np.array([-1.0, 1.0, 0.0]) / math.sqrt(2.0)
    b = fold * _smooth((u - wb[0]) / (wb[1] - wb[0]))
    c = fold * _smooth((u - wc[0]) / (wc[1] - wc[0]))
    ang = np.stack((2 * b, c - b, -2 * c, c), -1)
    return (ang[..., None] * a).reshape(len(u), 12)


def loop_offsets(u, coef, u0=0.28, u1=0.72):
    """Closed shape loop ``sin^3(pi tau) sum_j a_j sin(2 pi j tau) + b_j cos(2 pi j tau)`` on
    tau = (u - u0)/(u1 - u0) in [0, 1]; coef (2, J, 12)."""
    tau = np.clip((u - u0) / (u1 - u0), 0.0, 1.0)
    k = 2 * math.pi * np.arange(1, coef.shape[1] + 1)
    ph = tau[:, None] * k
    return np.sin(math.pi * tau)[:, None] ** 3 * (np.sin(ph) @ coef[0] + np.cos(ph) @ coef[1])


def initial_shape(t, rng, amp=0.3, harmonics=2):
    """Shape (T, 12) on [0, 2]: in each second fold, a random closed loop (its zero-momentum holonomy
    is what turns the folded arm), unfold (the fold mirrored in time)."""
    out = np.zeros((len(t), 12))
    for ph in range(2):
        m = (t >= ph) & (t <= ph + 1)
        u = t[m] - ph
        coef = amp * rng.standard_normal((2, harmonics, 12))
        out[m] = fold_shape(np.where(u > 0.5, 1.0 - u, u)) + loop_offsets(u, coef)
    return out


# ------------------------------------------------------------------------------------------------------
class ArmProblem:
    """Shape B-spline (batch, n_ctrl, 12) on [0, 2]; base by the connection and Magnus integration.

    ``set_grid(N)``: N steps, N + 1 samples (N even so that t = 1 s is a sample); every quantity is
    evaluated at the samples only. The base rate ``psi_1_dot`` is exact: the base torque is affine in the
    base acceleration, ``tau_1(x) = G x + b_1`` (G the locked inertia, ``b_1`` = inverse dynamics with
    ``x = 0``), and the true ``psi_1_dot`` is the x that keeps the angular momentum at zero, i.e. makes
    ``tau_1 = 0``: ``psi_1_dot = -G^-1 b_1`` (no finite differences; the residual base torque is round-off).
    The base orientation follows from ``(psi_1, psi_1_dot)`` at the samples by the 4th-order Magnus
    scheme of :func:`magnus4`."""

    def __init__(self, model=None, n_ctrl=64, N=200, batch=1, dtype=torch.float64):
        self.model = build_model(dtype) if model is None else model
        self.dtype = dtype
        self.con = Connection(self.model)
        self.spline = BSpline(12, n_ctrl, degree=5, t_span=(0.0, T_END), batch_shape=(batch,),
                              start=torch.zeros(12, dtype=dtype), end=None, start_zero_derivs=2,
                              end_zero_derivs=2, dtype=dtype)
        self.segs = torch.tensor(hoop_segments(), dtype=dtype)
        self.seg_dist = SegmentDistances(self.segs[:, 0], self.segs[:, 1])
        self.set_grid(N)

    def set_grid(self, N: int):
        if N % 2:
            raise ValueError(f"ArmProblem.set_grid: N must be even so that t = 1 s is a sample, got {N}")
        self.N, self.dt = N, T_END / N
        self.t = torch.linspace(0.0, T_END, N + 1, dtype=self.dtype)

    def params(self):
        return [self.spline.free, self.spline.end_free]

    @torch.no_grad()
    def set_shape(self, t, shape):
        """Least-squares fit of the control points (the free ones and the free end block) to shape
        samples (batch, T, 12) at times t."""
        sp = self.spline
        Bm = sp.basis(torch.as_tensor(t, dtype=self.dtype), 0)[0]
        y = torch.as_tensor(shape, dtype=self.dtype)
        ns, ne = sp.n_start, sp.n_ctrl - sp.n_end
        A = torch.cat((Bm[:, ns:ne], Bm[:, ne:].sum(-1, keepdim=True)), -1).double().numpy()
        # numpy's least squares: torch's (MKL) gives run-to-run different last bits here, and the
        # optimisation amplifies them; this keeps a seed's run reproducible
        sol = torch.as_tensor(np.stack([np.linalg.lstsq(A, yb, rcond=None)[0] for yb in y.double().numpy()]),
                              dtype=self.dtype)
        sp.free.copy_(sol[:, :-1])
        sp.end_free.copy_(sol[:, -1:])

    @torch.no_grad()
    def load_state(self, state, perturb=0.0, seed=0):
        """Control points from ``state`` (dict free (n_free, 12), end (1, 12)) into every start; starts
        after the first are perturbed by ``perturb`` * N(0, 1)."""
        g = torch.Generator().manual_seed(seed)
        for b in range(self.spline.free.shape[0]):
            noise = torch.randn(state["free"].shape, generator=g, dtype=self.dtype)
            self.spline.free[b] = state["free"].to(self.dtype) + (b > 0) * perturb * noise
            self.spline.end_free[b] = state["end"].to(self.dtype)

    def state(self, b: int):
        return dict(free=self.spline.free[b].detach().clone(), end=self.spline.end_free[b].detach().clone(),
                    n_ctrl=self.spline.n_ctrl, degree=self.spline.degree)

    def evaluate(self):
        """Per start and grid sample: base orientation R1, shape r, qd, qdd, tau, joint centres P,
        end effector, obstacle and pair distances."""
        r, rd, rdd = self.spline(self.t, 2)
        c = self.con(r, rd, rdd)
        q0, psi, G = c["q"], c["psi1"], c["G"]  # no gravity: nothing depends on the base orientation
        qd = torch.cat((psi, c["w"]), -1)
        b = tc.inverse_dynamics(self.model, q0, qd, torch.cat((torch.zeros_like(psi), c["dw"]), -1))
        dpsi = -torch.linalg.solve(G, b[..., :3, None])[..., 0]
        qdd = torch.cat((dpsi, c["dw"]), -1)
        tau = tc.inverse_dynamics(self.model, q0, qd, qdd)
        steps = magnus4(psi[:, :-1], psi[:, 1:], dpsi[:, :-1], dpsi[:, 1:], self.dt)
        I = torch.eye(3, dtype=self.dtype).expand(psi.shape[0], 1, 3, 3)
        R1 = torch.cat((I, prefix_products(steps)), -3)
        P = torch.einsum("...ij,...kj->...ki", R1, c["P"])  # world joint centres
        ee = (R1 @ c["ee"][..., None])[..., 0]
        dobs = self.seg_dist(P[..., 1:, :])
        return dict(R1=R1, r=q0[..., 3:], qd=qd, qdd=qdd, tau=tau, P=P, ee=ee, dobs=dobs,
                    dself=pair_distances(P))

    def fun(self):
        """(cost, constraints) for :mod:`torch_cmtm.optim`: each g scaled by its (tightened) limit,
        feasible iff <= 0; cost a small acceleration regulariser."""
        e = self.evaluate()
        B, m = e["tau"].shape[0], MARGINS
        t1 = torch.tensor(TARGETS[1][1], dtype=self.dtype)
        t2 = torch.tensor(TARGETS[2][1], dtype=self.dtype)
        tau = e["tau"]
        g = {
            "via": (e["ee"][:, self.N // 2] - t1).norm(dim=-1, keepdim=True) / m["via"] - 1.0,
            "end": (e["ee"][:, -1] - t2).norm(dim=-1, keepdim=True) / m["end"] - 1.0,
            "tau_base": tau[..., :3].abs().reshape(B, -1) / (TAU_BASE * (1 - m["tau"])) - 1.0,
            "tau_joints": tau[..., 3:].abs().reshape(B, -1) / (TAU_OTHER * (1 - m["tau"])) - 1.0,
            "obstacle": 1.0 - e["dobs"].reshape(B, -1) / (CLEARANCE * (1 + m["clear"])),
            "self": 1.0 - e["dself"].reshape(B, -1) / (SELF_DIST * (1 + m["self"])),
        }
        return 1e-6 * e["qdd"].square().mean((-1, -2)), g

    @torch.no_grad()
    def samples(self, b: int, N: int):
        """The trajectory of start b on N + 1 samples (numpy): t, q (rotation vectors, base first, the
        base unwrapped to be continuous), qd, qdd, R1 (base orientation), and the evaluation dict."""
        old = self.N
        self.set_grid(N)
        e = self.evaluate()
        t = self.t.numpy()
        self.set_grid(old)
        rb = unwrap_rotvecs(so3.log(e["R1"][b]).numpy())
        q = np.concatenate((rb, e["r"][b].numpy()), -1)
        return dict(t=t, q=q, qd=e["qd"][b].numpy(), qdd=e["qdd"][b].numpy(), R1=e["R1"][b].numpy(), e=e)


def unwrap_rotvecs(r: np.ndarray) -> np.ndarray:
    """Continuous rotation vectors (T, 3): of the equivalent vectors r (1 - 2 pi k/|r|), k in
    {-1, 0, 1}, the one nearest the previous sample."""
    r = r.copy()
    for i in range(1, len(r)):
        n = np.linalg.norm(r[i])
        if n > 1e-9:
            cands = np.stack([r[i] * (1 - 2 * math.pi * k / n) for k in (0, -1, 1)])
            r[i] = cands[np.argmin(np.linalg.norm(cands - r[i - 1], axis=-1))]
    return r


# ------------------------------------------------------------------------------------------------------
TOL = 1e-3  # optimiser tolerance on every (scaled) constraint
STAGE1_TOL = 1e-2  # stage 1 ends when a start is this close (1 % of the tightened limits): stage 3 polishes


class _Stopped(Exception):
    """Raised from the optimiser's callback to end a stage early (another start is feasible)."""


class StageResult(NamedTuple):
    """Per start (*batch,): converged, cost, violation; the stage's outer iterations and evaluations."""
    converged: torch.Tensor
    cost: torch.Tensor
    violation: torch.Tensor
    n_outer: int
    n_evals: int


def solve_stage(prob: ArmProblem, method: str, weights: dict, outer: int, iters: int, verbose=True,
                inner: str = "batched_lbfgs", label: str = "", stop=None, stop_tol: float = TOL):
    """One stage: penalty method or augmented Lagrangian (L-BFGS inner solves) over every start as one
    batch; returns a :class:`StageResult` and the best start (feasible with least cost, else least
    violation). ``stop(it, feasible) -> bool`` (shared with the processes solving the other starts, see
    :class:`Rendezvous`): called after every outer iteration with whether a start here is feasible to
    ``stop_tol``; the stage ends when it returns True (the first outer iteration at which any start
    anywhere is)."""
    calls, last = [0], {}

    def fun():
        calls[0] += 1
        return prob.fun()

    def show(it, rec):
        last.update(it=it, rec=rec)
        if verbose:
            print(f"  {label}outer {it}: t {rec['time']:.0f} s, worst " + ", ".join(
                f"{k} {np.round(v.numpy(), 3).tolist()}" for k, v in rec["violations"].items()), flush=True)
        if stop is not None and stop(it, bool((rec["violation"] <= stop_tol).any())):
            raise _Stopped

    B = prob.spline.free.shape[0]
    solver = penalty_method if method == "penalty" else augmented_lagrangian
    kw = dict(weight0=weights) if method == "penalty" else dict(rho0=weights)
    try:
        res = solver(fun, prob.params(), batch_shape=(B,), tol=TOL, max_outer=outer, inner_iters=iters,
                     progress=False, callback=show, growth=10.0, inner=inner, **kw)
        out = StageResult(res.converged, res.cost, res.violation, res.n_outer, calls[0])
    except _Stopped:
        rec = last["rec"]
        out = StageResult(rec["violation"] <= stop_tol, rec["cost"], rec["violation"], last["it"] + 1, calls[0])
    best = int(torch.argmin(torch.where(out.converged, out.cost, 1e6 + out.violation)))
    return out, best


def stage1_starts(job, stop=None):
    """Stage 1 (penalty method, 201 samples by default) for some of the random starts, as one batch; also
    the body of a worker process. ``job``: dict of start indices, their initial shapes (k, 801, 12) on
    ``linspace(0, 2, 801)``, N, outer and inner iterations, inner solver, threads, verbose. Returns one
    dict per start (state, converged, cost, violation) and the stage's counters; ``stop`` as for
    :func:`solve_stage`."""
    torch.set_num_threads(job["threads"])
    t0, c0 = time.perf_counter(), time.process_time()
    prob = ArmProblem(build_model(), N=job["N"], batch=len(job["starts"]))
    prob.set_shape(np.linspace(0.0, T_END, 801), job["shapes"])
    label = f"starts {job['starts']}: " if job.get("label") else ""
    res, _ = solve_stage(prob, "penalty", W_STAGE1, job["outer"], job["iters"], job["verbose"], job["inner"],
                         label, stop, STAGE1_TOL)
    out = [dict(start=s, state=prob.state(b), converged=bool(res.converged[b]), cost=float(res.cost[b]),
                violation=float(res.violation[b])) for b, s in enumerate(job["starts"])]
    return out, dict(outer=res.n_outer, evals=res.n_evals, wall=time.perf_counter() - t0,
                     cpu=time.process_time() - c0)


class Rendezvous:
    """The stop rule of stage 1 across worker processes, deterministic: after outer iteration ``it`` each
    worker posts whether one of its starts is feasible, waits until every worker has posted for ``it``,
    and all stop if any start is feasible (the same iteration everywhere, whatever the timing)."""

    def __init__(self, ctx, n_workers: int, max_outer: int):
        self.n, self.m = n_workers, max_outer
        self.flags = ctx.Array("b", n_workers * max_outer, lock=False)  # 0 pending, 1 infeasible, 2 feasible
        self.worker = 0

    def __call__(self, it: int, feasible: bool) -> bool:
        self.flags[self.worker * self.m + it] = 2 if feasible else 1
        while True:
            got = [self.flags[w * self.m + it] for w in range(self.n)]
            if all(got):
                return 2 in got
            time.sleep(0.002)


def _stage1_worker(job, rendezvous, worker, results):
    rendezvous.worker = worker
    out = stage1_starts(job, rendezvous)
    # numpy across processes (torch's shared-memory tensor pickling needs the sender alive)
    for r in out[0]:
        r["state"] = {k: (v.numpy() if isinstance(v, torch.Tensor) else v) for k, v in r["state"].items()}
    results.put((worker, out))


def run_stage1(jobs):
    """``stage1_starts`` for every job: in this process for one job, else one spawned process per job
    (the starts are independent problems: splitting them changes nothing but the wall time). Either
    way the stage ends at the first outer iteration at which some start is feasible."""
    if len(jobs) == 1:
        return [stage1_starts(jobs[0], lambda it, feasible: feasible)]
    import multiprocessing
    import queue
    ctx = multiprocessing.get_context("spawn")
    rv, results = Rendezvous(ctx, len(jobs), max(j["outer"] for j in jobs)), ctx.Queue()
    procs = [ctx.Process(target=_stage1_worker, args=(job, rv, w, results)) for w, job in enumerate(jobs)]
    for p in procs:
        p.start()
    out = {}
    try:
        while len(out) < len(procs):
            try:
                w, r = results.get(timeout=0.5)
                out[w] = r
            except queue.Empty:
                bad = [p.exitcode for p in procs if p.exitcode not in (None, 0)]
                if bad:
                    raise RuntimeError(f"a stage-1 worker process failed (exit code {bad[0]})") from None
    finally:
        for p in procs:
            p.join(timeout=10)
            if p.is_alive():
                p.terminate()
    return [out[w] for w in range(len(jobs))]


W_STAGE1 = dict(via=1.0, end=1.0, tau_base=1.0, tau_joints=10.0, obstacle=1e3, self=1e3)
W_POLISH = dict(via=1e2, end=1e2, tau_base=1.0, tau_joints=1e2, obstacle=1e4, self=1e4)


def constraint_report(model, t, q, qd, qdd, tau=None):
    """Worst value of every constraint against its limit, recomputed from the samples alone: tau by
    ``tc.inverse_dynamics`` (unless given), joint centres by forward kinematics of the full q,
    distances in closed form. Returns rows name -> (value, limit, op) and ok name -> bool."""
    dt = torch.float64
    q, qd, qdd = (torch.as_tensor(np.asarray(x), dtype=dt) for x in (q, qd, qdd))
    tau = tc.inverse_dynamics(model, q, qd, qdd) if tau is None else torch.as_tensor(tau, dtype=dt)
    P, ee = arm_points(model, q)
    segs = torch.tensor(hoop_segments(), dtype=dt)
    dobs = segment_distance(P[..., 1:, :], segs[:, 0], segs[:, 1])
    t = np.asarray(t)
    rows = {}
    for (tk, target) in TARGETS:
        i = int(np.argmin(np.abs(t - tk)))
        rows[f"ee error at t={tk:g} s [m]"] = (float((ee[i] - torch.tensor(target, dtype=dt)).norm()), VIA_TOL, "<=")
    rows["max |tau| base joint [Nm]"] = (float(tau[:, :3].abs().max()), TAU_BASE, "<")
    rows["max |tau| joints 2-5 [Nm]"] = (float(tau[:, 3:].abs().max()), TAU_OTHER, "<")
    rows["min joint-obstacle distance [m]"] = (float(dobs.min()), CLEARANCE, ">=")
    rows["min joint-joint distance [m]"] = (float(pair_distances(P).min()), SELF_DIST, ">=")
    rows["|qd| at t=0, 2 s [rad/s]"] = (float(qd[[0, -1]].abs().max()), 1e-9, "<=")
    rows["|qdd| at t=0, 2 s [rad/s^2]"] = (float(qdd[[0, -1]].abs().max()), 1e-9, "<=")
    ok = {k: (v < lim) if op == "<" else (v <= lim) if op == "<=" else (v >= lim) for k, (v, lim, op) in rows.items()}
    return rows, ok


def print_table(rows, ok):
    print(f"{'constraint':38s} {'worst':>12s}   {'limit':>10s}  ok")
    for k, (v, lim, op) in rows.items():
        print(f"{k:38s} {v:12.6g} {op:>2s} {lim:10.4g}  {'yes' if ok[k] else 'NO'}")


# ------------------------------------------------------------------------------------------------------
# MuJoCo validation
def _mujoco_model():
    import mujoco
    mj = mujoco.MjModel.from_xml_path(MJCF_PATH)
    mj.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT | mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    mj.opt.gravity[:] = 0
    return mj


def mujoco_inverse(q, qd, qdd):
    """Joint torques (T, 15) by MuJoCo's mj_inverse at each sample (ball joints: qpos quaternions)."""
    import mujoco
    mj = _mujoco_model()
    d = mujoco.MjData(mj)
    T = len(q)
    quats = so3.rotvec_to_quat(torch.as_tensor(q).reshape(T, 5, 3)).numpy().reshape(T, 20)
    out = np.zeros((T, 15))
    for i in range(T):
        d.qpos[:], d.qvel[:], d.qacc[:] = quats[i], qd[i], qdd[i]
        mujoco.mj_inverse(mj, d)
        out[i] = d.qfrc_inverse
    return out


def mujoco_replay(prob: ArmProblem, b: int, n_steps: int = 4000):
    """Open-loop replay in MuJoCo (RK4, no contacts, dt = 2 / n_steps) under our torques, each held
    over a step at its midpoint value (the trajectory evaluated on 2 n_steps intervals); returns the
    step times and the end-effector deviation (m) from the planned path at each."""
    import mujoco
    mj = _mujoco_model()
    mj.opt.timestep = T_END / n_steps
    mj.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
    d = mujoco.MjData(mj)
    s = prob.samples(b, 2 * n_steps)
    tau = tc.inverse_dynamics(prob.model, *(torch.as_tensor(x) for x in (s["q"], s["qd"], s["qdd"]))).numpy()
    ee_ref = s["e"]["ee"][b].numpy()[::2]
    site = mj.site("ee").id
    mujoco.mj_forward(mj, d)
    dev = np.zeros(n_steps + 1)
    dev[0] = np.linalg.norm(d.site_xpos[site] - ee_ref[0])
    for k in range(n_steps):
        d.qfrc_applied[:] = tau[2 * k + 1]
        mujoco.mj_step(mj, d)
        dev[k + 1] = np.linalg.norm(d.site_xpos[site] - ee_ref[k + 1])
    return np.arange(n_steps + 1) * mj.opt.timestep, dev


# ------------------------------------------------------------------------------------------------------
def fd_gradient_timing(prob: ArmProblem, eps=1e-6):
    """Time one gradient of the penalised objective (stage-1 weights) analytically (torch_cmtm's
    backward through the connection, Magnus scan and inverse dynamics) and by central finite
    differences over every parameter, same problem and grid; returns both times, their relative
    difference and the number of parameters."""
    params = prob.params()
    wts = W_STAGE1

    def merit():
        c, g = prob.fun()
        return (c + sum(wts[k] * torch.relu(v).square().sum(-1) for k, v in g.items())).sum()

    merit().backward()  # warm-up (spline basis cache)
    t0 = time.perf_counter()
    for _ in range(3):
        for p in params:
            p.grad = None
        merit().backward()
    t_ad = (time.perf_counter() - t0) / 3
    g_ad = torch.cat([p.grad.reshape(-1) for p in params])
    g_fd = []
    t0 = time.perf_counter()
    with torch.no_grad():
        for p in params:
            flat = p.view(-1)
            for i in range(flat.numel()):
                old = float(flat[i])
                flat[i] = old + eps
                fp = float(merit())
                flat[i] = old - eps
                fm = float(merit())
                flat[i] = old
                g_fd.append((fp - fm) / (2 * eps))
    t_fd = time.perf_counter() - t0
    g_fd = torch.tensor(g_fd, dtype=g_ad.dtype)
    rel = float((g_fd - g_ad).norm() / g_ad.norm().clamp(min=1e-300))
    return t_ad, t_fd, rel, g_ad.numel()


def save_figures(fig_dir, t, tau, P_all, ee_all):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    os.makedirs(fig_dir, exist_ok=True)
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 3.5))
    for k, nm in enumerate("xyz"):
        ax.plot(t, tau[:, k], label=f"tau_1{nm}")
        ax2.plot(t, 1e3 * tau[:, k], label=f"tau_1{nm}")
    for s in (-TAU_BASE, TAU_BASE):
        ax.axhline(s, color="k", ls="--", lw=0.8)
    ax.set_ylim(-0.12, 0.12)
    ax.set_xlabel("t [s]"); ax.set_ylabel("base joint torque [Nm]"); ax.legend(); ax.grid(alpha=0.3)
    ax.set_title(f"Base spherical joint torque vs +-{TAU_BASE} Nm (cf. Fig. 3)")
    ax2.set_xlabel("t [s]"); ax2.set_ylabel("base joint torque [mNm]"); ax2.grid(alpha=0.3)
    ax2.set_title(f"zoom: max |tau| = {np.abs(tau[:, :3]).max():.1e} Nm")
    fig.tight_layout(); fig.savefig(os.path.join(fig_dir, "base_torque.png"), dpi=120); plt.close(fig)

    segs = hoop_segments()
    fig = plt.figure(figsize=(12, 6))
    for n, tk in enumerate(np.linspace(0, T_END, 10)):
        i = int(np.argmin(np.abs(t - tk)))
        ax = fig.add_subplot(2, 5, n + 1, projection="3d")
        for s in segs:
            ax.plot(*s.T, color="0.6", lw=3)
        pts = np.vstack([P_all[i], ee_all[i][None]])
        ax.plot(*pts.T, "-o", color="C3", ms=3, lw=2)
        ax.set_xlim(-0.3, 1); ax.set_ylim(-0.3, 1); ax.set_zlim(-0.3, 1); ax.set_box_aspect((1, 1, 1))
        ax.set_title(f"t = {t[i]:.2f} s", fontsize=8); ax.set_xticks([]); ax.set_yticks([]); ax.set_zticks([])
    fig.suptitle("Snapshots among the hoops (cf. Fig. 2)")
    fig.tight_layout(); fig.savefig(os.path.join(fig_dir, "snapshots.png"), dpi=110); plt.close(fig)


# ------------------------------------------------------------------------------------------------------
def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=None, help="save t, q, qd, qdd, tau (401 samples) to this .npz")
    ap.add_argument("--fig-dir", default=None, help="save figures here")
    ap.add_argument("--starts", type=int, default=2,
                    help="random shape loops solved in stage 1 (split over --workers)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--stage1-outer", type=int, default=12, help="penalty updates in stage 1")
    ap.add_argument("--iters", type=int, default=150, help="L-BFGS iterations per outer iteration")
    ap.add_argument("--stage1-N", type=int, default=200, help="time steps in stage 1 (samples: N + 1)")
    ap.add_argument("--stage2-outer", type=int, default=0, help="augmented-Lagrangian updates in stage 2 (0: skip)")
    ap.add_argument("--final-outer", type=int, default=12, help="augmented-Lagrangian updates in stage 3")
    ap.add_argument("--final-iters", type=int, default=60, help="L-BFGS iterations per update in stage 3")
    ap.add_argument("--refine", type=int, default=2,
                    help="grid doublings of stage 3 at most, while the 4001-sample check finds a limit broken "
                         "between the samples (0: none)")
    ap.add_argument("--init-shape", default=None,
                    help="start from saved shape control points (.pt) and run only the final stage")
    ap.add_argument("--save-shape", default=None, help="save the solved shape control points (.pt)")
    ap.add_argument("--quick", action="store_true",
                    help="short run for the tests: polish the shipped shape (examples/data) briefly")
    ap.add_argument("--fd-gradient", action="store_true", help="time a central-FD gradient against the analytic one")
    ap.add_argument("--no-mujoco", action="store_true")
    ap.add_argument("--no-progress", action="store_true", help="do not print the outer iterations")
    ap.add_argument("--strict", action="store_true", help="exit 1 if a constraint is not met")
    ap.add_argument("--inner", choices=("lbfgs", "batched_lbfgs"), default="batched_lbfgs",
                    help="inner solver: one L-BFGS per start (default), or torch's L-BFGS on their sum")
    ap.add_argument("--workers", type=int, default=2,
                    help="processes sharing the stage-1 starts (default 2: both cores; 1: all in this process)")
    ap.add_argument("--threads", type=int, default=2,
                    help="torch intra-op threads (torch.set_num_threads, process-wide; default 2: both cores, "
                         "as the timings in README.md)")
    args = ap.parse_args(argv)
    if args.threads < 1:
        ap.error(f"--threads must be >= 1, got {args.threads}")
    if args.workers < 1:
        ap.error(f"--workers must be >= 1, got {args.workers}")
    torch.set_num_threads(args.threads)
    print(f"torch threads: {torch.get_num_threads()} (OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}), "
          f"stage-1 worker processes: {max(1, min(args.workers, args.starts))}", flush=True)
    torch.manual_seed(args.seed)
    verbose = not args.no_progress
    if args.quick and args.init_shape is None:
        args.init_shape = SHAPE_PATH
    final_outer, final_iters = (2, 40) if args.quick else (args.final_outer, args.final_iters)

    model = build_model()
    timings, iters = {}, {}
    t_solve, c_solve = time.perf_counter(), time.process_time()

    def run_stage(name, prob, method, weights, outer, n_iters):
        t0, c0 = time.perf_counter(), time.process_time()
        res, best = solve_stage(prob, method, weights, outer, n_iters, verbose, args.inner)
        timings[name] = (time.perf_counter() - t0, time.process_time() - c0)
        iters[name] = (res.n_outer, res.n_evals)
        print(f"{name}: {timings[name][0]:.1f} s, best start {best}, violation {float(res.violation[best]):.3g}",
              flush=True)
        return prob.state(best)

    if args.init_shape is None:
        tf = np.linspace(0.0, T_END, 801)
        rng = np.random.default_rng(args.seed)
        shapes = np.stack([initial_shape(tf, rng) for _ in range(args.starts)])
        chunks = np.array_split(np.arange(args.starts), max(1, min(args.workers, args.starts)))
        jobs = [dict(starts=c.tolist(), shapes=shapes[c], N=args.stage1_N, outer=args.stage1_outer,
                     iters=args.iters, inner=args.inner, verbose=verbose, label=len(chunks) > 1,
                     threads=args.threads if len(chunks) == 1 else 1) for c in chunks]
        where = f"{len(jobs)} worker processes" if len(jobs) > 1 else "this process"
        print(f"stage 1: penalty + L-BFGS, {args.starts} random starts, {args.stage1_N + 1} samples, in {where}",
              flush=True)
        t0, c0 = time.perf_counter(), time.process_time()
        results = run_stage1(jobs)
        starts = sorted((r for rs, _ in results for r in rs), key=lambda r: r["start"])
        best = min(starts, key=lambda r: (r["violation"], r["cost"]))  # the nearest to feasible
        st = {k: (torch.as_tensor(v) if isinstance(v, np.ndarray) else v) for k, v in best["state"].items()}
        counters = [c for _, c in results]
        stage1_parent_cpu = time.process_time() - c0  # the workers' CPU time is added to it below
        timings["stage 1"] = (time.perf_counter() - t0,
                              stage1_parent_cpu + (sum(c["cpu"] for c in counters) if len(jobs) > 1 else 0.0))
        iters["stage 1"] = (max(c["outer"] for c in counters), sum(c["evals"] for c in counters))
        print(f"stage 1: {timings['stage 1'][0]:.1f} s, violation per start "
              f"{[round(r['violation'], 4) for r in starts]}, best start {best['start']}", flush=True)
        if args.stage2_outer > 0:
            prob = ArmProblem(model, N=200, batch=2)
            prob.load_state(st, perturb=1e-3, seed=args.seed)
            print("stage 2: augmented Lagrangian from the best start (+ a perturbed copy), 201 samples", flush=True)
            st = run_stage("stage 2", prob, "al", W_POLISH, args.stage2_outer, args.iters)
    else:
        st = torch.load(args.init_shape)
        print(f"initial shape from {args.init_shape}")
    prob = ArmProblem(model, n_ctrl=int(st["n_ctrl"]), N=400, batch=1)
    prob.load_state(st)
    print("stage 3: augmented Lagrangian, 401 samples", flush=True)
    run_stage("stage 3", prob, "al", W_POLISH, final_outer, final_iters)
    for _ in range(args.refine):  # mesh refinement: a limit broken between the samples is enforced on more
        dense = prob.samples(0, 4000)
        _, ok_d = constraint_report(model, dense["t"], dense["q"], dense["qd"], dense["qdd"])
        broken = [k for k, v in ok_d.items() if not v]
        if not broken:
            break
        prob.set_grid(2 * prob.N)
        print(f"4001-sample check: {'; '.join(broken)} broken between the samples: stage 3 again on "
              f"{prob.N + 1} samples", flush=True)
        run_stage(f"stage 3, {prob.N + 1} samples", prob, "al", W_POLISH, max(2, final_outer // 3), final_iters)
    solve_time = time.perf_counter() - t_solve
    solve_cpu = time.process_time() - c_solve + (timings["stage 1"][1] - stage1_parent_cpu
                                                 if "stage 1" in timings else 0.0)
    for k, v in timings.items():
        print(f"{k}: {v[0]:.1f} s wall, {v[1]:.1f} s CPU, {iters[k][0]} outer iterations, {iters[k][1]} objective "
              "evaluations")
    print(f"solve time {solve_time:.1f} s wall, {solve_cpu:.1f} s CPU ({torch.get_num_threads()} threads)")
    if args.save_shape:
        torch.save(prob.state(0), args.save_shape)
        print(f"saved shape control points to {args.save_shape}")

    # results on 401 samples, the base integrated on 4000 Magnus steps, and a dense 4001-sample check
    fine = prob.samples(0, 4000)
    idx = np.arange(0, 4001, 10)
    t, q, qd, qdd = (fine[k][idx] for k in ("t", "q", "qd", "qdd"))
    tau = tc.inverse_dynamics(model, *(torch.as_tensor(x) for x in (q, qd, qdd))).numpy()
    rows, ok = constraint_report(model, t, q, qd, qdd, tau)
    print("\nevery constraint on 401 samples (recomputed from the saved samples):")
    print_table(rows, ok)
    rows_d, ok_d = constraint_report(model, fine["t"], fine["q"], fine["qd"], fine["qdd"])
    print("\ndense check on 4001 samples:")
    print_table(rows_d, ok_d)
    feasible = all(ok.values()) and all(ok_d.values())
    print(f"\nlargest base torque {np.abs(tau[:, :3]).max():.3e} Nm (limit {TAU_BASE}); "
          f"all constraints met: {'YES' if feasible else 'NO'}")
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        np.savez(args.out, t=t, q=q, qd=qd, qdd=qdd, tau=tau, solve_time=solve_time, feasible=feasible)
        print(f"saved {args.out}")
    if args.fig_dir:
        P_all, ee_all = (x.numpy() for x in arm_points(model, torch.as_tensor(q)))
        save_figures(args.fig_dir, t, tau, P_all, ee_all)
        print(f"figures in {args.fig_dir}")
    if not args.no_mujoco:
        tau_mj = mujoco_inverse(q, qd, qdd)
        print(f"MuJoCo mj_inverse vs torch_cmtm torques (401 samples): max |diff| {np.abs(tau_mj - tau).max():.2e} Nm, "
              f"MuJoCo max |tau_base| {np.abs(tau_mj[:, :3]).max():.2e} Nm")
        tm, dev = mujoco_replay(prob, 0)
        print("MuJoCo open-loop replay (RK4, dt 5e-4, midpoint torques): ee deviation " +
              ", ".join(f"t={tk:g} s {dev[int(round(tk / tm[1]))]:.2e} m" for tk in (0.1, 0.25, 0.5, 1.0, 2.0)))
    if args.fd_gradient:  # at a stage-1 start (constraints violated, so every penalty term is active)
        fd_prob = ArmProblem(model, N=200, batch=1)
        tf = np.linspace(0.0, T_END, 801)
        fd_prob.set_shape(tf, initial_shape(tf, np.random.default_rng(args.seed))[None])
        t_ad, t_fd, rel, n = fd_gradient_timing(fd_prob)
        print(f"gradient of the stage-1 merit at a random start, {n} parameters, 201 samples: analytic {t_ad * 1e3:.1f} ms, central FD {t_fd:.2f} s "
              f"({t_fd / t_ad:.0f}x), relative difference {rel:.2e}")
    return 1 if (args.strict and not feasible) else 0


if __name__ == "__main__":
    sys.exit(main())
