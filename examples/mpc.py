#!/usr/bin/env python
"""Receding-horizon (model-predictive) control of the Franka Panda in MuJoCo (the seed's section 4).

The plant is MuJoCo: example-robot-data's ``panda_collision.urdf`` read by MuJoCo's own URDF reader (fingers
locked, visual meshes removed, the collision primitives kept as MuJoCo geoms, the inertials untouched),
torque actuators limited to the URDF efforts, 1 kHz physics. Its rigid-body dynamics equal torch_cmtm's
model of the same URDF to ~1e-13 (checked in the tests). The hand tracks a target that circles in front
of the robot and jumps twice (the second circle lies behind a sphere obstacle); external forces push the
hand (MuJoCo ``xfrc_applied``) three times during the run.

Controller (:class:`MPCPlanner`): every ``1 / --replan-hz`` s (50 Hz, simulated time) a degree-5
B-spline of the seven joints over a 0.5 s horizon is re-optimised from the measured state. Its first three
control points are solved from the measured ``q``, ``qd`` and the previous plan's ``qdd`` at that instant,
so position, velocity and acceleration are continuous at the start; the others are warm-started from the
previous plan (least-squares shift) and improved by two damped Gauss-Newton steps (:class:`GaussNewton`, a
real-time iteration). The problem is built from :mod:`torch_cmtm.costs` terms on 11 samples in one
:class:`~torch_cmtm.costs.Context`: tracking of the target as predicted at that instant (its current
circle: the controller does not know when it will jump), ``Smoothness``, a posture term, and, as
penalties, ``TorqueLimit`` (inverse dynamics, Eq. 36; 75 % of the URDF effort, the rest left to the
feedback), ``JointVelocityLimit`` (90 %), ``JointPositionLimit`` and ``ObstacleDistance`` (spheres filling
the arm's collision capsules, 3 cm margin). The Gauss-Newton Jacobians come from the library's analytic
Jacobians: :func:`torch_cmtm.link_jacobian` for the hand and the collision spheres,
:func:`torch_cmtm.inverse_dynamics_jacobians` for the torques (Eq. 38). At 1 kHz the actuators get the
plan's inverse-dynamics feed-forward (one batched ``inverse_dynamics`` call per re-plan) plus a joint PD,
clipped to the limits. ``--solver lbfgs`` replaces the Gauss-Newton steps by L-BFGS iterations on the
analytic gradient (the library's backward), for comparison.

Baseline (unless ``--no-baseline``): the same costs solved once at t = 0 over the whole run by
:func:`torch_cmtm.optim.penalty_method`, the whole target motion (jumps included) known in advance, then
tracked by the same feed-forward + PD without re-planning. Both runs see the same pushes.

    python examples/mpc.py --out mpc.npz --fig-dir figs

Solve times are measured per re-plan on one thread, as wall-clock and as thread CPU time (on a shared
machine the wall-clock time includes waiting for a core); the simulation charges them no simulated time
(the plan computed from the state at t is applied from t). Real time means the median solve fits the
20 ms re-planning period.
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
from torch_cmtm import costs
from torch_cmtm.optim import penalty_method
from torch_cmtm.trajectory import BSpline

import panda_scene as ps

EE_LINK = "panda_hand_tcp"
DT = 1e-3                                  # physics and control period [s]
HORIZON, N_CTRL, DEGREE, N_SAMPLES = 0.5, 9, 5, 11
KP = np.array([200.0, 200.0, 200.0, 200.0, 40.0, 40.0, 15.0])   # joint PD [Nm/rad], [Nm s/rad]
KD = np.array([20.0, 20.0, 20.0, 20.0, 4.0, 4.0, 1.5])
TAU_MARGIN = 0.25                          # the plan keeps 25 % of each effort limit for the PD
VEL_MARGIN = 0.10
POS_MARGIN = 0.05                          # rad inside the joint range
CLEARANCE = 0.03                           # m between collision spheres and the obstacle, in the plan
OBSTACLE_CENTER, OBSTACLE_RADIUS = (0.42, 0.22, 0.34), 0.07
# reference: a circle of radius 0.12 m in the plane x = const, one turn per 2 s, whose centre jumps
CIRCLE_RADIUS, CIRCLE_PERIOD = 0.12, 2.0
CENTERS = ((0.0, (0.50, -0.05, 0.45)), (1.5, (0.42, 0.36, 0.36)), (3.0, (0.52, -0.10, 0.32)))
# pushes: (start [s], duration [s], force in the world [N]) on the hand body (panda_link7 + hand)
PUSHES = ((0.8, 0.1, (0.0, 40.0, 0.0)), (2.3, 0.1, (0.0, -40.0, -30.0)), (3.8, 0.1, (-30.0, 30.0, 0.0)))
# weights: tracking [1/m^2], accelerations, posture; penalties on residuals scaled so that 1 = 1 % of a
# limit / 1 cm / 0.01 rad
W_TRACK, W_ACC, W_POSTURE, W_PENALTY = 1e3, 1e-6, 1e-4, 10.0
SCALES = dict(tau=0.01, vel=0.01, pos=0.01, clear=0.01)


def reference(t: np.ndarray, now: float = None):
    """Target position ``(..., 3)`` at times ``t``: the circle about the centre in force at t, or, with
    ``now``, about the centre in force at ``now`` (the target's motion as predicted at ``now``: the
    controller does not know when the target will jump)."""
    t = np.asarray(t, dtype=np.float64)
    c = np.zeros(t.shape + (3,))
    for t0, ci in CENTERS:
        c[(t if now is None else np.full_like(t, now)) >= t0] = ci
    ph = 2 * math.pi * t / CIRCLE_PERIOD
    off = np.stack((np.zeros_like(ph), np.cos(ph), np.sin(ph)), -1) * CIRCLE_RADIUS
    return c + off


# ------------------------------------------------------------------------------------------------------
# the plant
def mujoco_model():
    """The Panda in MuJoCo (``mujoco.MjModel``) and the ids needed: joints in torch_cmtm's q order, the
    hand body (pushes), the obstacle geom and the arm's collision geoms."""
    import mujoco
    spec = mujoco.MjSpec.from_string(ps.urdf_text(ps.PANDA_COLLISION_URDF, strip=("visual",)))
    for g in spec.geoms:  # arm geoms touch the obstacle only, never each other
        g.contype, g.conaffinity = 1, 0
    spec.worldbody.add_geom(name="obstacle", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[OBSTACLE_RADIUS, 0, 0],
                            pos=list(OBSTACLE_CENTER), contype=0, conaffinity=1, rgba=[0.8, 0.2, 0.2, 1])
    model = ps.load_panda()
    for name, e in zip(model.joint_names, model.effort_limit.tolist()):
        spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT,
                          ctrlrange=[-e, e], ctrllimited=True)
    spec.option.timestep = DT
    mj = spec.compile()
    ids = dict(qpos=[mj.joint(n).qposadr[0] for n in model.joint_names],
               dof=[mj.joint(n).dofadr[0] for n in model.joint_names],
               hand=mj.body("panda_link7").id, obstacle=mj.geom("obstacle").id,
               arm_geoms=[g for g in range(mj.ngeom) if mj.geom_bodyid[g] != 0])
    return mj, ids


