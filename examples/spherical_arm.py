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
0.46 Nm here. The base orientation R_1 is integrated from psi_1 by the 4th-order (two-point Gauss)
Magnus scheme, its rate psi_1_dot by central differences of the connection; joint torques by
torch_cmtm's inverse dynamics (Eqs. 18, 31, 36), link positions by its CMTM forward kinematics
(Eq. 10), gradients by its analytic backward.

Three stages (torch_cmtm.optim): (1) penalty method with L-BFGS, several random shape loops as one
batch, 201 samples; (2) augmented Lagrangian from the best start; (3) augmented Lagrangian on 401
samples. Inside the optimiser the limits are tightened by small margins so the true ones hold on
every sample and between samples (a 4001-sample check is printed).

    python examples/spherical_arm.py --out traj.npz --fig-dir figs
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numpy as np
import torch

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
# via point to 0.5 mm and the end point to 0.05 mm
MARGINS = dict(tau=0.03, clear=0.005, self=0.01, via=0.5e-3, end=0.5e-4)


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
    ``psi_dot = Jr r_ddot + Jr_dot r_dot`` (section 2.1's rotation-vector parameterisation)."""
    J, Jd = so3.right_jacobian(r), so3.right_jacobian_dot(r, rd)
    return (J @ rd[..., None])[..., 0], (J @ rdd[..., None] + Jd @ rd[..., None])[..., 0]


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
    and ``G`` (..., 3, 3) the locked inertia (momentum of a unit rigid rotation of the whole arm about
    each world axis). Returns the base-frame link positions and end effector, the shape's local
    rates ``w, dw`` (..., 12) and ``psi_1`` (..., 3)."""

    def __init__(self, model: tc.Model):
        self.model = model
        self.links = [model.link(f"link{k}") for k in range(1, 6)]
        self.ee = model.link("ee")
        self.M = model.M[[model.link_body[i] for i in self.links]]

    def __call__(self, r, rd, rdd):
        sh = r.shape[:-1]
        w, dw = rot_rates(r.reshape(*sh, 4, 3), rd.reshape(*sh, 4, 3), rdd.reshape(*sh, 4, 3))
        w, dw = w.reshape(*sh, 12), dw.reshape(*sh, 12)
        z = r.new_zeros(*sh, 3)
        q = torch.cat((z, r), -1)
        fk = tc.forward_kinematics(self.model, q, torch.cat((z, w), -1))
        L = self.links
        R, p = fk.R[..., L, :, :], fk.p[..., L, :]
        Ls = angular_momentum(self.M, R, p, fk.v[..., L, :], fk.w[..., L, :])
        # a rigid rotation with world angular velocity e_i: body twist (R^T (e_i x p), R^T e_i)
        E = torch.eye(3, dtype=r.dtype, device=r.device)
        Rt = R.transpose(-1, -2)[..., None, :, :, :]                       # (..., 1, 5, 3, 3)
        Eb = E[:, None, :].expand(*sh, 3, 5, 3)
        pb = p[..., None, :, :].expand(*sh, 3, 5, 3)
        wu = (Rt @ Eb[..., None])[..., 0]
        vu = (Rt @ torch.linalg.cross(Eb, pb, dim=-1)[..., None])[..., 0]
        G = angular_momentum(self.M, R[..., None, :, :, :], pb, vu, wu).transpose(-1, -2)
        psi1 = -torch.linalg.solve(G, Ls[..., None])[..., 0]
        return dict(q=q, w=w, dw=dw, psi1=psi1, P=p, ee=fk.p[..., self.ee, :])


def prefix_products(E: torch.Tensor) -> torch.Tensor:
    """Inclusive prefix products ``E_0, E_0 E_1, ...`` of rotations (..., N, 3, 3) along dim -3 by a
    log-depth (Hillis-Steele) scan: no Python loop over the samples."""
    n, k = E.shape[-3], 1
    while k < n:
        E = torch.cat((E[..., :k, :, :], E[..., :-k, :, :] @ E[..., k:, :, :]), -3)
        k *= 2
    return E


def magnus4(w1: torch.Tensor, w2: torch.Tensor, dt: float) -> torch.Tensor:
    """4th-order Magnus step of ``R_dot = R [psi x]`` from the angular velocities at the two Gauss
    points of the step: ``Omega = dt/2 (w1 + w2) + sqrt(3)/12 dt^2 (w1 x w2)``, ``R+ = R exp(Omega)``."""
    om = 0.5 * dt * (w1 + w2) + (math.sqrt(3.0) / 12.0) * dt * dt * torch.linalg.cross(w1, w2, dim=-1)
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

    ``set_grid(N)``: N steps (N + 1 samples, N even so t = 1 s is a sample). Each evaluation samples
    the spline at the grid, at the two Gauss points of every step (Magnus) and at t +- h_fd of the
    interior samples (psi_1_dot by central differences; psi_1_dot = 0 at the ends, where the shape
    is at rest with zero acceleration). The difference's O(h_fd^2) truncation error is the whole
    residual base torque (3.7e-4 Nm at h_fd = 1e-5, 3.7e-6 Nm at 1e-6; roundoff takes over near 1e-7)."""

    def __init__(self, model=None, n_ctrl=64, N=200, batch=1, dtype=torch.float64, h_fd=1e-6):
        self.model = build_model(dtype) if model is None else model
        self.dtype = dtype
        self.con = Connection(self.model)
        self.spline = BSpline(12, n_ctrl, degree=5, t_span=(0.0, T_END), batch_shape=(batch,),
                              start=torch.zeros(12, dtype=dtype), end=None, start_zero_derivs=2,
                              end_zero_derivs=2, dtype=dtype)
        self.segs = torch.tensor(hoop_segments(), dtype=dtype)
        self.h_fd = h_fd
        self.set_grid(N)

    def set_grid(self, N: int):
        if N % 2:
            raise ValueError(f"ArmProblem.set_grid: N must be even so that t = 1 s is a sample, got {N}")
        self.N, self.dt = N, T_END / N
        tg = torch.linspace(0.0, T_END, N + 1, dtype=self.dtype)
        c = math.sqrt(3.0) / 6.0
        tgauss = torch.stack((tg[:-1] + self.dt * (0.5 - c), tg[:-1] + self.dt * (0.5 + c)), -1).reshape(-1)
        ti = tg[1:-1]
        self.t = tg
        self.t_all = torch.cat((tg, tgauss, ti - self.h_fd, ti + self.h_fd))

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
        A = torch.cat((Bm[:, ns:ne], Bm[:, ne:].sum(-1, keepdim=True)), -1)
        sol = torch.linalg.lstsq(A.expand(y.shape[0], *A.shape), y).solution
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
        N, n1 = self.N, self.N + 1
        r, rd, rdd = self.spline(self.t_all, 2)
        c = self.con(r, rd, rdd)
        psi = c["psi1"]
        pg = psi[:, :n1]
        pga = psi[:, n1:n1 + 2 * N].reshape(-1, N, 2, 3)
        pm, pp = psi[:, n1 + 2 * N:n1 + 3 * N - 1], psi[:, n1 + 3 * N - 1:]
        Rs = prefix_products(magnus4(pga[..., 0, :], pga[..., 1, :], self.dt))
        I = torch.eye(3, dtype=self.dtype).expand(Rs.shape[0], 1, 3, 3)
        R1 = torch.cat((I, Rs), -3)
        z = psi.new_zeros(psi.shape[0], 1, 3)
        dpsi = torch.cat((z, (pp - pm) / (2 * self.h_fd), z), -2)
        qd = torch.cat((pg, c["w"][:, :n1]), -1)
        qdd = torch.cat((dpsi, c["dw"][:, :n1]), -1)
        q0 = c["q"][:, :n1]  # no gravity: the torques do not depend on the base orientation
        tau = tc.inverse_dynamics(self.model, q0, qd, qdd)
        P = (R1[..., None, :, :] @ c["P"][:, :n1, :, :, None])[..., 0]
        ee = (R1 @ c["ee"][:, :n1, :, None])[..., 0]
        dobs = segment_distance(P[..., 1:, :], self.segs[:, 0], self.segs[:, 1])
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
def solve_stage(prob: ArmProblem, method: str, weights: dict, outer: int, iters: int, verbose=True):
    """One stage: penalty method or augmented Lagrangian (L-BFGS inner solves) over every start as one
    batch; returns the result and the best start (feasible with least cost, else least violation)."""
    def show(it, rec):
        if verbose:
            print(f"  outer {it}: t {rec['time']:.0f} s, worst " + ", ".join(
                f"{k} {np.round(v.numpy(), 3).tolist()}" for k, v in rec["violations"].items()), flush=True)
    B = prob.spline.free.shape[0]
    solver = penalty_method if method == "penalty" else augmented_lagrangian
    kw = dict(weight0=weights) if method == "penalty" else dict(rho0=weights)
    res = solver(prob.fun, prob.params(), batch_shape=(B,), tol=1e-3, max_outer=outer, inner_iters=iters,
                 progress=False, callback=show, growth=10.0, **kw)
    best = int(torch.argmin(torch.where(res.converged, res.cost, 1e6 + res.violation)))
    return res, best


W_STAGE1 = dict(via=1.0, end=1e-2, tau_base=1.0, tau_joints=10.0, obstacle=1e3, self=1e3)
W_POLISH = dict(via=1e2, end=1.0, tau_base=1.0, tau_joints=1e2, obstacle=1e4, self=1e4)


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
    ap.add_argument("--starts", type=int, default=4, help="random shape loops solved as one batch in stage 1")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--stage1-outer", type=int, default=12, help="penalty updates in stage 1")
    ap.add_argument("--iters", type=int, default=150, help="L-BFGS iterations per outer iteration")
    ap.add_argument("--init-shape", default=None,
                    help="start from saved shape control points (.pt) and run only the final stage")
    ap.add_argument("--save-shape", default=None, help="save the solved shape control points (.pt)")
    ap.add_argument("--quick", action="store_true",
                    help="short run for the tests: polish the shipped shape (examples/data) briefly")
    ap.add_argument("--fd-gradient", action="store_true", help="time a central-FD gradient against the analytic one")
    ap.add_argument("--no-mujoco", action="store_true")
    ap.add_argument("--no-progress", action="store_true", help="do not print the outer iterations")
    ap.add_argument("--strict", action="store_true", help="exit 1 if a constraint is not met")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch intra-op threads for the run (torch.set_num_threads, process-wide; default 1, "
                         "as the timings in README.md)")
    args = ap.parse_args(argv)
    if args.threads < 1:
        ap.error(f"--threads must be >= 1, got {args.threads}")
    if torch.get_num_threads() != args.threads:
        print(f"torch.set_num_threads({args.threads}): the process-wide torch thread count, was "
              f"{torch.get_num_threads()} (--threads to change)")
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    verbose = not args.no_progress
    if args.quick and args.init_shape is None:
        args.init_shape = SHAPE_PATH
    final_outer, final_iters = (2, 40) if args.quick else (10, args.iters)

    model = build_model()
    timings, iters = {}, {}
    t_solve = time.perf_counter()
    if args.init_shape is None:
        prob = ArmProblem(model, N=200, batch=args.starts)
        tf = np.linspace(0.0, T_END, 801)
        rng = np.random.default_rng(args.seed)
        prob.set_shape(tf, np.stack([initial_shape(tf, rng) for _ in range(args.starts)]))
        print(f"stage 1: penalty + L-BFGS, {args.starts} random starts, 201 samples", flush=True)
        t0 = time.perf_counter()
        res, best = solve_stage(prob, "penalty", W_STAGE1, args.stage1_outer, args.iters, verbose)
        timings["stage 1"], iters["stage 1"] = time.perf_counter() - t0, (res.n_outer, res.n_evals)
        st = prob.state(best)
        print(f"stage 1: {timings['stage 1']:.1f} s, best start {best}, violation {float(res.violation[best]):.3g}")
        prob = ArmProblem(model, N=200, batch=2)
        prob.load_state(st, perturb=1e-3, seed=args.seed)
        print("stage 2: augmented Lagrangian from the best start (+ a perturbed copy), 201 samples", flush=True)
        t0 = time.perf_counter()
        res, best = solve_stage(prob, "al", W_POLISH, 10, args.iters, verbose)
        timings["stage 2"], iters["stage 2"] = time.perf_counter() - t0, (res.n_outer, res.n_evals)
        st = prob.state(best)
        print(f"stage 2: {timings['stage 2']:.1f} s, best start {best}, violation {float(res.violation[best]):.3g}")
    else:
        st = torch.load(args.init_shape)
        print(f"initial shape from {args.init_shape}")
    prob = ArmProblem(model, n_ctrl=int(st["n_ctrl"]), N=400, batch=1)
    prob.load_state(st)
    print("stage 3: augmented Lagrangian, 401 samples", flush=True)
    t0 = time.perf_counter()
    res, best = solve_stage(prob, "al", W_POLISH, final_outer, final_iters, verbose)
    timings["stage 3"], iters["stage 3"] = time.perf_counter() - t0, (res.n_outer, res.n_evals)
    solve_time = time.perf_counter() - t_solve
    for k, v in timings.items():
        print(f"{k}: {v:.1f} s, {iters[k][0]} outer iterations, {iters[k][1]} objective evaluations")
    print(f"solve time {solve_time:.1f} s")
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
