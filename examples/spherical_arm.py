#!/usr/bin/env python
"""Dynamic collision-free motion of a redundant arm of five spherical joints (seed paper, section 3.1).

Five ball joints in series (links 0.2 m, 3 kg, CoM 0.1 m along z, I_c = diag(11.2, 11.2, 2.4)e-3), no
gravity. The end effector (tip of link 5) starts at rest at [0 0 1] (t = 0), passes [0 1 0] (t = 1 s)
and stops at [1 0 0] (t = 2 s) with zero joint velocities and accelerations. Six square hollow
obstacles (four cylinders, diameter 0.1 m, length 0.4 m, centre lines forming a 0.4 m square) sit at
0.4 m and 0.8 m along x, y and z, each in the plane perpendicular to its axis. Constraints:
|tau| < 0.1 Nm on the base joint, < 20 on the others; every joint centre 2..5 at least 0.15 m from every
cylinder's centre line; joint centres pairwise at least 0.1 m apart. Rotation vectors are B-splines
(degree 5, boundary values and zero end derivatives by construction, section 2.1); the penalty method
with quasi-Newton (L-BFGS) solves it, several starts as one batch, gradients by autograd through
torch_cmtm's CMTM kinematics (Eq. 10) and inverse dynamics (Eqs. 18, 31, 36).

The problem has a topological twist (DESIGN.md): no 0.2 m link can cross a hoop's centre line, so the
initial trajectory is built with the right topology: fold the arm in an accordion so that the outer
joints slide back along the hoop axis through the holes, turn the folded arm (all joints then lie
within 0.297 m of the origin, where no obstacle reaches), unfold along the next axis. With no gravity
the base torque is the rate of the arm's angular momentum about the origin, so the turn has to be a
falling-cat reorientation: the initial trajectory keeps the momentum at zero (the fold is compensated
by link 5, which is free since only joint centres are constrained; the turn is a closed shape loop
whose zero-momentum holonomy is solved to be the required 90 degree turn), and the penalty method then
works on the residual torques from there.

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

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

import torch_cmtm as tc  # noqa: E402
from torch_cmtm import so3  # noqa: E402
from torch_cmtm.algorithms.kinematics import body_states  # noqa: E402
from torch_cmtm.optim import augmented_lagrangian, penalty_method  # noqa: E402
from torch_cmtm.trajectory import BSpline, JointTrajectory  # noqa: E402

MJCF_PATH = os.path.join(ROOT, "models", "spherical_arm.xml")
T_END = 2.0
LINK = 0.2
EE_OFFSET = (0.0, 0.0, 0.2)
TARGETS = ((0.0, (0.0, 0.0, 1.0)), (1.0, (0.0, 1.0, 0.0)), (2.0, (1.0, 0.0, 0.0)))
TAU_BASE, TAU_OTHER = 0.1, 20.0
CLEARANCE, SELF_DIST = 0.15, 0.1
VIA_TOL = 1e-3  # m: the via point is met to 1 mm


# ------------------------------------------------------------------------------------------------------
# model, obstacles, geometry
def check_gradient_backend(model: tc.Model, mode: str = "analytic") -> str:
    """Probe torch_cmtm's gradient mode on a tiny batch; fall back to the pure-autograd twin (same
    recursions, differentiated by autograd) if the analytic backward fails to run here."""
    from torch_cmtm import backend
    backend.set_gradient_mode(mode)
    q = torch.randn(2, 15, dtype=torch.float64, requires_grad=True)
    try:
        tc.inverse_dynamics(model, q, q * 0.5, q * 0.2).square().sum().backward()
        if not torch.isfinite(q.grad).all():
            raise RuntimeError("non-finite gradient")
        return mode
    except Exception as e:  # noqa: BLE001
        if mode == "autograd":
            raise
        print(f"warning: analytic gradients unavailable ({type(e).__name__}: {e}); using autograd", flush=True)
        backend.set_gradient_mode("autograd")
        return "autograd"


def build_model(dtype=torch.float64) -> tc.Model:
    """``models/spherical_arm.xml`` through ``load_mjcf`` when present, else the same arm by the builder."""
    if os.path.exists(MJCF_PATH):
        try:
            from torch_cmtm.loaders.mjcf import load_mjcf
            return load_mjcf(MJCF_PATH).to(dtype)
        except ImportError:
            pass
    b = tc.ModelBuilder(gravity=(0.0, 0.0, 0.0), name="spherical_arm")
    b.add_link("world")
    prev = "world"
    for k in range(1, 6):
        b.add_link(f"link{k}", mass=3.0, com=(0, 0, 0.1), inertia=np.diag([11.2, 11.2, 2.4]) * 1e-3)
        b.add_joint(f"joint{k}", "spherical", prev, f"link{k}", xyz=(0, 0, LINK if k > 1 else 0.0))
        prev = f"link{k}"
    return b.build(dtype=dtype)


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


def arm_points(model: tc.Model, q: torch.Tensor):
    """Joint centres 1..5 (..., 5, 3) and end effector (..., 3) in the world, by ``forward_kinematics``
    (CMTM products, Eq. 10; the joint centre of link k is its frame origin, the end effector 0.2 m along
    link 5's z axis)."""
    fk = tc.forward_kinematics(model, q)
    idx = [model.link(f"link{k}") for k in range(1, 6)]
    P = fk.p[..., idx, :]
    off = torch.tensor(EE_OFFSET, dtype=q.dtype, device=q.device)
    ee = P[..., 4, :] + (fk.R[..., idx[4], :, :] @ off)
    return P, ee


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


# ------------------------------------------------------------------------------------------------------
# initial trajectory with the right topology
def _smooth(u):
    u = np.clip(u, 0.0, 1.0)
    return u ** 3 * (10 - 15 * u + 6 * u * u)


def _rot(axis, ang):
    r = np.zeros(3)
    r["xyz".index(axis)] = ang
    return so3.exp(torch.tensor(r)).numpy()


def _log(R):
    return so3.log(torch.as_tensor(R)).numpy()


def _rot_axis(axis, ang):
    return so3.exp(torch.tensor(np.asarray(axis, dtype=np.float64) * ang)).numpy()


def initial_path(t: np.ndarray, fold: float = math.radians(72.0), sign: float = 1.0,
                 windows=((0.0, 0.3), (0.12, 0.4), (0.3, 0.7))) -> np.ndarray:
    """Rotation vectors (T, 15) of the topologically right path.

    In each second the arm folds as an accordion (world orientations of links 1..5: ``Ry(-b)``,
    ``Ry(b)``, ``Ra(c)``, ``Ra(-c)``, identity, in the arm's frame at the start of the second, with ``a``
    the diagonal axis (-1, 1, 0)/sqrt2), so joints 3 and 5 stay on the hoop axis and slide back through
    the holes while joint 4 leaves towards the hoop's corner, where the hole is widest; then the folded
    arm turns rigidly (base joint only) onto the next axis, and unfolds (the fold mirrored in time).
    ``windows``: (start, end) of the b fold, the c fold and the turn within each second; ``sign``
    mirrors the fold.
    """
    (b0, b1), (c0, c1), (r0, r1) = windows
    a = np.array([-1.0, 1.0, 0.0]) / math.sqrt(2.0)
    y = np.array([0.0, 1.0, 0.0])
    q = np.zeros((len(t), 15))
    bases = (np.eye(3), _rot("x", -math.pi / 2))
    for i, ti in enumerate(t):
        ph = 0 if ti < 1.0 else 1
        u = ti - ph
        uu = 1.0 - u if u > 0.5 else u
        b = sign * fold * _smooth((uu - b0) / (b1 - b0))
        c = sign * fold * _smooth((uu - c0) / (c1 - c0))
        s = _smooth((u - r0) / (r1 - r0)) * (-math.pi / 2)
        turn = _rot("x", s) if ph == 0 else _rot("z", s)
        Rw = [_rot_axis(y, -b), _rot_axis(y, b), _rot_axis(a, c), _rot_axis(a, -c), np.eye(3)]
        q[i, 0:3] = _log(turn @ bases[ph] @ Rw[0])
        for k in range(1, 5):
            q[i, 3 * k:3 * k + 3] = _log(Rw[k - 1].T @ Rw[k])
    return q


def angular_momentum(model: tc.Model, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
    """Angular momentum of the whole arm about the origin, world frame (..., 3): ``sum_b R_b n_b +
    p_b x R_b f_b`` with ``[f_b; n_b] = M_b v_b`` (Eq. 16 inertia, body-frame twist from Eq. 10). With no
    gravity the base torque is its rate of change (in link 1's frame)."""
    z = torch.zeros_like(qd)
    bs = body_states(model, q, qd, z, q.new_zeros(q.shape[:-1] + (6,)))
    h = (model.M.to(q.dtype) @ bs.v[..., None])[..., 0]
    f = (bs.R @ h[..., :3, None])[..., 0]
    n = (bs.R @ h[..., 3:, None])[..., 0]
    return (n + torch.linalg.cross(bs.p, f)).sum(-2)


def _compensating_rate(model, q, qd, j, axis=None):
    """Local angular velocity of spherical joint ``j`` (0-based) that zeroes the angular momentum, the
    other joints moving at ``qd``: ``psi_j = -A_j^-1 L(qd with psi_j = 0)``, ``A_j = dL/dpsi_j``; with a
    local ``axis`` (3,), the rate about that axis only (least squares: planar motions)."""
    base = qd.clone()
    base[..., 3 * j:3 * j + 3] = 0
    cols = torch.zeros(q.shape[:-1] + (3, 15), dtype=q.dtype)
    for k in range(3):
        cols[..., k, 3 * j + k] = 1.0
    Q = torch.cat((q[..., None, :], q[..., None, :].expand(*q.shape[:-1], 3, 15)), -2)
    L = angular_momentum(model, Q, torch.cat((base[..., None, :], cols), -2))
    A = L[..., 1:, :].transpose(-1, -2)
    if axis is not None:
        ax = torch.as_tensor(axis, dtype=q.dtype)
        col = A @ ax
        alpha = -(col * L[..., 0, :]).sum(-1) / col.square().sum(-1)
        return alpha[..., None] * ax
    return -torch.linalg.solve(A, L[..., 0, :, None])[..., 0]


def _rates(Rs: np.ndarray, dt: float) -> np.ndarray:
    """Local angular velocities (N, J, 3) of rotation sequences (N, J, 3, 3) by central log differences."""
    Rt = torch.as_tensor(Rs)
    fwd = so3.log(Rt[:-1].transpose(-1, -2) @ Rt[1:]).numpy() / dt
    w = np.zeros(Rs.shape[:-1])
    w[1:-1] = 0.5 * (fwd[1:] + fwd[:-1])
    w[0], w[-1] = fwd[0], fwd[-1]
    return w


def fold_path(model, u: np.ndarray, fold: float, windows) -> np.ndarray:
    """Relative joint rotations (N, 5, 3, 3) of the accordion fold on the phase-local times ``u`` (from the
    straight arm, base frame = identity), planar in the diagonal plane normal to a = (-1, 1, 0)/sqrt2:
    link orientations Ra(-b), Ra(b), Ra(c), Ra(-c) (joints 3 and 5 stay on the axis; joints 2 and 4 move
    towards the hoops' corners, where the holes are widest), and link 5 turned about a (integrated,
    Heun on SO(3)) so that the angular momentum stays zero: the end effector is unconstrained."""
    (b0, b1), (c0, c1) = windows
    a = np.array([-1.0, 1.0, 0.0]) / math.sqrt(2.0)
    y = np.array([0.0, 1.0, 0.0])
    N = len(u)
    rel = np.zeros((N, 5, 3, 3))
    for i, ui in enumerate(u):
        b = fold * _smooth((ui - b0) / (b1 - b0))
        c = fold * _smooth((ui - c0) / (c1 - c0))
        Rw = [_rot_axis(a, -b), _rot_axis(a, b), _rot_axis(a, c), _rot_axis(a, -c)]
        rel[i, 0] = Rw[0]
        for k in range(1, 4):
            rel[i, k] = Rw[k - 1].T @ Rw[k]
    dt = u[1] - u[0]
    w = _rates(rel[:, :4], dt)
    R5 = np.eye(3)
    rel[0, 4] = R5
    dtype = torch.float64

    def psi5(i, R5_):
        rr = rel[i].copy()
        rr[4] = R5_
        q = so3.log(torch.as_tensor(rr)).reshape(15)
        qd = torch.zeros(15, dtype=dtype)
        qd[:12] = torch.as_tensor(w[i]).reshape(12)
        return _compensating_rate(model, q, qd, 4, axis=a).numpy()

    for i in range(N - 1):
        p0 = psi5(i, R5)
        Rp = R5 @ _rot_axis(p0, dt)
        p1 = psi5(i + 1, Rp)
        R5 = R5 @ _rot_axis(0.5 * (p0 + p1), dt)
        rel[i + 1, 4] = R5
    return rel


def _loop_offsets(tau: torch.Tensor, coef: torch.Tensor, second: bool = False):
    """Closed shape loop: rotation-vector offsets and their rates (T, 12) for phase-local tau in [0, 1]:
    ``bump(tau) sum_j (a_j sin 2 pi j tau + b_j cos 2 pi j tau)``, bump = sin^3(pi tau) (zero offset,
    velocity and acceleration at both ends); coef (2, J, 12)."""
    J = coef.shape[1]
    k = 2 * math.pi * torch.arange(1, J + 1, dtype=tau.dtype)
    ph = tau[:, None] * k
    S, C = torch.sin(ph), torch.cos(ph)
    g = S @ coef[0] + C @ coef[1]
    gd = (C * k) @ coef[0] - (S * k) @ coef[1]
    sp = torch.sin(math.pi * tau)[:, None]
    cp = torch.cos(math.pi * tau)[:, None]
    gdd = -(S * k * k) @ coef[0] - (C * k * k) @ coef[1]
    bump, bumpd = sp ** 3, 3 * sp ** 2 * cp * math.pi
    bumpdd = (6 * sp * cp * cp - 3 * sp ** 3) * math.pi ** 2
    if second:
        return bump * g, bumpd * g + bump * gd, bumpdd * g + 2 * bumpd * gd + bump * gdd
    return bump * g, bumpd * g + bump * gd


def _loop_holonomy(model, s0: torch.Tensor, coef: torch.Tensor, duration: float, n: int = 100):
    """Base rotation accumulated over the closed shape loop at zero angular momentum (left-invariant
    connection ``psi_1 = -A_1(s)^-1 L(0, s_dot)``, midpoint rule), the shapes visited (n, 15, base
    zero) and the joint torques along the loop (n, 15; with no gravity they do not depend on the base
    orientation, only on its rates, so the base's psi_1 and its derivative enter)."""
    from torch_cmtm.trajectory import _rot_rates
    tau = (torch.arange(n, dtype=s0.dtype) + 0.5) / n
    off, offd, offdd = _loop_offsets(tau, coef, second=True)
    r = (s0 + off).reshape(n, 4, 3)
    rd = (offd / duration).reshape(n, 4, 3)
    rdd = (offdd / duration ** 2).reshape(n, 4, 3)
    w, dw = _rot_rates(r, rd, rdd)
    z = torch.zeros(n, 3, dtype=s0.dtype)
    q = torch.cat((z, r.reshape(n, 12)), -1)
    qd = torch.cat((z, w.reshape(n, 12)), -1)
    psi1 = _compensating_rate(model, q, qd, 0)
    dt = duration / n
    H = torch.eye(3, dtype=s0.dtype)
    for k in range(n):
        H = H @ so3.exp(psi1[k] * dt)
    dpsi1 = torch.gradient(psi1, spacing=dt, dim=0)[0]
    qd = torch.cat((psi1, w.reshape(n, 12)), -1)
    qdd = torch.cat((dpsi1, dw.reshape(n, 12)), -1)
    tq = tc.inverse_dynamics(model, q, qd, qdd)
    return H, q, tq


def design_loop(model, s0: np.ndarray, H_target: np.ndarray, duration: float, harmonics: int = 2,
                iters: int = 150, seed: int = 0):
    """Shape-loop coefficients whose zero-momentum holonomy is ``H_target`` (the falling-cat turn),
    keeping joints 2..5 in the obstacle-free ball (|p| <= 0.285 m) and 0.105 m apart."""
    g = torch.Generator().manual_seed(seed)
    coef = (0.2 * torch.randn(2, harmonics, 12, generator=g, dtype=torch.float64)).requires_grad_(True)
    s0t = torch.as_tensor(s0)
    Ht = torch.as_tensor(H_target)
    opt = torch.optim.LBFGS([coef], lr=1.0, max_iter=iters, line_search_fn="strong_wolfe",
                            tolerance_grad=1e-12, tolerance_change=1e-15)

    def loss_parts():
        H, q, tq = _loop_holonomy(model, s0t, coef, duration)
        err = (H - Ht).square().sum().sqrt() / math.sqrt(8.0)  # = sin(angle / 2) of Ht^T H
        P, _ = arm_points(model, q)
        ball = torch.relu(P[:, 1:].norm(dim=-1) - 0.285).square().sum()
        selfc = torch.relu(0.105 - pair_distances(P)).square().sum()
        torque = torch.relu(tq[:, 3:].abs() / (0.95 * TAU_OTHER) - 1).square().sum()
        return err.square().sum(), ball + selfc + 1e-3 * torque, 1e-4 * coef.square().sum() + 1e-6 * tq.square().sum()

    def closure():
        opt.zero_grad()
        e, p, r = loss_parts()
        tot = 100 * e + 1e3 * p + r
        tot.backward()
        return tot

    opt.step(closure)
    with torch.no_grad():
        e, p, r = loss_parts()
    return coef.detach(), float(e.sqrt()), float(p)


def zero_momentum_path(model, n_per_s: int = 400, fold: float = math.radians(72.0),
                       windows=((0.0, 0.21), (0.11, 0.28)), seed: int = 0, verbose: bool = False,
                       trials: int = 6, loop_iters: int = 150):
    """The initial trajectory (t, q) on ``2 n_per_s + 1`` samples: in each second fold (zero momentum by
    joint 5), turn by a shape loop of zero momentum (the base follows the connection; the loop is solved
    for the 90 degree holonomy), unfold (the fold mirrored in time)."""
    u = np.linspace(0.0, 1.0, n_per_s + 1)
    f_end = windows[1][1]
    nf = int(round(f_end * n_per_s))
    fold_rel = fold_path(model, u[:nf + 1], fold, windows)
    s0 = so3.log(torch.as_tensor(fold_rel[-1, 1:])).reshape(12).numpy()
    B = float(fold)
    bases = (np.eye(3), _rot("x", -math.pi / 2), _rot("z", -math.pi / 2) @ _rot("x", -math.pi / 2))
    dur = 1.0 - 2 * f_end
    q_all = np.zeros((2 * n_per_s + 1, 15))
    info = []
    for ph in range(2):
        Rstart = bases[ph] @ fold_rel[-1, 0]
        Rend = bases[ph + 1] @ fold_rel[-1, 0]
        Ht = Rstart.T @ Rend
        best = None
        for trial in range(trials):
            coef, err, pen = design_loop(model, s0, Ht, dur, iters=loop_iters, seed=seed + 7 * trial + ph)
            if best is None or err + 10 * pen < best[1] + 10 * best[2]:
                best = (coef, err, pen)
            if err < 2e-2 and pen < 1e-4:
                break
        coef, err, pen = best
        info.append((err, pen))
        if verbose:
            with torch.no_grad():
                tq = _loop_holonomy(model, torch.as_tensor(s0), coef, dur)[2]
            print(f"phase {ph}: loop holonomy error {err:.2e} rad, geometry penalty {pen:.1e}, "
                  f"max loop torque {float(tq[:, 3:].abs().max()):.1f} Nm")
        n_turn = n_per_s - 2 * nf
        # integrate the base over the turn on the fine grid (midpoint rule)
        taus = (np.arange(n_turn) + 0.5) / n_turn
        tt = torch.as_tensor(taus)
        off, offd = _loop_offsets(tt, coef)
        r = (torch.as_tensor(s0) + off).reshape(-1, 4, 3)
        from torch_cmtm.trajectory import _rot_rates
        w, _ = _rot_rates(r, (offd / dur).reshape(-1, 4, 3), torch.zeros_like(r))
        qz = torch.cat((torch.zeros(n_turn, 3, dtype=torch.float64), r.reshape(-1, 12)), -1)
        qdz = torch.cat((torch.zeros(n_turn, 3, dtype=torch.float64), w.reshape(-1, 12)), -1)
        psi1 = _compensating_rate(model, qz, qdz, 0).numpy()
        off_grid, _ = _loop_offsets(torch.as_tensor(np.arange(n_turn + 1) / n_turn), coef)
        R1s = [Rstart.copy()]
        dtt = dur / n_turn
        for k in range(n_turn):
            R1s.append(R1s[-1] @ _rot_axis(psi1[k], dtt))
        # spread the loop's small holonomy residual smoothly over the turn (instead of a jump)
        resid = _log(R1s[-1].T @ Rend)
        R1s = [R @ _rot_axis(resid, _smooth(k / n_turn)) for k, R in enumerate(R1s)]
        i0 = ph * n_per_s
        for i in range(nf + 1):  # fold
            q_all[i0 + i, :3] = _log(bases[ph] @ fold_rel[i, 0])
            q_all[i0 + i, 3:] = so3.log(torch.as_tensor(fold_rel[i, 1:])).reshape(12).numpy()
        for k in range(n_turn + 1):  # turn
            q_all[i0 + nf + k, :3] = _log(R1s[k])
            q_all[i0 + nf + k, 3:] = s0 + off_grid[k].numpy()
        for i in range(nf + 1):  # unfold: the fold mirrored in time
            j = i0 + n_per_s - i
            q_all[j, :3] = _log(bases[ph + 1] @ fold_rel[i, 0])
            q_all[j, 3:] = so3.log(torch.as_tensor(fold_rel[i, 1:])).reshape(12).numpy()
    t = np.linspace(0.0, T_END, 2 * n_per_s + 1)
    return t, unwrap_rotvecs(q_all), info


def unwrap_rotvecs(q: np.ndarray) -> np.ndarray:
    """Make rotation-vector samples (N, 3k) continuous in time: where log's angle-in-[0, pi] branch
    jumps, use the equivalent vector ``r (1 - 2 pi / |r|)`` (the same rotation) instead."""
    q = q.copy()
    for j in range(q.shape[1] // 3):
        r = q[:, 3 * j:3 * j + 3]
        for i in range(1, len(r)):
            n = np.linalg.norm(r[i])
            if n > 1e-9:
                alt = [r[i] * (1 - 2 * math.pi * k / n) for k in (-1, 1)]
                cands = [r[i]] + alt
                r[i] = min(cands, key=lambda c: np.linalg.norm(c - r[i - 1]))
    return q


def end_configuration() -> np.ndarray:
    q = np.zeros(15)
    q[:3] = _log(_rot("z", -math.pi / 2) @ _rot("x", -math.pi / 2))
    return q


# ------------------------------------------------------------------------------------------------------
class ArmProblem:
    """The section-3.1 problem on a time grid: B-spline of rotation vectors, constraint evaluation."""

    def __init__(self, model, n_ctrl=96, n_samples=401, batch=1, margins=(0.03, 0.003, 0.01), dtype=torch.float64,
                 init_paths=None):
        self.model = model
        self.dtype = dtype
        q_end = torch.tensor(end_configuration(), dtype=dtype)
        self.spline = BSpline(15, n_ctrl, degree=5, t_span=(0.0, T_END), batch_shape=(batch,),
                              start=torch.zeros(15, dtype=dtype), end=q_end, start_zero_derivs=2,
                              end_zero_derivs=2, dtype=dtype)
        self.traj = JointTrajectory(model, self.spline)
        self.set_grid(n_samples)
        self.segs = torch.tensor(hoop_segments(), dtype=dtype)
        self.m_tau, self.m_clear, self.m_self = margins
        if init_paths is None:  # the kinematic path (rigid turn): right topology, large base torque
            tfit = np.linspace(0.0, T_END, 801)
            init_paths = [(tfit, initial_path(tfit))]
        tfit = init_paths[0][0]
        Y = np.stack([init_paths[i % len(init_paths)][1] for i in range(batch)])
        self.spline.fit_(torch.tensor(tfit, dtype=dtype), torch.tensor(Y, dtype=dtype))

    def set_grid(self, n_samples):
        if (n_samples - 1) % 2:
            raise ValueError("n_samples must be odd so that t = 1 s is a sample")
        self.t = torch.linspace(0.0, T_END, n_samples, dtype=self.dtype)
        self.i_via = (n_samples - 1) // 2

    def evaluate(self, t=None):
        """Per sample: q, qd, qdd, tau, joint centres, ee, obstacle and pair distances."""
        t = self.t if t is None else t
        q, qd, qdd = self.traj(t)
        tau = tc.inverse_dynamics(self.model, q, qd, qdd)
        P, ee = arm_points(self.model, q)
        dobs = segment_distance(P[..., 1:, :], self.segs[:, 0], self.segs[:, 1])  # joints 2..5
        dself = pair_distances(P)
        return dict(q=q, qd=qd, qdd=qdd, tau=tau, P=P, ee=ee, dobs=dobs, dself=dself)

    def fun(self):
        """(cost, constraints) for :mod:`torch_cmtm.optim`: each g scaled by its limit, feasible iff <= 0;
        limits tightened by the margins so the true ones hold strictly and between samples."""
        e = self.evaluate()
        B = e["q"].shape[0]
        target = torch.tensor(TARGETS[1][1], dtype=self.dtype)
        via = (e["ee"][:, self.i_via] - target).norm(dim=-1, keepdim=True)
        tau = e["tau"]
        g = {
            "via": via / (0.5 * VIA_TOL) - 1.0,
            "tau_base": tau[..., :3].abs().reshape(B, -1) / (TAU_BASE * (1 - self.m_tau)) - 1.0,
            "tau_joints": tau[..., 3:].abs().reshape(B, -1) / (TAU_OTHER * (1 - self.m_tau)) - 1.0,
            "obstacle": 1.0 - e["dobs"].reshape(B, -1) / (CLEARANCE * (1 + self.m_clear)),
            "self": 1.0 - e["dself"].reshape(B, -1) / (SELF_DIST * (1 + self.m_self)),
        }
        cost = 1e-4 * e["qdd"].square().mean((-1, -2))
        return cost, g


def constraint_report(model, t, q, qd, qdd, tau=None):
    """Worst value of every constraint against its limit, recomputed from samples (numpy in, dict out)."""
    dt = torch.float64
    q, qd, qdd = (torch.as_tensor(x, dtype=dt) for x in (q, qd, qdd))
    if tau is None:
        tau = tc.inverse_dynamics(model, q, qd, qdd)
    tau = torch.as_tensor(tau, dtype=dt)
    P, ee = arm_points(model, q)
    segs = torch.tensor(hoop_segments(), dtype=dt)
    dobs = segment_distance(P[..., 1:, :], segs[:, 0], segs[:, 1])
    dself = pair_distances(P)
    t = np.asarray(t)
    rows = {}
    for (tk, target) in TARGETS:
        i = int(np.argmin(np.abs(t - tk)))
        rows[f"ee error at t={tk:g} s [m]"] = (float((ee[i] - torch.tensor(target, dtype=dt)).norm()), VIA_TOL, "<=")
    rows["max |tau| base joint [Nm]"] = (float(tau[:, :3].abs().max()), TAU_BASE, "<")
    rows["max |tau| joints 2-5 [Nm]"] = (float(tau[:, 3:].abs().max()), TAU_OTHER, "<")
    rows["min joint-obstacle distance [m]"] = (float(dobs.min()), CLEARANCE, ">=")
    rows["min joint-joint distance [m]"] = (float(dself.min()), SELF_DIST, ">=")
    rows["|qd| at t=2 s [rad/s]"] = (float(torch.as_tensor(qd)[-1].abs().max()), 1e-9, "<=")
    rows["|qdd| at t=2 s [rad/s^2]"] = (float(torch.as_tensor(qdd)[-1].abs().max()), 1e-9, "<=")
    ok = {}
    for k, (v, lim, op) in rows.items():
        ok[k] = (v < lim) if op == "<" else (v <= lim) if op == "<=" else (v >= lim)
    return rows, ok


def print_table(rows, ok):
    print(f"{'constraint':38s} {'worst':>12s}   {'limit':>10s}  ok")
    for k, (v, lim, op) in rows.items():
        print(f"{k:38s} {v:12.6g} {op:>2s} {lim:10.4g}  {'yes' if ok[k] else 'NO'}")


# ------------------------------------------------------------------------------------------------------
# validation in MuJoCo: replay the torques open loop
def mujoco_replay(problem: ArmProblem, b: int, dt: float = 2e-4):
    """Integrate MuJoCo (RK4, no contacts) from the same initial state under the optimised torques
    (evaluated by torch_cmtm at each step's midpoint); returns times, ee deviation (m) along the path."""
    import mujoco
    mj = mujoco.MjModel.from_xml_path(MJCF_PATH)
    mj.opt.timestep = dt
    mj.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
    mj.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT | mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    mj.opt.gravity[:] = 0
    d = mujoco.MjData(mj)
    n = int(round(T_END / dt))
    tm = torch.tensor((np.arange(n) + 0.5) * dt, dtype=problem.dtype)
    with torch.no_grad():
        q, qd, qdd = problem.traj(tm)
        tau = tc.inverse_dynamics(problem.model, q[b], qd[b], qdd[b]).numpy()
        tk = torch.tensor(np.arange(n + 1) * dt, dtype=problem.dtype).clamp(max=T_END)
        _, ee_ref = arm_points(problem.model, problem.traj(tk)[0][b])
    ee_ref = ee_ref.numpy()
    site = mj.site("ee").id
    mujoco.mj_forward(mj, d)
    dev = np.zeros(n + 1)
    dev[0] = np.linalg.norm(d.site_xpos[site] - ee_ref[0])
    for k in range(n):
        d.qfrc_applied[:] = tau[k]
        mujoco.mj_step(mj, d)
        dev[k + 1] = np.linalg.norm(d.site_xpos[site] - ee_ref[k + 1])
    return np.arange(n + 1) * dt, dev


def mujoco_inverse(t, q, qd, qdd):
    """Joint torques by MuJoCo's mj_inverse at each sample (ball joints: qpos quaternions)."""
    import mujoco
    mj = mujoco.MjModel.from_xml_path(MJCF_PATH)
    mj.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT | mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    mj.opt.gravity[:] = 0
    d = mujoco.MjData(mj)
    quats = so3.rotvec_to_quat(torch.as_tensor(q).reshape(-1, 5, 3)).numpy().reshape(len(t), 20)
    out = np.zeros((len(t), 15))
    for i in range(len(t)):
        d.qpos[:] = quats[i]
        d.qvel[:] = qd[i]
        d.qacc[:] = qdd[i]
        mujoco.mj_inverse(mj, d)
        out[i] = d.qfrc_inverse
    return out


# ------------------------------------------------------------------------------------------------------
def fd_gradient_timing(problem: ArmProblem, eps=1e-6):
    """Time one gradient of the penalised objective by autograd and by central finite differences."""
    params = [problem.spline.free]

    def merit():
        c, g = problem.fun()
        return (c + sum(torch.relu(v).square().sum(-1) for v in g.values())).sum()

    t0 = time.perf_counter()
    problem.spline.free.grad = None
    merit().backward()
    g_ad = problem.spline.free.grad.clone()
    t_ad = time.perf_counter() - t0
    x = problem.spline.free
    g_fd = torch.zeros_like(x)
    t0 = time.perf_counter()
    with torch.no_grad():
        flat, gflat = x.view(-1), g_fd.view(-1)
        for i in range(flat.numel()):
            old = float(flat[i])
            flat[i] = old + eps
            fp = float(merit())
            flat[i] = old - eps
            fm = float(merit())
            flat[i] = old
            gflat[i] = (fp - fm) / (2 * eps)
    t_fd = time.perf_counter() - t0
    rel = float((g_fd - g_ad).norm() / g_ad.norm().clamp(min=1e-300))
    return t_ad, t_fd, rel, flat.numel()


def save_figures(fig_dir, t, q, tau, model, P_all, ee_all):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    os.makedirs(fig_dir, exist_ok=True)
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for k, nm in enumerate("xyz"):
        ax.plot(t, tau[:, k], label=f"tau_1{nm}")
    for s in (-TAU_BASE, TAU_BASE):
        ax.axhline(s, color="k", ls="--", lw=0.8)
    ax.set_xlabel("t [s]"); ax.set_ylabel("base joint torque [Nm]"); ax.legend(); ax.grid(alpha=0.3)
    ax.set_title("Base spherical joint torque (cf. Fig. 3)")
    fig.tight_layout(); fig.savefig(os.path.join(fig_dir, "base_torque.png"), dpi=120); plt.close(fig)

    segs = hoop_segments()
    times = np.linspace(0, T_END, 9)
    fig = plt.figure(figsize=(12, 6))
    for n, tk in enumerate(times):
        i = int(np.argmin(np.abs(t - tk)))
        ax = fig.add_subplot(2, 5, n + 1, projection="3d")
        for s in segs:
            ax.plot(*s.T, color="0.6", lw=3)
        pts = np.vstack([P_all[i], ee_all[i][None]])
        ax.plot(*pts.T, "-o", color="C3", ms=3, lw=2)
        ax.set_xlim(-0.3, 1); ax.set_ylim(-0.3, 1); ax.set_zlim(-0.3, 1)
        ax.set_title(f"t = {t[i]:.2f} s", fontsize=8); ax.set_xticks([]); ax.set_yticks([]); ax.set_zticks([])
    fig.suptitle("Snapshots among the hoops (cf. Fig. 2)")
    fig.tight_layout(); fig.savefig(os.path.join(fig_dir, "snapshots.png"), dpi=110); plt.close(fig)


# ------------------------------------------------------------------------------------------------------
def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=None, help="save t, q, qd, qdd, tau (401 samples) to this .npz")
    ap.add_argument("--fig-dir", default=None, help="save figures here")
    ap.add_argument("--method", choices=("penalty", "al"), default="penalty")
    ap.add_argument("--growth", type=float, default=10.0, help="penalty (rho) growth factor per outer iteration")
    ap.add_argument("--iters", type=int, default=200, help="L-BFGS iterations per outer iteration")
    ap.add_argument("--outer", type=int, default=25, help="max outer (penalty update) iterations")
    ap.add_argument("--starts", type=int, default=1, help="starts solved as one batch")
    ap.add_argument("--samples", type=int, default=401, help="time samples used by the optimiser (odd)")
    ap.add_argument("--n-ctrl", type=int, default=96)
    ap.add_argument("--init-cache", default=None, help="cache the initial trajectories as PREFIX.<i>.npz")
    ap.add_argument("--quick", action="store_true", help="short run for tests")
    ap.add_argument("--fd-gradient", action="store_true", help="time an FD gradient against autograd")
    ap.add_argument("--no-mujoco", action="store_true")
    ap.add_argument("--gradient-mode", choices=("analytic", "autograd"), default="analytic",
                    help="torch_cmtm's analytic backward (default) or the autograd twin")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    if args.quick:  # a short run for the tests: one start, coarse grid, few iterations
        args.starts, args.samples, args.outer, args.iters = 1, 201, min(args.outer, 5), min(args.iters, 60)

    model = build_model()
    grad_mode = check_gradient_backend(model, args.gradient_mode)
    print(f"gradients: {grad_mode}")
    paths = []
    for i in range(args.starts):
        cache = None if args.init_cache is None else f"{args.init_cache}.{i}.npz"
        if cache and os.path.exists(cache):
            z = np.load(cache)
            paths.append((z["t"], z["q"]))
            continue
        t_i = time.perf_counter()
        tt, qq, _ = zero_momentum_path(model, seed=args.seed + 100 * i, verbose=True,
                                       trials=1 if args.quick else 6, loop_iters=60 if args.quick else 150)
        print(f"initial trajectory {i}: {time.perf_counter() - t_i:.1f} s")
        paths.append((tt, qq))
        if cache:
            np.savez(cache, t=tt, q=qq)
    prob = ArmProblem(model, n_ctrl=args.n_ctrl, n_samples=args.samples, batch=args.starts, init_paths=paths)
    with torch.no_grad():
        _, g0 = prob.fun()
    print("initial worst scaled violations:", {k: round(float(v.max()), 3) for k, v in g0.items()})

    t0 = time.perf_counter()
    solver = penalty_method if args.method == "penalty" else augmented_lagrangian
    w0 = dict(via=1e2, tau_base=1e-2, tau_joints=1.0, obstacle=1e4, self=1e4)
    kw = dict(weight0=w0) if args.method == "penalty" else dict(rho0=w0)
    kw["growth"] = args.growth
    def show(it, rec):
        if args.no_progress:
            print(f"  outer {it}: t {rec['time']:.0f} s, worst " +
                  ", ".join(f"{k} {float(v.min()):.3g}" for k, v in rec["violations"].items()), flush=True)

    res = solver(prob.fun, [prob.spline.free], batch_shape=(args.starts,), tol=1e-3, max_outer=args.outer,
                 inner_iters=args.iters, progress=not args.no_progress, callback=show, **kw)
    solve_time = time.perf_counter() - t0
    print(f"solve: {solve_time:.1f} s, {res.n_outer} outer iterations, {res.n_evals} evaluations, "
          f"converged {res.converged.tolist()}, worst scaled violation {res.violation.tolist()}")
    best = int(torch.argmin(torch.where(res.converged, res.cost, res.cost + 1e6 + res.violation)))

    t_out = torch.linspace(0.0, T_END, 401, dtype=prob.dtype)
    with torch.no_grad():
        q, qd, qdd = (x[best].numpy() for x in prob.traj(t_out))
        tau = tc.inverse_dynamics(model, *(torch.tensor(x) for x in (q, qd, qdd))).numpy()
        P_all, ee_all = (x.numpy() for x in arm_points(model, torch.tensor(q)))
    rows, ok = constraint_report(model, t_out.numpy(), q, qd, qdd, tau)
    print(f"\nstart {best} on 401 samples:")
    print_table(rows, ok)
    print(f"solve time {solve_time:.1f} s; all constraints met: {all(ok.values())}")
    if args.out:
        np.savez(args.out, t=t_out.numpy(), q=q, qd=qd, qdd=qdd, tau=tau, solve_time=solve_time,
                 n_outer=res.n_outer, feasible=all(ok.values()))
        print(f"saved {args.out}")
    if args.fig_dir:
        save_figures(args.fig_dir, t_out.numpy(), q, tau, model, P_all, ee_all)
        print(f"figures in {args.fig_dir}")
    if not args.no_mujoco and os.path.exists(MJCF_PATH):
        tm, dev = mujoco_replay(prob, best)
        tau_mj = mujoco_inverse(t_out.numpy(), q, qd, qdd)
        print(f"MuJoCo mj_inverse vs torch_cmtm torques: max |diff| {np.abs(tau_mj - tau).max():.2e} Nm")
        for tk in (0.5, 1.0, 1.5, 2.0):
            print(f"MuJoCo open-loop replay (RK4, dt 2e-4): ee deviation at t={tk:.1f} s: "
                  f"{dev[int(round(tk / (tm[1] - tm[0])))]:.2e} m")
    if args.fd_gradient:
        prob.set_grid(args.samples)
        t_ad, t_fd, rel, n = fd_gradient_timing(prob)
        print(f"gradient over {n} parameters: autograd {t_ad * 1e3:.1f} ms, central FD {t_fd:.2f} s "
              f"({t_fd / t_ad:.0f}x), relative difference {rel:.2e}")
    return 0 if all(ok.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