# ------------------------------------------------------------------------------------------------------
# costs
class PointTracking(costs.Cost):
    """``weight * mean_k |p(t_k) - target_k|^2`` for a point fixed in ``link``; ``target (*batch, T, 3)``.
    ``residual``: ``sqrt(weight / T) (p - target)`` flattened, so that ``penalty`` is the cost."""

    name = who = "PointTracking"

    def __init__(self, model: tc.Model, link: str, target: torch.Tensor, weight: float = 1.0):
        self.link, self.target, self.weight = link, target, float(weight)

    def residual(self, ctx: costs.Context) -> torch.Tensor:
        e = ctx.point(self.link) - self.target.to(ctx.q)
        return (e * math.sqrt(self.weight / ctx.T)).reshape(e.shape[:-2] + (-1,))


class Posture(costs.Cost):
    """``weight * mean (q - q_ref)^2`` (redundancy resolution)."""

    name = who = "Posture"

    def __init__(self, q_ref: torch.Tensor, weight: float):
        self.q_ref, self.weight = q_ref, float(weight)

    def residual(self, ctx: costs.Context) -> torch.Tensor:
        e = ctx.q - self.q_ref.to(ctx.q)
        return (e * math.sqrt(self.weight / (e.shape[-2] * e.shape[-1]))).reshape(e.shape[:-2] + (-1,))


class PlanProblem:
    """Costs and constraints of one plan over samples ``t`` (T,): tracking of ``reference``, smoothness,
    posture, and the penalised limits and clearance."""

    def __init__(self, model: tc.Model, q_home: torch.Tensor):
        self.model = model
        self.smooth = costs.Smoothness(2, W_ACC)
        self.posture = Posture(q_home, W_POSTURE)
        self.torque = costs.TorqueLimit(model, model.effort_limit * (1 - TAU_MARGIN))
        self.velocity = costs.JointVelocityLimit(model, model.velocity_limit * (1 - VEL_MARGIN))
        self.position = costs.JointPositionLimit(model, model.lower + POS_MARGIN, model.upper - POS_MARGIN)
        self.clearance = costs.ObstacleDistance(model, ps.link_spheres(), [costs.Sphere(OBSTACLE_CENTER,
                                                                                        OBSTACLE_RADIUS)],
                                                margin=CLEARANCE)

    def evaluate(self, q, qd, qdd, target):
        """``(cost, constraints)``: cost (*batch,), constraints name -> g (*batch, m) (feasible iff <= 0),
        scaled so that 1 = 1 % of a limit, 1 cm or 0.01 rad; all terms share one Context."""
        ctx = costs.Context(self.model, q, qd, qdd)
        track = PointTracking(self.model, EE_LINK, target, W_TRACK)
        cost = track.penalty(ctx) + self.smooth.penalty(ctx) + self.posture.penalty(ctx)
        T = ctx.T
        B = ctx.q.shape[:-2]

        def per_limit(term, s):
            g = term.residual(ctx).reshape(*B, T, -1)
            return (g / (term.limit.to(g) * s)).reshape(*B, -1)
        cons = {"tau": per_limit(self.torque, SCALES["tau"]), "vel": per_limit(self.velocity, SCALES["vel"]),
                "pos": self.position.residual(ctx) / SCALES["pos"],
                "clear": self.clearance.residual(ctx) / SCALES["clear"]}
        return cost, cons, ctx


