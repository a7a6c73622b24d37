#!/usr/bin/env python
"""Learning from demonstration with the robot's dynamics in the loss (Franka Panda, example-robot-data).

The demonstrations ignore the robot's dynamics, as human or kinematic-planner demonstrations do: each is
a minimum-jerk straight-line reach of the hand (``panda_hand_tcp``, orientation held) from the ready pose
to a target, completed in ``--reach-time`` (0.5 s) and then held, turned into a joint trajectory by
damped-least-squares IK through :func:`torch_cmtm.link_jacobian` (batched over all demonstrations) and
fitted by the policy's own B-spline. They were recorded in an empty cell: the cell the policy works in
holds a sphere obstacle, and many straight reaches pass through it. They are too fast for the Panda on
part of the workspace: far reaches exceed the URDF torque limits (87 Nm joints 1-4, 12 Nm joints 5-7) and
most exceed the velocity limits (2.175 / 2.61 rad/s).

A policy ``torch.nn.Module`` maps the task (target position) to the control points of a degree-5 B-spline
of the seven joints over a fixed window of ``--duration`` (2 s): start at rest in the ready pose, end at
rest. It is trained with Adam in mini-batches from a ``DataLoader``: a shared pre-training on imitation,
then two branches from the same weights and the same batches:

* ``imitation``: mean squared joint distance to the demonstration over the window;
* ``dynamics``: the same plus feasibility penalties from :mod:`torch_cmtm.costs` whose weight grows over
  the epochs, evaluated for the whole mini-batch and every time sample in one
  :class:`~torch_cmtm.costs.Context` (one ``inverse_dynamics`` call on ``(batch, T, 7)``, one forward
  kinematics): torque limits (``TorqueLimit``, inverse dynamics, Eq. 36), velocity and position limits,
  clearance between the arm's collision spheres and the obstacle (``ObstacleDistance``), and reaching the
  target at the end (``ViaPoint``, forward kinematics, Eq. 10); and a small ``Smoothness`` cost (mean
  squared joint acceleration). Gradients come from the library's analytic backward. The limits are
  tightened by margins inside the loss, and the loss samples each trajectory about three times per knot
  interval of the spline: sampled more coarsely, the policy learns to hide torque peaks between samples.

On the held-out tasks both policies are compared (fraction that violates a torque limit or collides,
worst violations, target error, distance to the demonstration), figures are written (training curves,
one held-out task's torques against the limits) and ``--out lfd.npz`` saves the held-out trajectories.
Collisions are judged against the capsules themselves, not the spheres the loss uses.

    python examples/learn_from_demonstration.py --out lfd.npz --fig-dir figs

The arm's collision shapes are spheres filling the capsules of example-robot-data's
``panda_collision.urdf`` (see ``panda_scene.py``), the ``(link, offset, radius)`` form that
``ObstacleDistance`` takes today.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, TensorDataset

import torch_cmtm as tc
from torch_cmtm import costs, so3
from torch_cmtm.trajectory import BSpline

import panda_scene as ps

EE_LINK = "panda_hand_tcp"
OBSTACLE_CENTER = (0.5, 0.0, 0.3)   # m, world frame
OBSTACLE_RADIUS = 0.1                # m
# target region: cylindrical coordinates about the base axis
TARGET_R = (0.35, 0.8)
TARGET_AZIMUTH = (-0.9, 0.9)
TARGET_Z = (0.05, 0.5)
TARGET_CLEARANCE = 0.08              # targets keep this much more than the radius from the obstacle centre
N_CTRL, DEGREE = 40, 5               # policy spline: 3 start points fixed (rest at Q_HOME), 3 end points tied
# feasibility inside the loss: limits tightened by margins so that held-out tasks meet the true ones
TAU_MARGIN, VEL_MARGIN = 0.10, 0.08  # fraction of the limit
CLEARANCE_MARGIN = 0.06              # m between collision spheres and the obstacle
REACH_TOL = 0.003                    # m at the end of the window
# residuals scaled to be dimensionless, 1 = 1 % of a torque or velocity limit, 0.01 rad, 1 cm (5 mm for
# the reach); the penalty weight grows geometrically from DYN_WEIGHT[0] to DYN_WEIGHT[1] over the first
# RAMP of the epochs
SCALES = dict(tau=0.01, vel=0.01, pos=0.01, clear=0.01, reach=0.0025)
DYN_WEIGHT = (1e-4, 100.0)
W_SMOOTH = 1e-3                      # Smoothness (mean squared joint acceleration) in the dynamics branch
RAMP = 0.5


# ------------------------------------------------------------------------------------------------------
# demonstrations
def min_jerk(s: torch.Tensor) -> torch.Tensor:
    """Minimum-jerk phase ``10 s^3 - 15 s^4 + 6 s^5`` for ``s`` in [0, 1] (clamped outside)."""
    s = s.clamp(0.0, 1.0)
    return s ** 3 * (10 - 15 * s + 6 * s * s)


def ik_track(model: tc.Model, link: str, p_path: torch.Tensor, R_goal: torch.Tensor, q0: torch.Tensor,
             iters: int = 5, damping: float = 1e-2, posture_gain: float = 0.1, max_step: float = 0.2):
    """Joint trajectories ``q (N, T, nq)`` whose ``link`` follows ``p_path (N, T, 3)`` with the fixed
    orientation ``R_goal``: damped least squares on the geometric Jacobian (:func:`torch_cmtm.link_jacobian`,
    world-aligned), the null space pulled towards ``q0``, warm-started sample to sample, batched over N.
    Returns ``q`` and the pose error per sample ``(N, T)`` (position m + orientation rad)."""
    N, T, _ = p_path.shape
    li = model.link(link)
    eye6 = torch.eye(6, dtype=q0.dtype)
    eye = torch.eye(model.nv, dtype=q0.dtype)
    q = q0.expand(N, model.nq).clone()
    out, err = [], []
    lo, hi = model.lower, model.upper
    for k in range(T):
        for _ in range(iters):
            fk = tc.forward_kinematics(model, q)
            e = torch.cat((p_path[:, k] - fk.p[:, li], so3.log(R_goal @ fk.R[:, li].transpose(-1, -2))), -1)
            J = tc.link_jacobian(model, q, link, frame="world")
            Jp = J.transpose(-1, -2) @ torch.linalg.inv(J @ J.transpose(-1, -2) + damping ** 2 * eye6)
            dq = (Jp @ e[..., None])[..., 0] + ((eye - Jp @ J) @ (posture_gain * (q0 - q))[..., None])[..., 0]
            dq = dq * (max_step / dq.norm(dim=-1, keepdim=True).clamp(min=max_step))
            q = torch.minimum(torch.maximum(q + dq, lo), hi)
        fk = tc.forward_kinematics(model, q)
        e = torch.cat((p_path[:, k] - fk.p[:, li], so3.log(R_goal @ fk.R[:, li].transpose(-1, -2))), -1)
        out.append(q.clone())
        err.append(e[:, :3].norm(dim=-1) + e[:, 3:].norm(dim=-1))
    return torch.stack(out, 1), torch.stack(err, 1)


class ControlPointSpline:
    """The policy's trajectory family: a clamped degree-5 B-spline over ``[0, duration]``
    (:class:`torch_cmtm.trajectory.BSpline` gives the basis) whose first three control points are the
    start pose (rest: zero velocity and acceleration at t = 0) and whose last three are one free end pose
    (rest at the end). ``free`` control points ``(B, n_ctrl - 5, nq)``: the interior ones, then the end."""

    def __init__(self, q_start: torch.Tensor, duration: float, n_ctrl: int = N_CTRL, degree: int = DEGREE):
        self.q_start = q_start
        self.nq = q_start.shape[-1]
        self.n_ctrl, self.degree, self.duration = n_ctrl, degree, float(duration)
        self.n_free = n_ctrl - 5
        self._spline = BSpline(self.nq, n_ctrl, degree=degree, t_span=(0.0, self.duration),
                               dtype=q_start.dtype).to(q_start.device)

    def control_points(self, free: torch.Tensor) -> torch.Tensor:
        """All control points ``(B, n_ctrl, nq)``."""
        B = free.shape[:-2]
        start = self.q_start.expand(*B, 3, self.nq)
        end = free[..., -1:, :].expand(*B, 3, self.nq)
        return torch.cat((start, free[..., :-1, :], end), -2)

    def __call__(self, free: torch.Tensor, t: torch.Tensor):
        """``(q, qd, qdd)`` at times ``t (T,)``, each ``(B, T, nq)``."""
        C = self.control_points(free)
        return tuple(Bk @ C for Bk in self._spline.basis(t.to(free), 2))

    def fit(self, t: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """Least-squares ``free`` control points for samples ``q (N, T, nq)`` at times ``t``."""
        N0 = self._spline.basis(t.to(q), 0)[0]
        A = torch.cat((N0[:, 3:-3], N0[:, -3:].sum(1, keepdim=True)), 1)
        rhs = q - N0[:, :3].sum(1, keepdim=True) * self.q_start
        return torch.linalg.lstsq(A.expand(q.shape[0], *A.shape), rhs).solution.contiguous()


def sample_targets(n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` targets (n, 3) in the region (cylindrical box about the base axis), outside the obstacle."""
    out = []
    c = np.asarray(OBSTACLE_CENTER)
    while len(out) < n:
        r, az, z = rng.uniform(*TARGET_R), rng.uniform(*TARGET_AZIMUTH), rng.uniform(*TARGET_Z)
        p = np.array([r * math.cos(az), r * math.sin(az), z])
        if np.linalg.norm(p - c) > OBSTACLE_RADIUS + TARGET_CLEARANCE:
            out.append(p)
    return np.array(out)


