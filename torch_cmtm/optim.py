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
``torch.optim.LBFGS(line_search_fn="strong_wolfe")`` on the sum over the active problems.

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

__all__ = ["OptimResult", "penalty_method", "augmented_lagrangian"]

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


def _initial(w0, name) -> float:
    if isinstance(w0, dict):
        if name not in w0:
            raise ValueError(f"optim: no initial weight for constraint {name!r} (given: {sorted(w0)})")
        return float(w0[name])
    return float(w0)


def _run(fun: Fun, params, batch_shape, merit, update, state, tol, max_outer, inner_iters, history_size,
         progress, desc, callback):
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
        opt = torch.optim.LBFGS(params, lr=1.0, max_iter=inner_iters, history_size=history_size,
                                line_search_fn="strong_wolfe", tolerance_grad=1e-10, tolerance_change=1e-14)
        act = active.to(params[0].dtype)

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
                   history_size: int = 20, progress: bool = True, callback=None) -> OptimResult:
    """Quadratic penalty method with L-BFGS inner solves and an increasing penalty schedule.

    Minimises ``f + sum_c w_c sum relu(g_c)^2`` with per-problem, per-group weights ``w_c`` ``(*batch,)``
    starting at ``weight0`` (a float, or a dict name -> float per constraint group) and multiplied by ``growth`` (capped at ``max_weight``) while group ``c`` of
    that problem is violated by more than ``tol``. Stops per problem when every ``g <= tol``.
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
                progress, "penalty", callback)


def augmented_lagrangian(fun: Fun, params, batch_shape: Sequence[int] = (), rho0: float = 10.0,
                         growth: float = 10.0, shrink: float = 0.25, max_rho: float = 1e10, tol: float = 1e-3,
                         max_outer: int = 20, inner_iters: int = 100, history_size: int = 20,
                         progress: bool = True, callback=None) -> OptimResult:
    """Augmented Lagrangian (PHR) for ``g <= 0`` with L-BFGS inner solves.

    Per problem and group (``rho0``: a float or a dict name -> float): multipliers ``lam`` ``(*batch, m)`` from 0, ``lam <- relu(lam + rho g)`` after each
    inner solve; ``rho`` ``(*batch,)`` multiplied by ``growth`` when the group's worst violation is not below
    ``shrink`` times the previous one. ``history[i]["weight"]`` holds ``rho``.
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
                progress, "aug-lagrangian", callback)