# ------------------------------------------------------------------------------------------------------
# Gauss-Newton on the stacked residuals, with Jacobians from torch_cmtm's analytic Jacobians
def _point_jacobians(model: tc.Model, q: torch.Tensor, links, points: torch.Tensor, origins: torch.Tensor):
    """World Jacobians (S, 3, nv) of points ``points (S, 3)`` (world positions) fixed on ``links`` (S link
    indices, their origins ``origins (S, 3)``) at configurations ``q (S, nq)``: ``J_lin - [p - o]x J_ang``
    from the link-origin geometric Jacobian of :func:`torch_cmtm.link_jacobian` (Eq. 28), one call per
    distinct link."""
    from torch_cmtm.so3 import skew
    out = q.new_zeros(q.shape[0], 3, model.nv)
    links = torch.as_tensor(links)
    for li in torch.unique(links).tolist():
        sel = (links == li).nonzero()[:, 0]
        J = tc.link_jacobian(model, q[sel], model.link_names[li], frame="world")
        out[sel] = J[:, :3] - skew(points[sel] - origins[sel]) @ J[:, 3:]
    return out


class GaussNewton:
    """Damped Gauss-Newton steps on ``PlanProblem``'s merit ``|r|^2 + W sum relu(g)^2`` for a spline whose
    free control points are the unknowns (a penalty SQP in the spirit of real-time iteration MPC).

    The cost residuals ``r`` (tracking, smoothness, posture) and the constraints ``g`` come from the cost
    terms (one Context, values only); their Jacobians per sample from :func:`torch_cmtm.link_jacobian`
    (hand and collision spheres, Eq. 28) and :func:`torch_cmtm.inverse_dynamics_jacobians` (torques,
    Eq. 38), mapped to the control points by the B-spline basis. Each step minimises the merit with ``r``
    and ``g`` linearised (the constraints within ``NEAR`` of their bound: an active-set iteration on the
    linear model, so a step does not jump over a bound it cannot see) plus Levenberg-Marquardt damping,
    and is kept only if the true merit decreases. ``B``: basis matrices (T, n_ctrl) of orders 0..2; the
    first ``n_fixed`` control points are fixed."""

    # constraints linearised in a step: every torque, velocity and position row, and the clearance rows of
    # spheres within NEAR_CLEAR of their margin (residual units: cm)
    NEAR_CLEAR = 10.0

    def __init__(self, problem: "PlanProblem", B, n_fixed: int = 3, damping: float = 1e-2):
        self.p, self.B, self.n_fixed, self.damping = problem, B, n_fixed, damping
        self.lam = damping
        m = problem.model
        T = B[0].shape[0]
        F = [Bk[:, n_fixed:] for Bk in B]  # (T, n_f)
        self.F = F
        eye = torch.eye(m.nv, dtype=B[0].dtype)
        # constant rows: smoothness (qdd) and posture (q), both sqrt(w / (T nv)) x
        cs = math.sqrt(problem.smooth.weight / (T * m.nv))
        cp = math.sqrt(problem.posture.weight / (T * m.nv))
        self.J_smooth = cs * torch.einsum("ki,jl->kjil", F[2], eye).reshape(T * m.nv, -1)
        self.J_post = cp * torch.einsum("ki,jl->kjil", F[0], eye).reshape(T * m.nv, -1)

    def _rows(self, a_q, a_qd, a_qdd, k):
        """Jacobian rows (R, n_f * nv) w.r.t. the free control points of residual rows whose derivatives
        w.r.t. the state at sample ``k (R,)`` are ``a_q, a_qd, a_qdd (R, nv)`` (None: zero)."""
        out = 0.0
        for a, Fk in ((a_q, self.F[0]), (a_qd, self.F[1]), (a_qdd, self.F[2])):
            if a is not None:
                out = out + torch.einsum("ri,rj->rij", Fk[k], a)
        return out.reshape(len(k), -1)

    def evaluate(self, C: torch.Tensor, target: torch.Tensor, with_jacobian: bool):
        """Merit (float) at control points ``C``; with ``with_jacobian`` also ``(r, J, g, G)``: the cost
        residuals and Jacobian, and the constraints within ``NEAR`` of their bound and their Jacobian."""
        m = self.p.model
        q, qd, qdd = (Bk @ C for Bk in self.B)
        T, nv = q.shape[0], m.nv
        cost, cons, ctx = self.p.evaluate(q, qd, qdd, target)
        wt = math.sqrt(W_TRACK / T)
        r = torch.cat([wt * (ctx.point(EE_LINK) - target).reshape(-1), self.p.smooth.residual(ctx),
                       self.p.posture.residual(ctx)])
        merit = float(r.detach() @ r.detach()) + W_PENALTY * sum(float(torch.relu(g.detach()).square().sum())
                                                                for g in cons.values())
        if not with_jacobian:
            return merit, None
        Jee = tc.link_jacobian(m, q, EE_LINK, frame="world")[:, :3]  # (T, 3, nv)
        J = torch.cat([wt * torch.einsum("ki,kaj->kaij", self.F[0], Jee).reshape(3 * T, -1), self.J_smooth,
                       self.J_post])
        gs, Gs = [], []
        # symmetric limits |x_j| <= l_j as the two one-sided rows (+-x_j - l_j) / (l_j s), linear in x
        # (the slope of |x| vanishes at x = 0, where a step could not see the bound)
        ti, lim_t = self.p.torque.index, self.p.torque.limit
        x = ctx.tau[:, ti] / (lim_t * SCALES["tau"])  # (T, k)
        lt = 1.0 / SCALES["tau"]
        dq, dqd, dqdd = tc.inverse_dynamics_jacobians(m, q, qd, qdd)
        k = torch.arange(T).repeat_interleave(len(ti))
        sc = (1.0 / (lim_t * SCALES["tau"])).repeat(T)[:, None]
        Gt = self._rows(dq[:, ti].reshape(-1, nv) * sc, dqd[:, ti].reshape(-1, nv) * sc,
                        dqdd[:, ti].reshape(-1, nv) * sc, k)
        gs += [x.reshape(-1) - lt, -x.reshape(-1) - lt]
        Gs += [Gt, -Gt]
        vi, lim_v = self.p.velocity.index, self.p.velocity.limit
        x = qd[:, vi] / (lim_v * SCALES["vel"])
        lv = 1.0 / SCALES["vel"]
        k = torch.arange(T).repeat_interleave(len(vi))
        a = torch.zeros(T * len(vi), nv, dtype=q.dtype)
        a[torch.arange(T * len(vi)), vi.repeat(T)] = (1.0 / (lim_v * SCALES["vel"])).repeat(T)
        Gv = self._rows(None, a, None, k)
        gs += [x.reshape(-1) - lv, -x.reshape(-1) - lv]
        Gs += [Gv, -Gv]
        i = torch.arange(cons["pos"].shape[-1])  # g = [q - upper, lower - q] / s per sample
        if len(i):
            bb = self.p.position.bounds
            up, lo = bb.up_index, bb.lo_index
            k, r_in = i // (len(up) + len(lo)), i % (len(up) + len(lo))
            a = torch.zeros(len(i), nv, dtype=q.dtype)
            isup = r_in < len(up)
            ar = torch.arange(len(i))
            a[ar[isup], up[r_in[isup]]] = 1.0 / SCALES["pos"]
            a[ar[~isup], lo[r_in[~isup] - len(up)]] = -1.0 / SCALES["pos"]
            gs.append(cons["pos"][i]); Gs.append(self._rows(a, None, None, k))
        i = (cons["clear"] > -self.NEAR_CLEAR).nonzero()[:, 0]  # g = (margin - |c - c_o| + r_o + r_s) / s
        if len(i):
            term = self.p.clearance
            P = len(term.links)
            k, sph = i // P, i % P
            c = ctx.points(term.links, term.offsets)[k, sph]
            n = c - torch.as_tensor(OBSTACLE_CENTER, dtype=q.dtype)
            n = n / n.norm(dim=-1, keepdim=True)
            lk = [term.links[s_] for s_ in sph.tolist()]
            Jc = _point_jacobians(m, q[k], lk, c, ctx.link_poses[1][k, torch.as_tensor(lk)])
            gs.append(cons["clear"][i]); Gs.append(self._rows(-(n[:, None, :] @ Jc)[:, 0] / SCALES["clear"], None,
                                                              None, k))
        n_x = J.shape[1]
        g = torch.cat(gs) if gs else q.new_zeros(0)
        G = torch.cat(Gs) if Gs else q.new_zeros(0, n_x)
        return merit, (r, J, g, G)

    @staticmethod
    def _model_step(r, J, g, G, lam):
        """Minimiser of the convex, piecewise-quadratic model ``|r + J dx|^2 + W |relu(g + G dx)|^2 +
        lam s |dx|^2`` (``s``: mean diagonal of ``J^T J``) by Newton steps on its active set with Armijo
        backtracking on the model (small dense matrices: numpy, no dynamics)."""
        r, J, g, G = (x.detach().numpy() for x in (r, J, g, G))
        JtJ = J.T @ J
        D = lam * (float(np.diag(JtJ).mean()) + 1e-12)
        H0 = JtJ + D * np.eye(J.shape[1])
        b0 = J.T @ r
        W = W_PENALTY

        def phi(dx):
            e = r + J @ dx
            c = np.maximum(g + G @ dx, 0.0)
            return float(e @ e + W * (c @ c) + D * (dx @ dx))
        dx = np.zeros_like(b0)
        f = phi(dx)
        for _ in range(15):
            gg = g + G @ dx
            act = gg > 0
            Ga = G[act]
            grad = H0 @ dx + b0 + W * (Ga.T @ gg[act])
            d = -np.linalg.solve(H0 + W * (Ga.T @ Ga), grad)
            slope = float(grad @ d)
            if slope > -1e-12 * max(1.0, f):
                break
            t, fn = 1.0, f
            while t > 1e-4:
                fn = phi(dx + t * d)
                if fn <= f + 1e-4 * t * slope:
                    break
                t *= 0.5
            dx, f_old, f = dx + t * d, f, fn
            if f_old - f <= 1e-10 * max(1.0, f):
                break
        return torch.as_tensor(dx)

    def step(self, start: torch.Tensor, free: torch.Tensor, target: torch.Tensor, iters: int = 2):
        """``iters`` damped Gauss-Newton steps on the free control points ``(n_f, nv)``, each kept only if it
        lowers the merit (otherwise the damping grows tenfold and the step is retried, at most four times;
        it shrinks fivefold after a kept step).
        Returns the free control points, the merit and the number of merit evaluations."""
        lam = self.lam
        merit, lin = self.evaluate(torch.cat((start, free), 0), target, True)
        n_eval = 1
        for it in range(iters):
            last = it == iters - 1
            for _ in range(5):
                dx = self._model_step(*lin, lam).reshape(free.shape)
                mn, lin_n = self.evaluate(torch.cat((start, free + dx), 0), target, not last)
                n_eval += 1
                if mn <= merit:
                    free, merit, lin = free + dx, mn, lin_n
                    lam = max(lam / 5, 1e-8)
                    break
                lam = min(lam * 10, 1e3)
            else:
                break
            if lin is None:
                break
        self.lam = lam
        return free, merit, n_eval


