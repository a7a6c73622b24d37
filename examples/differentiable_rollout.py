"""Differentiable simulation: a shooting problem solved by L-BFGS through an RK4 rollout.

The Panda arm (example-robot-data; the fingers held fixed, the hand one rigid body) starts at rest in its
"ready" pose and must bring the tool point ``panda_hand_tcp`` to a target 0.46 m away and
stop there within 0.35 s, with at most half of its rated torques (43.5 Nm for joints 1-4, 6 Nm for joints
5-7; the URDF says 87 and 12 Nm) and inside its joint limits.

- Decision variables: one torque per joint and time step, ``tau = tau_max tanh(u)``, so the torque
  limits hold by construction;
- dynamics: :func:`torch_cmtm.rollout` (RK4 on the configuration manifold, gravity on); the whole
  trajectory is a differentiable function of the torques through the analytic forward-dynamics backward
  (one ``M^-1`` solve and one inverse-dynamics VJP per stage, never autograd through the recursion);
- cost: squared tool-point error at the end, final joint velocities, a small torque-effort term and a
  penalty on joint-limit violations along the trajectory;
- the same problem is then solved with central finite-difference gradients (all ``2 P`` perturbed
  rollouts batched into one rollout, the fastest way to do finite differences here) and timed against it;
  the time of finite differences done one rollout at a time is estimated too.

Run::

    python examples/differentiable_rollout.py            # full: both solvers to convergence (a few minutes)
    python examples/differentiable_rollout.py --quick    # shorter solve; finite differences timed per gradient
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from typing import Dict, Optional

import numpy as np
import torch

try:
    import torch_cmtm as tc
except ImportError:  # running from a checkout without installing
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    import torch_cmtm as tc

Q_READY = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]
TARGET_OFFSET = (0.15, 0.35, -0.25)  # metres, from the tool point in the ready pose (0.46 m away)
TOOL = "panda_hand_tcp"
TORQUE_SCALE = 0.5  # the torque limits: half the rated torques of the URDF (87 and 12 Nm)


def erd_path(rel: str) -> str:
    """A file of example-robot-data (pip package ``example-robot-data``, installed under ``cmeel.prefix``)."""
    import site

    for sp in site.getsitepackages() + [site.getusersitepackages()]:
        p = os.path.join(sp, "cmeel.prefix", "share", "example-robot-data", "robots", rel)
        if os.path.exists(p):
            return p
    raise FileNotFoundError(f"{rel} of example-robot-data not found (pip install example-robot-data)")


def panda_arm() -> "tc.Model":
    """The Panda from example-robot-data with its two finger joints made fixed (7 dofs)."""
    with open(erd_path("panda_description/urdf/panda.urdf"), encoding="utf-8") as fh:
        xml = fh.read()
    for j in ("panda_finger_joint1", "panda_finger_joint2"):
        head = f'<joint name="{j}" type="prismatic">'
        if head not in xml:
            raise RuntimeError(f"unexpected panda.urdf: no {head!r}")
        xml = xml.replace(head, f'<joint name="{j}" type="fixed">')
    return tc.load_urdf(xml)


class Problem:
    """The shooting problem: ``cost(u)`` for controls ``u`` (..., steps, 7), batched over leading dims."""

    def __init__(self, model, steps: int, horizon: float, dtype=torch.float64):
        self.m = model
        self.steps, self.dt = steps, horizon / steps
        self.q0 = torch.tensor(Q_READY, dtype=dtype)
        self.v0 = torch.zeros(model.nv, dtype=dtype)
        self.tau_max = TORQUE_SCALE * model.effort_limit.to(dtype)
        self.lower, self.upper = model.lower.to(dtype), model.upper.to(dtype)
        li = model.link(TOOL)
        self.li = li
        p0 = tc.forward_kinematics(model, self.q0).p[li]
        self.target = p0 + torch.tensor(TARGET_OFFSET, dtype=dtype)
        self.u0 = self.hold_controls()

    def hold_controls(self) -> torch.Tensor:
        """Controls that hold the ready pose against gravity (the initial guess)."""
        g = tc.inverse_dynamics(self.m, self.q0, self.v0, torch.zeros_like(self.v0))
        return torch.atanh(g / self.tau_max).expand(self.steps, -1).clone()

    def torques(self, u):
        return self.tau_max * torch.tanh(u)

    def simulate(self, u, dt: Optional[float] = None):
        dt = self.dt if dt is None else dt
        batch = u.shape[:-2]
        q0, v0 = self.q0.expand(batch + self.q0.shape), self.v0.expand(batch + self.v0.shape)
        return tc.rollout(self.m, q0, v0, self.torques(u), dt, method="rk4")

    def terms(self, u) -> Dict[str, torch.Tensor]:
        qs, vs = self.simulate(u)
        p_end = tc.forward_kinematics(self.m, qs[..., -1, :]).p[..., self.li, :]
        margin = 0.05
        over = torch.relu(qs - (self.upper - margin)) + torch.relu((self.lower + margin) - qs)
        return dict(position=((p_end - self.target) ** 2).sum(-1), velocity=(vs[..., -1, :] ** 2).sum(-1),
                    effort=((self.torques(u) / self.tau_max) ** 2).mean((-1, -2)),
                    limits=(over ** 2).sum((-1, -2)))

    def cost(self, u) -> torch.Tensor:
        t = self.terms(u)
        return 1e3 * t["position"] + 1.0 * t["velocity"] + 1e-3 * t["effort"] + 1e3 * t["limits"]

    # ---- gradients -------------------------------------------------------------------------------------
    def grad_analytic(self, u):
        x = u.detach().clone().requires_grad_(True)
        c = self.cost(x)
        (g,) = torch.autograd.grad(c, x)
        return c.detach(), g

    def grad_fd(self, u, h: float = 1e-6):
        """Central differences, every perturbed rollout in one batch of 2 P (+1 for the cost itself)."""
        P = u.numel()
        E = torch.eye(P, dtype=u.dtype).reshape(P, *u.shape)
        with torch.no_grad():
            batch = torch.cat((u[None], u + h * E, u - h * E))
            c = self.cost(batch)
        return c[0], ((c[1:P + 1] - c[P + 1:]) / (2 * h)).reshape(u.shape)


def solve(prob: Problem, grad, max_iter: int, label: str, verbose: bool = True):
    """L-BFGS (strong Wolfe line search) on the controls with the given gradient; returns (u, stats)."""
    u = prob.u0.clone().requires_grad_(True)
    opt = torch.optim.LBFGS([u], lr=1.0, max_iter=max_iter, history_size=20, line_search_fn="strong_wolfe",
                            tolerance_grad=1e-9, tolerance_change=1e-12)
    evals = [0]

    def closure():
        opt.zero_grad()
        c, g = grad(u.detach())
        u.grad = g
        evals[0] += 1
        return c

    t0 = time.perf_counter()
    opt.step(closure)
    wall = time.perf_counter() - t0
    with torch.no_grad():
        c = float(prob.cost(u.detach()))
    if verbose:
        print(f"  {label:<28} cost {c:11.4e}   {evals[0]:4d} cost+gradient evaluations   {wall:7.2f} s")
    return u.detach(), dict(cost=c, evals=evals[0], seconds=wall)


def report(prob: Problem, u) -> Dict[str, float]:
    """Outcome of controls ``u``: tool-point error, final speed, torque and joint-limit margins, and the
    tool-point error re-simulated with a 4x finer time step (the result is not a discretisation artefact)."""
    with torch.no_grad():
        qs, vs = prob.simulate(u)
        tau = prob.torques(u)
        p_end = tc.forward_kinematics(prob.m, qs[-1]).p[prob.li]
        u_fine = u.repeat_interleave(4, dim=-2)
        qf, _ = prob.simulate(u_fine, prob.dt / 4)
        p_fine = tc.forward_kinematics(prob.m, qf[-1]).p[prob.li]
    return dict(error=float((p_end - prob.target).norm()), error_fine=float((p_fine - prob.target).norm()),
                speed=float(vs[-1].abs().max()), torque_ratio=float((tau.abs() / prob.tau_max).max()),
                saturated=float((tau.abs() > 0.98 * prob.tau_max).float().mean()),
                limit_margin=float(torch.minimum(qs - prob.lower, prob.upper - qs).min()))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="shorter solve; finite differences timed per gradient")
    ap.add_argument("--steps", type=int, default=None, help="RK4 steps over the horizon (default 35, quick 14)")
    ap.add_argument("--horizon", type=float, default=0.35, help="seconds (default 0.35)")
    ap.add_argument("--iters", type=int, default=400, help="L-BFGS iterations (default 400)")
    ap.add_argument("--out", default=None, help="save the solution (npz: t, q, v, tau)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    iters = args.iters
    steps = args.steps or (14 if args.quick else 35)
    prob = Problem(panda_arm(), steps, args.horizon)
    P = prob.u0.numel()
    print(f"Panda arm (7 dofs), {steps} RK4 steps of {prob.dt * 1e3:.0f} ms, {P} torque variables; "
          f"target {np.round(prob.target.numpy(), 3)} m ({np.linalg.norm(TARGET_OFFSET):.2f} m away)")

    # one gradient both ways: agreement and time
    c0, ga = prob.grad_analytic(prob.u0)
    t = time.perf_counter(); prob.grad_analytic(prob.u0); t_an = time.perf_counter() - t
    t = time.perf_counter(); _, gf = prob.grad_fd(prob.u0); t_fd = time.perf_counter() - t
    gdiff = float((ga - gf).abs().max() / ga.abs().max())
    t = time.perf_counter()
    with torch.no_grad():  # one rollout per perturbation (e.g. scipy's approx_fprime): timed on 8, scaled
        for _ in range(8):
            prob.cost(prob.u0)
    t_seq = (time.perf_counter() - t) / 8 * (2 * P + 1)
    print(f"gradient at the initial guess: analytic {t_an * 1e3:.0f} ms; central differences {t_fd * 1e3:.0f} ms "
          f"with the {2 * P} perturbed rollouts in one batch ({t_fd / t_an:.1f}x slower), ~{t_seq:.1f} s one "
          f"rollout at a time ({t_seq / t_an:.0f}x); relative difference {gdiff:.1e}")

    print("solving (L-BFGS, strong Wolfe):")
    u, st = solve(prob, prob.grad_analytic, iters, "analytic gradients")
    out = report(prob, u)
    res = dict(quick=args.quick, grad_seconds_analytic=t_an, grad_seconds_fd=t_fd, grad_seconds_fd_sequential=t_seq,
               grad_rel_diff=gdiff, analytic=st, **out)
    if args.quick:
        n = 3
        t = time.perf_counter()
        for _ in range(n):
            prob.grad_fd(u)
        per = (time.perf_counter() - t) / n
        res["fd"] = dict(seconds_estimate=per * st["evals"], evals=st["evals"])
        print(f"  {'finite differences':<28} (not run in --quick: {per:.2f} s per batched gradient x "
              f"{st['evals']} evaluations ~ {per * st['evals']:.0f} s)")
    else:
        _, st_fd = solve(prob, prob.grad_fd, iters, "finite-difference gradients")
        res["fd"] = st_fd
        print(f"  analytic gradients: {st_fd['seconds'] / st['seconds']:.1f}x faster to a solution")
    print(f"result: tool point {out['error'] * 1e6:.1f} um from the target ({out['error_fine'] * 1e6:.1f} um "
          f"re-simulated with dt/4), final joint speed {out['speed']:.1e} rad/s, max |tau|/tau_max "
          f"{out['torque_ratio']:.3f} ({100 * out['saturated']:.0f} % of the torques within 2 % of the limit), "
          f"smallest joint-limit margin {out['limit_margin']:.3f} rad")
    if args.out:
        with torch.no_grad():
            qs, vs = prob.simulate(u)
        np.savez(args.out, t=np.arange(steps + 1) * prob.dt, q=qs.numpy(), v=vs.numpy(),
                 tau=prob.torques(u).numpy())
    return res


if __name__ == "__main__":
    main()