def make_demonstrations(model: tc.Model, n: int, spline: ControlPointSpline, reach_time: float, seed: int,
                        n_samples: int = 151, ik_tol: float = 1e-3):
    """``n`` demonstrations: targets (n, 3), free control points (n, n_free, nq) of their B-spline fits, the
    worst IK pose error and the worst fit error (rad). Targets whose straight reach the IK cannot follow
    to ``ik_tol`` (out of reach with the hand pointing down, or through a singularity) are redrawn."""
    rng = np.random.default_rng(seed)
    q_home = spline.q_start
    fk0 = tc.forward_kinematics(model, q_home)
    li = model.link(EE_LINK)
    p0, R0 = fk0.p[li], fk0.R[li]
    t = torch.linspace(0.0, spline.duration, n_samples, dtype=q_home.dtype)
    s = min_jerk(t / reach_time)
    targets, qs, errs = [], [], []
    while sum(len(x) for x in targets) < n:
        tg = torch.as_tensor(sample_targets(2 * n, rng), dtype=q_home.dtype)
        path = p0 + (tg[:, None, :] - p0) * s[None, :, None]
        q, err = ik_track(model, EE_LINK, path, R0, q_home)
        ok = err.amax(1) < ik_tol
        targets.append(tg[ok]); qs.append(q[ok]); errs.append(err[ok])
    targets = torch.cat(targets)[:n]
    q = torch.cat(qs)[:n]
    ik_err = float(torch.cat(errs)[:n].max())
    free = spline.fit(t, q)
    fit_err = float((spline(free, t)[0] - q).abs().max())
    return targets, free, ik_err, fit_err