# ------------------------------------------------------------------------------------------------------
class MPCPlanner:
    """Short-horizon B-spline plans re-optimised from the measured state (see the module docstring).

    ``control_points`` (n_ctrl, nq): the current plan over ``[t_plan, t_plan + horizon]``."""

    def __init__(self, model: tc.Model, q_home: torch.Tensor, period: float, horizon: float = HORIZON,
                 n_ctrl: int = N_CTRL, degree: int = DEGREE, n_samples: int = N_SAMPLES, iters: int = 2,
                 solver: str = "gauss-newton"):
        if solver not in ("gauss-newton", "lbfgs"):
            raise ValueError(f"MPCPlanner: solver must be 'gauss-newton' or 'lbfgs', got {solver!r}")
        self.model, self.horizon, self.period, self.iters, self.solver = model, horizon, period, iters, solver
        self.problem = PlanProblem(model, q_home)
        self.spline = BSpline(model.nq, n_ctrl, degree=degree, t_span=(0.0, horizon))
        D = model.dtype
        self.t = torch.linspace(0.0, horizon, n_samples, dtype=D)
        self.B = self.spline.basis(self.t, 2)
        # start continuity: [N(0); N'(0); N''(0)] on the first three control points (the others vanish there)
        B0 = self.spline.basis(torch.zeros(1, dtype=D), 2)
        self.A3 = torch.cat([Bk[:, :3] for Bk in B0], 0)
        # feed-forward table: the plan at the control instants of one period
        self.n_sub = max(1, int(round(period / DT)))
        self.t_sub = torch.arange(self.n_sub, dtype=D) * DT
        self.B_sub = self.spline.basis(self.t_sub, 2)
        # warm start: least squares of the previous plan shifted by one period, continued past its end at
        # its final velocity, on a fine grid: q_old(tau + period) = B_shift @ C_old
        tf = torch.linspace(0.0, horizon, 26, dtype=D)
        self.B_fit = self.spline.basis(tf, 0)[0]
        ts = tf + period
        over = (ts - horizon).clamp(min=0.0)[:, None]
        B_end = self.spline.basis(torch.tensor([horizon], dtype=D), 1)[1]
        self.B_shift = self.spline.basis(ts.clamp(max=horizon), 0)[0] + over * B_end
        self.P_fit = torch.linalg.pinv(self.B_fit[:, 3:])
        self.free = torch.zeros(n_ctrl - 3, model.nq, dtype=D, requires_grad=True)
        self.start = q_home.expand(3, model.nq).clone()
        self.control_points = torch.cat((self.start, self.free.detach()), 0)
        self.free.data.copy_(q_home.expand(n_ctrl - 3, model.nq))
        self._first = True
        self.gn = GaussNewton(self.problem, self.B)

    def plan_state(self, tau: float):
        """The current plan's ``q, qd, qdd`` (nq,) at ``tau`` s after its start."""
        B = self.spline.basis(torch.tensor([min(tau, self.horizon)], dtype=self.model.dtype), 2)
        return tuple((Bk @ self.control_points)[0] for Bk in B)

    def replan(self, q, qd, qdd, target):
        """New plan from the state ``(q, qd, qdd)`` (nq,) for the reference ``target (T, 3)`` at the plan's
        samples; returns the feed-forward table ``(q_p, qd_p, qdd_p, tau_ff)``, each (n_sub, nq)."""
        start = torch.linalg.solve(self.A3, torch.stack((q, qd, qdd)))
        with torch.no_grad():
            if not self._first:  # warm start: the previous plan shifted by one period
                rhs = self.B_shift @ self.control_points - self.B_fit[:, :3] @ start
                self.free.copy_(self.P_fit @ rhs)
        self._first = False
        target = torch.as_tensor(target, dtype=q.dtype)
        if self.solver == "gauss-newton":
            self.gn.lam = self.gn.damping  # each re-plan starts from the nominal damping
            with torch.no_grad():
                free, _, _ = self.gn.step(start, self.free.detach(), target, self.iters)
                self.free.copy_(free)
        else:
            self._lbfgs(start, target)
        with torch.no_grad():
            self.control_points = torch.cat((start, self.free), 0)
            q_p, qd_p, qdd_p = (Bk @ self.control_points for Bk in self.B_sub)
            tau_ff = tc.inverse_dynamics(self.model, q_p, qd_p, qdd_p)
        return q_p, qd_p, qdd_p, tau_ff

    def _lbfgs(self, start, target):
        """A fixed budget of L-BFGS iterations on the merit, gradients by the analytic backward."""
        opt = torch.optim.LBFGS([self.free], lr=1.0, max_iter=self.iters, history_size=10,
                                line_search_fn="strong_wolfe", tolerance_grad=1e-9, tolerance_change=1e-12)

        def closure():
            opt.zero_grad()
            C = torch.cat((start, self.free), 0)
            cost, cons, _ = self.problem.evaluate(*(Bk @ C for Bk in self.B), target)
            merit = cost + W_PENALTY * sum(torch.relu(g).square().sum() for g in cons.values())
            merit.backward()
            return merit

        opt.step(closure)


