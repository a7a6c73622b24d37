"""Constrained trajectory optimisation: the seed's penalty method with quasi-Newton (section 3.1:
"all the constraint conditions were taken into account according to penalty function method ... solved
by quasi-Newton method [10]") and an augmented-Lagrangian (Powell–Hestenes–Rockafellar) variant.

Problem interface (kept deliberately small)::

    fun() -> (cost, constraints)
        cost: ``(*batch,)`` tensor, or None for a pure feasibility problem
        constraints: dict name -> g ``(*batch, m)`` tensor, feasible iff g <= 0 (scale each group yourself,
                     e.g. g = |tau| / limit - 1, so that one tolerance fits all groups)

``params`` are the leaf tensors (or an ``nn.Module``) that ``fun`` reads; their leading dims must be
``batch_shape``: the problems are independent, each has its own penalty weights / multipliers and stops
on its own once every constraint holds to ``tol`` (its terms are then detached, so L-BFGS, which is
restarted at every outer iteration, leaves it where it is). The inner solver is
``torch.optim.LBFGS(line_search_fn="strong_wolfe")`` on the sum over the active problems
(``inner="lbfgs"``), or :func:`batched_lbfgs` (``inner="batched_lbfgs"``): one L-BFGS per problem, with
its own curvature pairs and step lengths, all evaluated in one batch.

Penalty method: ``P = f + sum_c w_c sum relu(g_c)^2``; after each inner solve, ``w_c *= growth`` for the
groups still violated. Augmented Lagrangian (PHR for inequalities):
``L = f + sum_c 1/(2 rho_c) sum (relu(lam_c + rho_c g_c)^2 - lam_c^2)``, ``lam <- relu(lam + rho g)``,
``rho *= growth`` where the violation did not shrink by ``shrink``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional, Sequence, Tuple, Union

import torch
from torch import nn

__all__ = ["OptimResult", "penalty_method", "augmented_lagrangian", "batched_lbfgs"]

Fun = Callable[[], Tuple[Optional[torch.Tensor], Dict[str, torch.Tensor]]]


@dataclass
class OptimResult:
    """Outcome per problem: ``cost`` and ``violation`` ``(*batch,)``, ``converged`` ``(*batch,)`` bool;
    ``violations`` name -> ``(*batch,)`` worst ``relu(g)``; ``history``: one dict per outer iteration with
    ``cost``, ``violation`` (worst over groups), ``violations``, ``weight`` ``(*batch,)`` tensors and ``time``;
    ``multipliers`` name -> ``(*batch, m)`` the Lagrange multiplier estimates ``lam >= 0`` of each constraint
    group (augmented Lagrangian; empty for the penalty method)."""
    cost: Optional[torch.Tensor]
    violation: torch.Tensor
    violations: Dict[str, torch.Tensor]
    converged: torch.Tensor
    n_outer: int
    n_evals: int
    time: float
    history: List[dict] = field(default_factory=list)
    multipliers: Dict[str, torch.Tensor] = field(default_factory=dict)


def _params_list(params) -> List[torch.Tensor]:
    if isinstance(params, nn.Module):
        params = [p for p in params.parameters() if p.requires_grad]
    params = list(params)
    if not params:
        raise ValueError("optim: no parameters to optimise")
    for p in params:
        if not isinstance(p, torch.Tensor) or not p.requires_grad or not p.is_leaf:
            raise ValueError("optim: params must be leaf tensors with requires_grad=True (or an nn.Module)")
    return params


def _evaluate(fun: Fun, batch_shape):
    out = fun()
    if not (isinstance(out, tuple) and len(out) == 2 and isinstance(out[1], dict)):
        raise ValueError("optim: fun() must return (cost or None, dict name -> g)")
    cost, cons = out
    if cost is not None and tuple(cost.shape) != tuple(batch_shape):
        raise ValueError(f"optim: cost must have shape batch_shape {tuple(batch_shape)}, got {tuple(cost.shape)}")
    nb = len(batch_shape)
    for k, g in cons.items():
        if tuple(g.shape[:nb]) != tuple(batch_shape) or g.dim() != nb + 1:
            raise ValueError(f"optim: constraint {k!r} must be (*batch_shape, m) = {tuple(batch_shape)} + (m,), "
                             f"got {tuple(g.shape)}")
    return cost, cons


def _viol(cons):
    v = {k: torch.relu(g.detach()).amax(-1) for k, g in cons.items()}
    worst = torch.stack(list(v.values()), 0).amax(0) if v else None
    return v, worst


def _check_initial(w0, growth, who, name):
    vals = list(w0.values()) if isinstance(w0, dict) else [w0]
    if not (growth > 1) or not all(float(v) > 0 for v in vals):
        raise ValueError(f"{who}: need {name} > 0 (a float or a dict name -> float) and growth > 1, "
                         f"got {w0!r}, {growth!r}")


def _check_inner(inner: str, who: str) -> str:
    if inner not in ("lbfgs", "batched_lbfgs"):
        raise ValueError(f"{who}: inner must be 'lbfgs' (torch.optim.LBFGS on the sum of the problems) or "
                         f"'batched_lbfgs' (one L-BFGS per problem, see batched_lbfgs), got {inner!r}")
    return inner


def _initial(w0, name) -> float:
    if isinstance(w0, dict):
        if name not in w0:
            raise ValueError(f"optim: no initial weight for constraint {name!r} (given: {sorted(w0)})")
        return float(w0[name])
    return float(w0)


def _next_step(t, lo, hi, f0, gd0, ft, gdt, shrink):
    """Trial step after a rejected one (vectorised over problems). Armijo failed (``shrink``): the minimiser
    of the quadratic through ``f0, gd0`` at 0 and ``ft`` at ``t``, kept inside the bracket (at least 10 %
    from its ends). Curvature failed: with no upper bound yet, the zero of the secant of the directional
    derivative, between 2 t and 10 t; once bracketed, the same secant kept inside the bracket."""
    tiny = torch.finfo(t.dtype).tiny
    bracket = torch.isfinite(hi)
    width = torch.where(bracket, hi - lo, t)
    lo_s, hi_s = lo + 0.1 * width, torch.where(bracket, hi - 0.1 * width, 10.0 * t)
    # quadratic interpolation (Armijo failure: ft - f0 - gd0 t > 0)
    den = 2.0 * (ft - f0 - gd0 * t)
    tq = torch.where(torch.isfinite(ft) & (den > tiny), -gd0 * t * t / den.clamp(min=tiny), 0.5 * t)
    tq = torch.minimum(torch.maximum(tq, torch.where(lo > 0, lo_s, 0.1 * t)), torch.where(lo > 0, hi_s, 0.5 * t))
    # secant of the directional derivative (curvature failure: gdt < c2 gd0 < 0)
    dd = gdt - gd0
    ts = torch.where(dd > tiny, t * gd0.abs() / dd.clamp(min=tiny), 4.0 * t)
    ts = torch.where(bracket, torch.minimum(torch.maximum(ts, lo_s), hi_s),
                     torch.minimum(torch.maximum(ts, 2.0 * t), 10.0 * t))
    return torch.where(shrink, tq, ts)


def batched_lbfgs(merit_fn: Callable[[], torch.Tensor], params, batch_shape: Sequence[int] = (),
                  max_iter: int = 100, history_size: int = 20, done: Optional[torch.Tensor] = None,
                  tolerance_grad: float = 1e-10, tolerance_change: float = 1e-14, c1: float = 1e-4,
                  c2: float = 0.9, max_ls: int = 25) -> Tuple[torch.Tensor, int]:
    """One L-BFGS per independent problem, evaluated in lock-step as one batch.

    ``merit_fn()`` returns the per-problem objective of shape ``(*batch,)`` for the current ``params`` (leaf tensors
    whose leading dims are ``batch_shape``; problem b's value must depend on problem b's slice only).
    Unlike ``torch.optim.LBFGS`` on the sum, every problem keeps its own curvature pairs, search direction
    and step length (a weak-Wolfe line search: Armijo ``f <= f0 + c1 t g.d`` and curvature
    ``g_t.d >= c2 g.d``, trial steps by safeguarded quadratic / secant interpolation), so problems of
    very different scales (e.g. penalty weights grown differently) do not hold each other back; each
    call of ``merit_fn`` evaluates every problem at its own trial point. A problem stops after
    ``max_iter`` accepted steps, when ``max |g| <= tolerance_grad``, when a step changes ``x`` by less
    than ``tolerance_change`` (max norm), or after ``max_ls`` rejected trials in one line search (keeping
    the last trial if it satisfies Armijo); ``done`` (shape ``(*batch,)``) marks problems not to move.

    Returns the per-problem final objective (detached) and the number of ``merit_fn`` evaluations.
    """
    params = _params_list(params)
    batch_shape = torch.Size(batch_shape)
    nb = len(batch_shape)
    B = batch_shape.numel()
    sizes = [p[(0,) * nb].numel() for p in params]

    def get_x():
        return torch.cat([p.detach().reshape(B, -1) for p in params], 1)

    def set_x(x):
        with torch.no_grad():
            off = 0
            for p, n in zip(params, sizes):
                p.copy_(x[:, off:off + n].reshape(p.shape))
                off += n

    n_evals = [0]

    def evaluate(x):
        set_x(x)
        for p in params:
            p.grad = None
        with torch.enable_grad():
            f = merit_fn()
            if tuple(f.shape) != tuple(batch_shape):
                raise ValueError(f"batched_lbfgs: merit_fn() must return shape {tuple(batch_shape)}, "
                                 f"got {tuple(f.shape)}")
            f.sum().backward()
        n_evals[0] += 1
        g = torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(B, -1) for p in params], 1)
        return f.detach().reshape(B), g

    x = get_x()
    dt = x.dtype
    stop = torch.zeros(B, dtype=torch.bool, device=x.device) if done is None else done.reshape(B).clone()
    f, g = evaluate(x)
    m = history_size
    S = x.new_zeros(B, m, x.shape[1])
    Y = x.new_zeros(B, m, x.shape[1])
    rho = x.new_zeros(B, m)  # 0 marks an empty slot
    n_iter = torch.zeros(B, dtype=torch.long, device=x.device)
    stop |= ~torch.isfinite(f) | (g.abs().amax(1) <= tolerance_grad)

    def direction(g):
        q = g.clone()
        alpha = x.new_zeros(B, m)
        for i in range(m - 1, -1, -1):  # newest last
            alpha[:, i] = rho[:, i] * (S[:, i] * q).sum(1)
            q -= alpha[:, i, None] * Y[:, i]
        ys, yy = (S[:, -1] * Y[:, -1]).sum(1), (Y[:, -1] * Y[:, -1]).sum(1)
        gamma = torch.where(rho[:, -1] > 0, ys / yy.clamp(min=torch.finfo(dt).tiny), torch.ones_like(ys))
        r = gamma[:, None] * q
        for i in range(m):
            beta = rho[:, i] * (Y[:, i] * r).sum(1)
            r += S[:, i] * (alpha[:, i] - beta)[:, None]
        return -r

    d = -g
    t = torch.minimum(torch.ones_like(f), 1.0 / g.abs().sum(1).clamp(min=torch.finfo(dt).tiny))
    lo, hi = torch.zeros_like(t), torch.full_like(t, float("inf"))
    gd0 = (g * d).sum(1)
    n_ls = torch.zeros(B, dtype=torch.long, device=x.device)
    while not bool(stop.all()):
        xt = torch.where(stop[:, None], x, x + t[:, None] * d)
        ft, gt = evaluate(xt)
        gdt = (gt * d).sum(1)
        armijo = torch.isfinite(ft) & (ft <= f + c1 * t * gd0)
        curv = gdt >= c2 * gd0
        acc = ~stop & armijo & curv
        # line search bookkeeping for the others: shrink on Armijo failure, grow on the curvature condition
        shrink = ~stop & ~armijo
        grow = ~stop & armijo & ~curv
        hi = torch.where(shrink, t, hi)
        lo = torch.where(grow, t, lo)
        t_next = _next_step(t, lo, hi, f, gd0, ft, gdt, shrink)
        n_ls = n_ls + (shrink | grow)
        # accepted: new curvature pair, new direction
        s_, y_ = xt - x, gt - g
        ys = (s_ * y_).sum(1)
        push = acc & (ys > 1e-10 * s_.norm(dim=1) * y_.norm(dim=1))
        if bool(push.any()):
            S = torch.where(push[:, None, None], torch.cat((S[:, 1:], s_[:, None]), 1), S)
            Y = torch.where(push[:, None, None], torch.cat((Y[:, 1:], y_[:, None]), 1), Y)
            rho = torch.where(push[:, None], torch.cat((rho[:, 1:], 1.0 / torch.where(push, ys, 1.0)[:, None]), 1),
                              rho)
        moved = s_.abs().amax(1)
        x = torch.where(acc[:, None], xt, x)
        f = torch.where(acc, ft, f)
        g = torch.where(acc[:, None], gt, g)
        n_iter = n_iter + acc
        # failed line searches stop at the last trial if it satisfies Armijo, else where they are
        fail = ~stop & ~acc & (n_ls >= max_ls)
        take = fail & armijo
        x = torch.where(take[:, None], xt, x)
        f = torch.where(take, ft, f)
        g = torch.where(take[:, None], gt, g)
        stop = stop | fail | (acc & ((n_iter >= max_iter) | (g.abs().amax(1) <= tolerance_grad)
                                     | (moved <= tolerance_change)))
        if bool(acc.any()):
            dn = direction(g)
            d = torch.where(acc[:, None], dn, d)
            gd_new = (g * d).sum(1)
            # not a descent direction (numerical trouble): restart from the gradient
            bad = acc & ~(gd_new < 0)
            d = torch.where(bad[:, None], -g, d)
            gd0 = torch.where(acc, (g * d).sum(1), gd0)
            t_next = torch.where(acc, torch.ones_like(t), t_next)
            lo = torch.where(acc, torch.zeros_like(lo), lo)
            hi = torch.where(acc, torch.full_like(hi, float("inf")), hi)
            n_ls = torch.where(acc, torch.zeros_like(n_ls), n_ls)
        t = t_next
    set_x(x)
    return f.reshape(batch_shape), n_evals[0]


def _run(fun: Fun, params, batch_shape, merit, update, state, tol, max_outer, inner_iters, history_size,
         progress, desc, callback, inner="lbfgs"):
    params = _params_list(params)
    batch_shape = torch.Size(batch_shape)
    for p in params:
        if tuple(p.shape[:len(batch_shape)]) != tuple(batch_shape):
            raise ValueError(f"optim: every parameter's leading dims must be batch_shape {tuple(batch_shape)}, "
                             f"got {tuple(p.shape)}")
    from tqdm.auto import tqdm
    t_start = time.perf_counter()
    with torch.no_grad():
        cost, cons = _evaluate(fun, batch_shape)
    dev = params[0].device
    active = torch.ones(batch_shape, dtype=torch.bool, device=dev)
    history, n_evals = [], [0]
    viols, worst = _viol(cons)
    bar = tqdm(total=max_outer, desc=desc, disable=not progress, leave=False)
    n_outer = 0
    for it in range(max_outer):
        if not bool(active.any()):
            break
        act = active.to(params[0].dtype)
        if inner == "batched_lbfgs":
            def per_problem():
                c, g = _evaluate(fun, batch_shape)
                return merit(c, g, state) * act

            n_evals[0] += batched_lbfgs(per_problem, params, batch_shape, max_iter=inner_iters,
                                        history_size=history_size, done=~active)[1]
        else:
            opt = torch.optim.LBFGS(params, lr=1.0, max_iter=inner_iters, history_size=history_size,
                                    line_search_fn="strong_wolfe", tolerance_grad=1e-10, tolerance_change=1e-14)

            def closure():
                opt.zero_grad()
                c, g = _evaluate(fun, batch_shape)
                n_evals[0] += 1
                per = merit(c, g, state)  # (*batch,)
                total = (per * act).sum()
                total.backward()
                return total

            opt.step(closure)
        with torch.no_grad():
            cost, cons = _evaluate(fun, batch_shape)
            viols, worst = _viol(cons)
            update(cons, viols, state, active)
            active = active & (worst > tol) if worst is not None else torch.zeros_like(active)
        n_outer += 1
        rec = {"cost": None if cost is None else cost.detach().clone(), "violation": worst.clone(),
               "violations": {k: v.clone() for k, v in viols.items()},
               "weight": {k: w.clone() for k, w in state["w"].items()}, "time": time.perf_counter() - t_start}
        history.append(rec)
        bar.update(1)
        bar.set_postfix(viol=f"{float(worst.max()):.2e}",
                        cost="-" if cost is None else f"{float(cost.detach().mean()):.3e}")
        if callback is not None:
            callback(it, rec)
    bar.close()
    return OptimResult(cost=None if cost is None else cost.detach(), violation=worst, violations=viols,
                       converged=worst <= tol, n_outer=n_outer, n_evals=n_evals[0],
                       time=time.perf_counter() - t_start, history=history,
                       multipliers={k: v.detach().clone() for k, v in state.get("lam", {}).items()})


def penalty_method(fun: Fun, params, batch_shape: Sequence[int] = (), weight0: float = 1.0, growth: float = 10.0,
                   max_weight: float = 1e10, tol: float = 1e-3, max_outer: int = 20, inner_iters: int = 100,
                   history_size: int = 20, progress: bool = True, callback=None, inner: str = "lbfgs") -> OptimResult:
    """Quadratic penalty method with L-BFGS inner solves and an increasing penalty schedule.

    Minimises ``f + sum_c w_c sum relu(g_c)^2`` with per-problem, per-group weights ``w_c`` ``(*batch,)``
    starting at ``weight0`` (a float, or a dict name -> float per constraint group) and multiplied by ``growth`` (capped at ``max_weight``) while group ``c`` of
    that problem is violated by more than ``tol``. Stops per problem when every ``g <= tol``.
    ``inner``: ``"lbfgs"`` (``torch.optim.LBFGS`` on the sum) or ``"batched_lbfgs"`` (:func:`batched_lbfgs`).
    """
    _check_initial(weight0, growth, "penalty_method", "weight0")
    state = {"w": {}}

    def merit(c, g, st):
        tot = 0.0 if c is None else c
        for k, gk in g.items():
            w = st["w"].setdefault(k, torch.full(gk.shape[:-1], _initial(weight0, k), dtype=gk.dtype,
                                                 device=gk.device))
            tot = tot + w * torch.relu(gk).square().sum(-1)
        return tot

    def update(cons, viols, st, active):
        for k, v in viols.items():
            w = st["w"][k]
            st["w"][k] = torch.where(active & (v > tol), (w * growth).clamp(max=max_weight), w)

    return _run(fun, params, batch_shape, merit, update, state, tol, max_outer, inner_iters, history_size,
                progress, "penalty", callback, _check_inner(inner, "penalty_method"))


def augmented_lagrangian(fun: Fun, params, batch_shape: Sequence[int] = (), rho0: float = 10.0,
                         growth: float = 10.0, shrink: float = 0.25, max_rho: float = 1e10, tol: float = 1e-3,
                         max_outer: int = 20, inner_iters: int = 100, history_size: int = 20,
                         progress: bool = True, callback=None, inner: str = "lbfgs") -> OptimResult:
    """Augmented Lagrangian (PHR) for ``g <= 0`` with L-BFGS inner solves.

    Per problem and group (``rho0``: a float or a dict name -> float): multipliers ``lam`` ``(*batch, m)`` from 0, ``lam <- relu(lam + rho g)`` after each
    inner solve; ``rho`` ``(*batch,)`` multiplied by ``growth`` when the group's worst violation is not below
    ``shrink`` times the previous one. ``history[i]["weight"]`` holds ``rho``. ``inner`` as for
    :func:`penalty_method`.
    """
    _check_initial(rho0, growth, "augmented_lagrangian", "rho0")
    state = {"w": {}, "lam": {}, "prev": {}}

    def merit(c, g, st):
        tot = 0.0 if c is None else c
        for k, gk in g.items():
            rho = st["w"].setdefault(k, torch.full(gk.shape[:-1], _initial(rho0, k), dtype=gk.dtype,
                                                   device=gk.device))
            lam = st["lam"].setdefault(k, torch.zeros_like(gk.detach()))
            r = rho[..., None]
            tot = tot + (torch.relu(lam + r * gk).square() - lam.square()).sum(-1) / (2 * rho)
        return tot

    def update(cons, viols, st, active):
        for k, gk in cons.items():
            rho = st["w"][k]
            lam = st["lam"][k]
            st["lam"][k] = torch.where(active[..., None], torch.relu(lam + rho[..., None] * gk), lam)
            v = viols[k]
            prev = st["prev"].get(k, torch.full_like(v, float("inf")))
            bump = active & (v > tol) & (v > shrink * prev)
            st["w"][k] = torch.where(bump, (rho * growth).clamp(max=max_rho), rho)
            st["prev"][k] = torch.where(active, v, prev)

    return _run(fun, params, batch_shape, merit, update, state, tol, max_outer, inner_iters, history_size,
                progress, "aug-lagrangian", callback, _check_inner(inner, "augmented_lagrangian"))