# ------------------------------------------------------------------------------------------------------
# policy and loss
class ReachPolicy(nn.Module):
    """Task parameters (target position, 3) -> free B-spline control points ``(n_free, nq)``: an MLP on
    the normalised target whose output is added to ``q_home`` (the initial policy rests at home)."""

    def __init__(self, n_free: int, nq: int, q_home: torch.Tensor, center, scale, hidden: int = 256):
        super().__init__()
        self.n_free, self.nq = n_free, nq
        dt = q_home.dtype
        self.register_buffer("q_home", q_home.clone())
        self.register_buffer("center", torch.as_tensor(center, dtype=dt))
        self.register_buffer("scale", torch.as_tensor(scale, dtype=dt))
        self.net = nn.Sequential(nn.Linear(3, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(),
                                 nn.Linear(hidden, hidden), nn.SiLU(), nn.Linear(hidden, n_free * nq)).to(dt)
        with torch.no_grad():
            self.net[-1].weight.mul_(0.1)
            self.net[-1].bias.zero_()

    def forward(self, target: torch.Tensor) -> torch.Tensor:
        """``(B, 3)`` targets -> ``(B, n_free, nq)`` free control points."""
        x = (target - self.center) / self.scale
        return self.q_home + self.net(x).reshape(*target.shape[:-1], self.n_free, self.nq)


class FeasibilityLoss:
    """Weighted squared violations of the Panda's limits and of the task, from :mod:`torch_cmtm.costs`,
    for a mini-batch of trajectories ``(B, T, nq)`` evaluated in one :class:`~torch_cmtm.costs.Context`.

    ``__call__`` returns the per-trajectory penalty (B,), the smoothness cost (B,) (``Smoothness``, mean
    squared joint acceleration times ``W_SMOOTH``) and the dimensionless residual groups."""

    def __init__(self, model: tc.Model, spheres, obstacle: costs.Obstacle):
        self.model = model
        self.torque = costs.TorqueLimit(model, model.effort_limit * (1 - TAU_MARGIN))
        self.velocity = costs.JointVelocityLimit(model, model.velocity_limit * (1 - VEL_MARGIN))
        self.position = costs.JointPositionLimit(model)
        self.clearance = costs.ObstacleDistance(model, spheres, [obstacle], margin=CLEARANCE_MARGIN)
        self.smooth = costs.Smoothness(2, W_SMOOTH)

    def residuals(self, ctx: costs.Context, targets: torch.Tensor):
        """Dimensionless residual groups ``name -> (B, m)``, feasible iff <= 0."""
        B, T = ctx.q.shape[0], ctx.T
        reach = costs.ViaPoint(self.model, EE_LINK, None, -1, targets, tol=REACH_TOL)

        def per_limit(term, scale):  # (|x| - limit) / limit / scale: (B, T * k)
            g = term.residual(ctx).reshape(B, T, -1)
            return (g / (term.limit.to(g) * scale)).reshape(B, -1)
        return {"tau": per_limit(self.torque, SCALES["tau"]), "vel": per_limit(self.velocity, SCALES["vel"]),
                "pos": self.position.residual(ctx) / SCALES["pos"],
                "clear": self.clearance.residual(ctx) / SCALES["clear"],
                "reach": reach.residual(ctx) / SCALES["reach"]}

    def __call__(self, q, qd, qdd, targets):
        ctx = costs.Context(self.model, q, qd, qdd)
        g = self.residuals(ctx, targets)
        pen = sum(torch.relu(v).square().sum(-1) for v in g.values())
        return pen, self.smooth.penalty(ctx), g


def train(policy: ReachPolicy, spline: ControlPointSpline, loader: DataLoader, t_train: torch.Tensor,
          feas: FeasibilityLoss, dyn_weight=None, epochs: int = 200, lr: float = 3e-3, ramp: float = RAMP,
          log=print, name: str = ""):
    """Adam on ``imitation + smoothness + w * feasibility``, ``w`` growing geometrically from
    ``dyn_weight[0]`` to ``dyn_weight[1]`` over the first ``ramp`` of the epochs (a penalty continuation),
    lr cosine-annealed to lr/20. ``dyn_weight=None``: imitation alone (the feasibility is still evaluated,
    without gradient, for the training curves). Returns the per-epoch history (means over the epoch's
    batches)."""
    opt = torch.optim.Adam(policy.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, epochs, eta_min=lr / 20)
    hist = {k: [] for k in ("imitation", "feasibility", "smoothness", "tau", "vel", "clear", "reach", "weight",
                            "time")}
    t_start = time.perf_counter()
    n_ramp = max(1, int(ramp * epochs))
    for ep in range(epochs):
        w = 0.0 if dyn_weight is None else \
            dyn_weight[0] * (dyn_weight[1] / dyn_weight[0]) ** min(1.0, ep / n_ramp)
        sums = {k: 0.0 for k in hist if k not in ("time", "weight")}
        nb = 0
        for targets, demo_free in loader:
            q, qd, qdd = spline(policy(targets), t_train)
            q_demo = spline(demo_free, t_train)[0]
            imit = (q - q_demo).square().mean((1, 2))
            loss = imit.mean()
            if w > 0:
                pen, smooth, g = feas(q, qd, qdd, targets)
                loss = loss + smooth.mean() + w * pen.mean()
            else:
                with torch.no_grad():
                    pen, smooth, g = feas(q.detach(), qd.detach(), qdd.detach(), targets)
            opt.zero_grad()
            loss.backward()
            opt.step()
            nb += 1
            sums["imitation"] += float(imit.detach().mean())
            sums["feasibility"] += float(pen.detach().mean())
            sums["smoothness"] += float(smooth.detach().mean())
            for k in ("tau", "vel", "clear", "reach"):
                if k in g:
                    sums[k] += float(torch.relu(g[k].detach()).amax(-1).mean())
        sched.step()
        for k in sums:
            hist[k].append(sums[k] / nb)
        hist["weight"].append(w)
        hist["time"].append(time.perf_counter() - t_start)
        if log is not None and (ep % max(1, epochs // 10) == 0 or ep == epochs - 1):
            log(f"  [{name}] epoch {ep + 1:4d}/{epochs}: imitation {hist['imitation'][-1]:.3e} rad^2, "
                f"feasibility {hist['feasibility'][-1]:.3e}, {hist['time'][-1]:.0f} s")
    return hist


# ------------------------------------------------------------------------------------------------------
# evaluation
def capsule_clearance(model: tc.Model, q: torch.Tensor, center, radius) -> torch.Tensor:
    """Smallest signed distance (N,) between the arm's collision capsules (``panda_collision.urdf``,
    except the base) and the sphere obstacle over the samples of ``q (N, T, nq)``."""
    caps = [c for c in ps.collision_capsules() if c[0] != "panda_link0"]
    fk = tc.forward_kinematics(model, q)
    idx = [model.link(c[0]) for c in caps]
    R, p = fk.R[..., idx, :, :], fk.p[..., idx, :]
    kw = dict(dtype=q.dtype, device=q.device)
    a = torch.as_tensor(np.stack([c[1] for c in caps]), **kw)
    b = torch.as_tensor(np.stack([c[2] for c in caps]), **kw)
    r = torch.as_tensor([c[3] for c in caps], **kw)
    A = p + (R @ a[..., None])[..., 0]
    Bp = p + (R @ b[..., None])[..., 0]
    c = torch.as_tensor(center, **kw)
    d = Bp - A
    s = (((c - A) * d).sum(-1) / (d * d).sum(-1)).clamp(0.0, 1.0)
    dist = (c - A - s[..., None] * d).norm(dim=-1) - r - radius
    return dist.amin(-1).amin(-1)


@torch.no_grad()
def evaluate(model: tc.Model, q, qd, qdd, targets, q_demo) -> dict:
    """Per-trajectory measures (numpy arrays over N): worst torque and velocity as fractions of the
    limits, capsule clearance (m), target error at the end (m), RMS joint distance to the demonstration
    (rad) and the largest hand-path distance to it (m)."""
    tau = tc.inverse_dynamics(model, q, qd, qdd)
    li = model.link(EE_LINK)
    p_end = tc.forward_kinematics(model, q[:, -1]).p[:, li]
    p = tc.forward_kinematics(model, q).p[..., li, :]
    p_demo = tc.forward_kinematics(model, q_demo).p[..., li, :]
    return dict(
        tau_ratio=(tau.abs() / model.effort_limit).amax((1, 2)).numpy(),
        vel_ratio=(qd.abs() / model.velocity_limit).amax((1, 2)).numpy(),
        pos_violation=torch.relu(torch.maximum(q - model.upper, model.lower - q)).amax((1, 2)).numpy(),
        clearance=capsule_clearance(model, q, OBSTACLE_CENTER, OBSTACLE_RADIUS).numpy(),
        target_error=(p_end - targets).norm(dim=-1).numpy(),
        demo_rms=(q - q_demo).square().mean((1, 2)).sqrt().numpy(),
        demo_path=(p - p_demo).norm(dim=-1).amax(-1).numpy(),
    )


def summary(m: dict) -> dict:
    """The comparison's rows for one policy (or the demonstrations)."""
    over = m["tau_ratio"] > 1.02
    coll = m["clearance"] < 0
    return {
        "torque > limit (any)": float((m["tau_ratio"] > 1.0).mean()),
        "torque > limit + 2 %": float(over.mean()),
        "collides": float(coll.mean()),
        "torque > limit + 2 % or collides": float((over | coll).mean()),
        "worst |tau| / limit": float(m["tau_ratio"].max()),
        "velocity > limit + 2 %": float((m["vel_ratio"] > 1.02).mean()),
        "worst |qd| / limit": float(m["vel_ratio"].max()),
        "worst position-limit excess [rad]": float(m["pos_violation"].max()),
        "smallest clearance [m]": float(m["clearance"].min()),
        "median target error [m]": float(np.median(m["target_error"])),
        "worst target error [m]": float(m["target_error"].max()),
        "median RMS joint distance to demo [rad]": float(np.median(m["demo_rms"])),
        "median max hand distance to demo [m]": float(np.median(m["demo_path"])),
    }


def print_comparison(rows: dict):
    names = list(rows)
    print(f"\n{'held-out tasks':42s}" + "".join(f"{n:>14s}" for n in names))
    for k in rows[names[0]]:
        vals = [rows[n][k] for n in names]
        fmt = "{:14.1%}" if ("limit" in k and "worst" not in k) or k == "collides" or "or collides" in k else "{:14.4g}"
        print(f"{k:42s}" + "".join(fmt.format(v) for v in vals))


# ------------------------------------------------------------------------------------------------------
def save_figures(fig_dir, hist, t, tau, limits, task, names, n_pre):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    os.makedirs(fig_dir, exist_ok=True)
    fig, axs = plt.subplots(1, 3, figsize=(13, 3.6))
    for n in names:
        h = hist[n]
        ep = np.arange(1, len(h["imitation"]) + 1)
        axs[0].semilogy(ep, h["imitation"], label=n)
        axs[1].semilogy(ep, np.maximum(h["feasibility"], 1e-12), label=n)
        axs[2].plot(ep, h["tau"], label=f"{n}: torque")
        axs[2].plot(ep, h["vel"], "--", label=f"{n}: velocity")
    axs[0].set_title("imitation loss (mean sq. joint distance) [rad$^2$]")
    axs[1].set_title("feasibility penalty (training batches)")
    axs[2].set_title("worst excess over the tightened limit [%]")
    for a in axs:
        a.axvline(n_pre + 0.5, color="0.6", ls=":", lw=1)
        a.set_xlabel("epoch (dotted: end of the shared pre-training)"); a.grid(alpha=0.3); a.legend(fontsize=8)
    fig.tight_layout(); fig.savefig(os.path.join(fig_dir, "training_curves.png"), dpi=110); plt.close(fig)

    fig, axs = plt.subplots(2, 4, figsize=(14, 5.5), sharex=True)
    for j in range(7):
        a = axs.flat[j]
        for n in names:
            a.plot(t, tau[n][task, :, j], label=n)
        a.axhline(limits[j], color="k", ls="--", lw=0.8); a.axhline(-limits[j], color="k", ls="--", lw=0.8)
        a.set_title(f"joint {j + 1} torque [Nm]"); a.grid(alpha=0.3)
    axs.flat[7].axis("off")
    axs.flat[0].legend(fontsize=8)
    for a in axs[1]:
        a.set_xlabel("t [s]")
    fig.suptitle(f"held-out task {task}: torques against the URDF limits (dashed)")
    fig.tight_layout(); fig.savefig(os.path.join(fig_dir, "heldout_torques.png"), dpi=110); plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=None, help="save the held-out trajectories to this .npz")
    ap.add_argument("--fig-dir", default=None, help="save the figures here")
    ap.add_argument("--device", default="cpu", help="torch device (e.g. cuda: the pure-torch path)")
    ap.add_argument("--train", type=int, default=300, help="training demonstrations")
    ap.add_argument("--heldout", type=int, default=50, help="held-out tasks")
    ap.add_argument("--pretrain-epochs", type=int, default=150, help="epochs of the shared imitation pre-training")
    ap.add_argument("--epochs", type=int, default=250, help="epochs of each branch after the pre-training")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--lr", type=float, default=3e-3, help="Adam learning rate of the pre-training")
    ap.add_argument("--finetune-lr", type=float, default=1e-3, help="Adam learning rate of the branches")
    ap.add_argument("--dyn-weight", type=float, nargs=2, default=DYN_WEIGHT,
                    help="initial and final weight of the feasibility penalty")
    ap.add_argument("--samples", type=int, default=101, help="time samples per trajectory in the loss")
    ap.add_argument("--eval-samples", type=int, default=201, help="time samples in the evaluation and --out")
    ap.add_argument("--reach-time", type=float, default=0.5, help="duration of the demonstrated reaches [s]")
    ap.add_argument("--duration", type=float, default=2.0, help="trajectory window [s]")
    ap.add_argument("--hidden", type=int, default=256)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--strict", action="store_true", help="exit 1 unless the dynamics policy meets the targets")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    dev = torch.device(args.device)
    D = torch.float64
    t_all, cpu_all = time.perf_counter(), time.process_time()

    model_cpu = ps.load_panda(D)
    q_home = torch.tensor(ps.Q_HOME, dtype=D)
    spline_cpu = ControlPointSpline(q_home, args.duration)
    n = args.train + args.heldout
    t0 = time.perf_counter()
    targets, demo_free, ik_err, fit_err = make_demonstrations(model_cpu, n, spline_cpu, args.reach_time, args.seed)
    print(f"{n} demonstrations ({args.reach_time} s minimum-jerk reaches, held to {args.duration} s) in "
          f"{time.perf_counter() - t0:.1f} s: worst IK error {ik_err:.1e}, worst spline-fit error {fit_err:.1e} rad")

    model = model_cpu.to(device=dev)
    spline = ControlPointSpline(q_home.to(dev), args.duration)
    targets, demo_free = targets.to(dev), demo_free.to(dev)
    tr, ho = slice(0, args.train), slice(args.train, n)
    spheres = ps.link_spheres()
    obstacle = costs.Sphere(OBSTACLE_CENTER, OBSTACLE_RADIUS)
    feas = FeasibilityLoss(model, spheres, obstacle)
    t_train = torch.linspace(0.0, args.duration, args.samples, dtype=D, device=dev)
    t_eval = torch.linspace(0.0, args.duration, args.eval_samples, dtype=D, device=dev)
    lo = torch.tensor([TARGET_R[0] * math.cos(TARGET_AZIMUTH[1]), -TARGET_R[1], TARGET_Z[0]], dtype=D)
    hi = torch.tensor([TARGET_R[1], TARGET_R[1], TARGET_Z[1]], dtype=D)
    center, scale = (lo + hi) / 2, (hi - lo) / 2

    # demonstrations on the held-out tasks: how hard they are
    with torch.no_grad():
        qd_demo = spline(demo_free[ho], t_eval)
    m_demo = evaluate(model, *qd_demo, targets[ho], qd_demo[0])
    print(f"demonstrations ({n - args.train} held-out): {np.mean(m_demo['tau_ratio'] > 1):.0%} exceed a torque limit "
          f"(worst {m_demo['tau_ratio'].max():.2f}x), {np.mean(m_demo['vel_ratio'] > 1):.0%} a velocity limit "
          f"(worst {m_demo['vel_ratio'].max():.2f}x), {np.mean(m_demo['clearance'] < 0):.0%} collide")

    # one network pre-trained on imitation, then two branches from the same weights and the same batches:
    # imitation alone, and imitation + the feasibility penalty with a growing weight
    pre = ReachPolicy(spline.n_free, model.nq, q_home, center, scale, args.hidden).to(dev)
    ds = TensorDataset(targets[tr], demo_free[tr])
    loader = DataLoader(ds, batch_size=args.batch, shuffle=True, generator=torch.Generator().manual_seed(args.seed))
    print(f"pre-training on imitation ({args.pretrain_epochs} epochs, batches of {args.batch})", flush=True)
    hist_pre = train(pre, spline, loader, t_train, feas, None, args.pretrain_epochs, args.lr, name="pre-training")
    policies, hist, results, traj = {}, {}, {}, {}
    for name in ("imitation", "dynamics"):
        pol = ReachPolicy(spline.n_free, model.nq, q_home, center, scale, args.hidden).to(dev)
        pol.load_state_dict(pre.state_dict())
        loader = DataLoader(ds, batch_size=args.batch, shuffle=True,
                            generator=torch.Generator().manual_seed(args.seed + 1))
        print(f"training '{name}' ({args.epochs} epochs)", flush=True)
        h = train(pol, spline, loader, t_train, feas, args.dyn_weight if name == "dynamics" else None,
                  args.epochs, args.finetune_lr, name=name)
        hist[name] = {k: hist_pre[k] + [v + (hist_pre["time"][-1] if k == "time" else 0.0) for v in h[k]]
                      for k in h}
        policies[name] = pol
        with torch.no_grad():
            traj[name] = spline(pol(targets[ho]), t_eval)
        results[name] = evaluate(model, *traj[name], targets[ho], qd_demo[0])
        with torch.no_grad():
            q_tr = spline(pol(targets[tr]), t_eval)
            m_tr = summary(evaluate(model, *q_tr, targets[tr], spline(demo_free[tr], t_eval)[0]))
        print(f"  [{name}] on its training tasks: torque > limit + 2 % {m_tr['torque > limit + 2 %']:.0%}, "
              f"worst {m_tr['worst |tau| / limit']:.3f}x; velocity {m_tr['worst |qd| / limit']:.3f}x; "
              f"collides {m_tr['collides']:.0%}; median target error {m_tr['median target error [m]'] * 1e3:.1f} mm")
    rows = {"demonstration": summary(m_demo)}
    rows.update({k: summary(v) for k, v in results.items()})
    print_comparison(rows)
    train_time = hist_pre["time"][-1] + sum(h["time"][-1] - hist_pre["time"][-1] for h in hist.values())
    total, total_cpu = time.perf_counter() - t_all, time.process_time() - cpu_all
    print(f"\ntraining time {train_time:.0f} s (pre-training {hist_pre['time'][-1]:.0f} s, then " +
          ", ".join(f"{k} {h['time'][-1] - hist_pre['time'][-1]:.0f} s" for k, h in hist.items()) +
          f"); total run {total:.0f} s wall, {total_cpu:.0f} s CPU")
    r = rows["dynamics"]
    ok = (r["torque > limit + 2 %"] == 0.0 and r["median target error [m]"] < 0.02)
    print(f"targets (dynamics: no torque excess > 2 %, median target error < 2 cm): {'MET' if ok else 'NOT MET'}; "
          f"imitation alone exceeds a torque limit by > 2 % on {rows['imitation']['torque > limit + 2 %']:.0%}")

    to_np = lambda x: x.detach().cpu().numpy()  # noqa: E731
    if args.out:
        out = dict(robot=ps.PANDA_URDF, ee_link=EE_LINK, t=to_np(t_eval), targets=to_np(targets[ho]),
                   obstacle_centers=np.asarray([OBSTACLE_CENTER]), obstacle_radii=np.asarray([OBSTACLE_RADIUS]),
                   q_demo=to_np(qd_demo[0]), qd_demo=to_np(qd_demo[1]), qdd_demo=to_np(qd_demo[2]),
                   locked_joints=np.asarray(ps.FINGER_JOINTS), q_home=np.asarray(ps.Q_HOME),
                   train_time=train_time, total_time=total, total_cpu_time=total_cpu)
        for name, (q, qd, qdd) in traj.items():
            out[f"q_{name}"], out[f"qd_{name}"], out[f"qdd_{name}"] = to_np(q), to_np(qd), to_np(qdd)
        for name, h in hist.items():
            for k, v in h.items():
                out[f"history_{name}_{k}"] = np.asarray(v)
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        np.savez(args.out, **out)
        print(f"saved {args.out}")
    if args.fig_dir:
        tau = {k: to_np(tc.inverse_dynamics(model, *v)) for k, v in traj.items()}
        task = int(np.argmax(results["imitation"]["tau_ratio"]))
        save_figures(args.fig_dir, hist, to_np(t_eval), tau, to_np(model.effort_limit), task, list(traj),
                     args.pretrain_epochs)
        print(f"figures in {args.fig_dir}")
    return 1 if (args.strict and not ok) else 0


if __name__ == "__main__":
    sys.exit(main())