def open_loop_plan(model: tc.Model, q_home: torch.Tensor, duration: float, knot_spacing: float = 0.125,
                   sample_dt: float = 0.025, progress: bool = False):
    """One plan over the whole run from rest at home, the whole reference known (the baseline), solved by
    :func:`torch_cmtm.optim.penalty_method`; returns the spline and its control points."""
    n_ctrl = int(math.ceil(duration / knot_spacing)) + DEGREE
    sp = BSpline(model.nq, n_ctrl, degree=DEGREE, t_span=(0.0, duration), start=q_home, start_zero_derivs=2,
                 init=q_home.expand(n_ctrl, model.nq))
    t = torch.linspace(0.0, duration, int(round(duration / sample_dt)) + 1, dtype=model.dtype)
    target = torch.as_tensor(reference(t.numpy()))
    prob = PlanProblem(model, q_home)

    def fun():
        c, g, _ = prob.evaluate(*sp(t, 2), target)
        return c, g
    res = penalty_method(fun, sp, (), weight0=W_PENALTY, growth=10.0, tol=1e-2, max_outer=5, inner_iters=400,
                         progress=progress)
    return sp, res


# ------------------------------------------------------------------------------------------------------
def simulate(mj, ids, model: tc.Model, duration: float, mode: str, replan_hz: float = 50.0, pushes=PUSHES,
             iters: int = 2, solver: str = "gauss-newton", log=print, plan_cache: dict = None):
    """One run: ``mode`` "mpc" (re-plan at ``replan_hz``) or "open_loop" (the whole-run plan, tracked;
    ``plan_cache``, a dict, keeps that plan for the next open-loop run). Returns the log (numpy arrays)."""
    import mujoco
    d = mujoco.MjData(mj)
    D = model.dtype
    q_home = torch.tensor(ps.Q_HOME, dtype=D)
    d.qpos[ids["qpos"]] = ps.Q_HOME
    mujoco.mj_forward(mj, d)
    n = int(round(duration / DT))
    lim = model.effort_limit.numpy()
    L = {k: np.zeros((n, model.nq)) for k in ("q", "qd", "tau", "tau_cmd", "q_plan", "qd_plan", "tau_ff")}
    L["t"] = np.arange(n) * DT
    L["push"] = np.zeros((n, 3))
    L["contacts"] = np.zeros(n, dtype=np.int64)
    solve_times, solve_cpu, replan_t = [], [], []
    period = 1.0 / replan_hz
    every = int(round(period / DT))
    if mode == "mpc":
        planner = MPCPlanner(model, q_home, period, iters=iters, solver=solver)
        qdd_prev = torch.zeros(model.nq, dtype=D)
    else:
        cache = {} if plan_cache is None else plan_cache
        if cache.get("duration") != duration:
            t0, c0 = time.perf_counter(), time.thread_time()
            cache.update(duration=duration, plan=open_loop_plan(model, q_home, duration),
                         wall=time.perf_counter() - t0, cpu=time.thread_time() - c0)
        sp, res = cache["plan"]
        solve_times.append(cache["wall"])
        solve_cpu.append(cache["cpu"])
        replan_t.append(0.0)
        with torch.no_grad():
            q_p, qd_p, qdd_p = sp(torch.as_tensor(L["t"], dtype=D), 2)
            tau_ff = tc.inverse_dynamics(model, q_p, qd_p, qdd_p)
        table = [x.numpy() for x in (q_p, qd_p, qdd_p, tau_ff)]
        log(f"  open-loop plan: {solve_times[0]:.1f} s, worst violation {float(res.violation):.3g} "
            f"({res.n_outer} outer iterations)")
    for k in range(n):
        t = k * DT
        q = d.qpos[ids["qpos"]].copy()
        qd = d.qvel[ids["dof"]].copy()
        if mode == "mpc":
            j = k % every
            if j == 0:
                tq, tqd = torch.as_tensor(q), torch.as_tensor(qd)
                if k > 0:  # acceleration continuity: the previous plan's qdd now
                    qdd_prev = planner.plan_state(period)[2]
                target = reference(t + planner.t.numpy(), now=t)
                t0, c0 = time.perf_counter(), time.thread_time()
                table = [x.numpy() for x in planner.replan(tq, tqd, qdd_prev, target)]
                solve_times.append(time.perf_counter() - t0)
                solve_cpu.append(time.thread_time() - c0)
                replan_t.append(t)
        else:
            j = k
        q_p, qd_p, tau_ff = table[0][j], table[1][j], table[3][j]
        cmd = tau_ff + KP * (q_p - q) + KD * (qd_p - qd)
        tau = np.clip(cmd, -lim, lim)
        d.ctrl[:] = tau
        f = np.zeros(3)
        for (ts, dur, force) in pushes:
            if ts <= t < ts + dur:
                f = f + np.asarray(force)
        d.xfrc_applied[ids["hand"], :3] = f
        L["q"][k], L["qd"][k], L["tau"][k], L["tau_cmd"][k] = q, qd, tau, cmd
        L["q_plan"][k], L["qd_plan"][k], L["tau_ff"][k], L["push"][k] = q_p, qd_p, tau_ff, f
        mujoco.mj_step(mj, d)
        L["contacts"][k] = sum(1 for c in range(d.ncon) if ids["obstacle"] in (d.contact[c].geom1,
                                                                                d.contact[c].geom2))
    L["solve_time"] = np.asarray(solve_times)
    L["solve_cpu"] = np.asarray(solve_cpu)
    L["replan_t"] = np.asarray(replan_t)
    return L


def clearance(mj, ids, q: np.ndarray, stride: int = 5) -> np.ndarray:
    """Smallest distance (m) between the arm's MuJoCo geoms and the obstacle at every ``stride``-th logged
    configuration (``mj_geomDistance``; negative = penetration)."""
    import mujoco
    d = mujoco.MjData(mj)
    out = []
    for qk in q[::stride]:
        d.qpos[ids["qpos"]] = qk
        mujoco.mj_kinematics(mj, d)
        out.append(min(mujoco.mj_geomDistance(mj, d, g, ids["obstacle"], 1.0, None) for g in ids["arm_geoms"]))
    return np.asarray(out)


def report(model: tc.Model, mj, ids, L: dict, period: float, jump_window: float = 0.5) -> dict:
    """Tracking error, torque-limit and clearance margins and solve times of one run."""
    D = model.dtype
    q = torch.as_tensor(L["q"], dtype=D)
    ee = tc.forward_kinematics(model, q).p[:, model.link(EE_LINK)].numpy()
    err = np.linalg.norm(ee - reference(L["t"]), axis=-1)
    steady = L["t"] >= jump_window  # away from the start and the jumps
    for t0, _ in CENTERS:
        steady &= ~((L["t"] >= t0) & (L["t"] < t0 + jump_window))
    lim = model.effort_limit.numpy()
    cl = clearance(mj, ids, L["q"])
    st = L["solve_time"]
    return {
        "median tracking error [mm]": 1e3 * float(np.median(err)),
        "95th pct tracking error [mm]": 1e3 * float(np.quantile(err, 0.95)),
        "worst tracking error [mm]": 1e3 * float(err.max()),
        "median error away from jumps [mm]": 1e3 * float(np.median(err[steady])) if steady.any() else math.nan,
        "worst error away from jumps [mm]": 1e3 * float(err[steady].max()) if steady.any() else math.nan,
        "smallest torque margin [% of limit]": 100 * float((1 - np.abs(L["tau"]) / lim).min()),
        "saturated steps [%]": 100 * float((np.abs(L["tau_cmd"]) > lim).any(-1).mean()),
        "worst |qd| / limit": float((np.abs(L["qd"]) / model.velocity_limit.numpy()).max()),
        "smallest clearance [mm]": 1e3 * float(cl.min()),
        "steps in contact with the obstacle": int((L["contacts"] > 0).sum()),
        "re-plans per second": float(len(st) / (L["t"][-1] + DT)) if len(st) > 1 else 0.0,
        "median solve [ms]": 1e3 * float(np.median(st)),
        "worst solve [ms]": 1e3 * float(st.max()),
        "median solve, CPU time [ms]": 1e3 * float(np.median(L["solve_cpu"])),
        "worst solve, CPU time [ms]": 1e3 * float(L["solve_cpu"].max()),
        "_err": err, "_ee": ee,
    }


def print_table(rows: dict):
    names = list(rows)
    keys = [k for k in rows[names[0]] if not k.startswith("_")]
    print(f"\n{'':38s}" + "".join(f"{n:>18s}" for n in names))
    for k in keys:
        print(f"{k:38s}" + "".join(f"{rows[n][k]:18.4g}" for n in names))


def save_figures(fig_dir, runs: dict, model: tc.Model):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    os.makedirs(fig_dir, exist_ok=True)
    fig, axs = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    for name, (L, R) in runs.items():
        axs[0].plot(L["t"], 1e3 * R["_err"], label=name)
        axs[1].plot(L["t"], 100 * (np.abs(L["tau"]) / model.effort_limit.numpy()).max(-1), label=name)
    axs[0].set_ylabel("hand-target distance [mm]"); axs[0].set_yscale("log")
    axs[1].set_ylabel("max |tau| / limit [%]"); axs[1].axhline(100, color="k", ls="--", lw=0.8)
    L0 = next(iter(runs.values()))[0]
    axs[2].plot(L0["t"], np.linalg.norm(L0["push"], axis=-1), "k")
    axs[2].set_ylabel("push [N]"); axs[2].set_xlabel("t [s]")
    for t0, _ in CENTERS[1:]:
        for a in axs:
            a.axvline(t0, color="0.6", ls=":", lw=1)
    for a in axs[:2]:
        a.legend(fontsize=8); a.grid(alpha=0.3)
    fig.suptitle("Panda in MuJoCo: receding-horizon control vs the open-loop plan (dotted: target jumps)")
    fig.tight_layout(); fig.savefig(os.path.join(fig_dir, "tracking.png"), dpi=110); plt.close(fig)

    fig, axs = plt.subplots(1, 2, figsize=(11, 4.6))
    ref = reference(L0["t"])
    c = np.asarray(OBSTACLE_CENTER)
    for ax, (i, j), lab in zip(axs, ((1, 2), (1, 0)), (("y [m]", "z [m]"), ("y [m]", "x [m]"))):
        ax.plot(ref[:, i], ref[:, j], color="0.6", lw=1, label="target")
        for name, (L, R) in runs.items():
            ax.plot(R["_ee"][:, i], R["_ee"][:, j], lw=1.2, label=name)
        ax.add_patch(plt.Circle((c[i], c[j]), OBSTACLE_RADIUS, color="C3", alpha=0.4, label="obstacle"))
        ax.set_aspect("equal"); ax.set_xlabel(lab[0]); ax.set_ylabel(lab[1]); ax.grid(alpha=0.3)
    axs[0].set_title("hand paths, seen from the front"); axs[1].set_title("seen from above")
    axs[0].legend(fontsize=8)
    fig.tight_layout(); fig.savefig(os.path.join(fig_dir, "paths.png"), dpi=110); plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=4.5, help="simulated time [s]")
    ap.add_argument("--replan-hz", type=float, default=50.0, help="re-planning rate (simulated time)")
    ap.add_argument("--solver", default="gauss-newton", choices=("gauss-newton", "lbfgs"),
                    help="re-planning solver: Gauss-Newton on the analytic Jacobians, or L-BFGS on the analytic "
                         "gradient")
    ap.add_argument("--iters", type=int, default=None,
                    help="iterations per re-plan (default: 2 Gauss-Newton steps, 6 L-BFGS iterations)")
    ap.add_argument("--pushes", default="with", choices=("with", "without", "both"),
                    help="run with the pushes, without them, or both (the comparison in the README)")
    ap.add_argument("--no-baseline", action="store_true", help="skip the open-loop baseline")
    ap.add_argument("--out", default=None, help="save the MuJoCo log of the MPC run (and the baseline's) here")
    ap.add_argument("--fig-dir", default=None)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    model = ps.load_panda()
    mj, ids = mujoco_model()
    scenarios = {"with": [True], "without": [False], "both": [True, False]}[args.pushes]
    modes = ["mpc"] + ([] if args.no_baseline else ["open_loop"])
    iters = args.iters if args.iters is not None else (2 if args.solver == "gauss-newton" else 6)
    runs, cache = {}, {}
    for pushed in scenarios:
        for mode in modes:
            name = mode + ("" if pushed else "_no_push")
            print(f"running {name} ({args.duration} s simulated)", flush=True)
            t0 = time.perf_counter()
            L = simulate(mj, ids, model, args.duration, mode, args.replan_hz, PUSHES if pushed else (), iters,
                         args.solver, plan_cache=cache)
            print(f"  {time.perf_counter() - t0:.1f} s wall")
            runs[name] = (L, report(model, mj, ids, L, 1.0 / args.replan_hz))
    print_table({k: v[1] for k, v in runs.items()})
    main_run = next(iter(runs))  # "mpc" (with pushes) or "mpc_no_push"
    R = runs[main_run][1]
    rt = R["median solve [ms]"] <= 1e3 / args.replan_hz
    rt_cpu = R["median solve, CPU time [ms]"] <= 1e3 / args.replan_hz
    print(f"\nre-planning at {R['re-plans per second']:.0f} Hz (simulated); per re-plan on one thread: median "
          f"{R['median solve [ms]']:.1f} ms wall ({R['median solve, CPU time [ms]']:.1f} ms CPU), worst "
          f"{R['worst solve [ms]']:.1f} ms wall ({R['worst solve, CPU time [ms]']:.1f} ms CPU); the median "
          f"{'fits' if rt else 'does NOT fit'} the {1e3 / args.replan_hz:.0f} ms period in wall time, "
          f"{'fits' if rt_cpu else 'does NOT fit'} it in CPU time")
    if args.out:
        out = {}
        for mode, (L, Rm) in runs.items():  # the first MPC run unprefixed, the others prefixed by their name
            pre = "" if mode == main_run else mode + "_"
            for k in ("t", "q", "qd", "tau", "tau_cmd", "tau_ff", "q_plan", "push", "contacts", "solve_time",
                      "solve_cpu", "replan_t"):
                out[pre + k] = L[k]
            out[pre + "target"] = reference(L["t"])
            out[pre + "ee"] = Rm["_ee"]
        out.update(robot=ps.PANDA_COLLISION_URDF, ee_link=EE_LINK, dt=DT, replan_hz=args.replan_hz,
                   horizon=HORIZON, obstacle_center=np.asarray(OBSTACLE_CENTER), obstacle_radius=OBSTACLE_RADIUS,
                   effort_limit=model.effort_limit.numpy(), velocity_limit=model.velocity_limit.numpy(),
                   kp=KP, kd=KD)
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        np.savez(args.out, **out)
        print(f"saved {args.out}")
    if args.fig_dir:
        save_figures(args.fig_dir, {k: v for k, v in runs.items() if k.endswith("no_push") == (not scenarios[0])},
                     model)
        print(f"figures in {args.fig_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
