"""Physically consistent inertial parameters: the log-Cholesky parameterisation and fitting to data.

Every body's 4 x 4 pseudo-inertia ``J = [[Sigma, h], [h^T, m]]`` (:mod:`.parameters`) is positive definite
exactly when the body is physically consistent. Rucker and Wensing ("Smooth parameterization of rigid-body
inertia", IEEE RA-L 2022) write it through a triangular factor with exponentiated diagonal; here

    J = U U^T,   U = [[e^a1, s12, s13, t1],
                      [0,    e^a2, s23, t2],
                      [0,    0,    e^a3, t3],
                      [0,    0,    0,    e^a4]]

so that ``m = e^(2 a4)``, ``h = e^a4 t`` and ``Sigma = U_3 U_3^T`` (U_3 the first three rows). Every real
``theta = [a1, a2, a3, a4, s12, s13, s23, t1, t2, t3]`` gives a consistent body and every consistent body
has exactly one theta (the reversed Cholesky factor of J): an unconstrained, smooth parameterisation for
any torch optimiser. :class:`LogCholeskyParameters` holds theta as an ``nn.Parameter`` (nb, 10) (or
(*batch, nb, 10)); :func:`fit_inertial_parameters` fits it to measured torques / wrenches.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import List, Optional, Union

import torch
from torch import nn

from ..model import Model
from .parameters import check_parameters, inertial_parameters, parameters_from_pseudo_inertia, pseudo_inertia
from .regressor import regressor

__all__ = ["LogCholeskyParameters", "log_cholesky_from_parameters", "parameters_from_log_cholesky",
           "FitInfo", "fit_inertial_parameters", "entropic_divergence"]


def parameters_from_log_cholesky(theta: torch.Tensor) -> torch.Tensor:
    """Standard parameters (..., 10) of log-Cholesky coordinates (..., 10) (see the module docstring)."""
    a, s12, s13, s23, t = theta[..., :4], theta[..., 4], theta[..., 5], theta[..., 6], theta[..., 7:10]
    e = torch.exp(a)
    z = torch.zeros_like(s12)
    U = torch.stack((torch.stack((e[..., 0], s12, s13, t[..., 0]), -1),
                     torch.stack((z, e[..., 1], s23, t[..., 1]), -1),
                     torch.stack((z, z, e[..., 2], t[..., 2]), -1),
                     torch.stack((z, z, z, e[..., 3]), -1)), -2)
    return parameters_from_pseudo_inertia(U @ U.transpose(-1, -2))


def log_cholesky_from_parameters(phi: torch.Tensor) -> torch.Tensor:
    """The log-Cholesky coordinates (..., 10) of physically consistent parameters (..., 10): ``U`` is the
    reversed Cholesky factor of ``J`` (``P J P = L L^T`` with P the reversal, ``U = P L P``). Raises when a
    pseudo-inertia is not positive definite."""
    J = pseudo_inertia(phi)
    P = torch.eye(4, dtype=phi.dtype, device=phi.device).flip(0)
    L, info = torch.linalg.cholesky_ex(P @ J @ P)
    if bool((info != 0).any()):
        raise ValueError("log_cholesky_from_parameters: the parameters are not physically consistent (pseudo-inertia "
                         "not positive definite); see torch_cmtm.physical_consistency")
    U = P @ L @ P
    d = U.diagonal(dim1=-2, dim2=-1)
    return torch.cat((d.log(), torch.stack((U[..., 0, 1], U[..., 0, 2], U[..., 1, 2]), -1), U[..., :3, 3]), -1)


def _nearest_consistent(phi: torch.Tensor, rel: float = 1e-6) -> torch.Tensor:
    """``phi`` with every body that is not strictly consistent (pseudo-inertia not positive definite to
    ``1e-12`` of its scale: massless links, CAD inertias violating the triangle inequality) replaced by the
    pseudo-inertia with eigenvalues raised to at least ``rel`` times its scale (the model's largest for a
    massless body); consistent bodies are kept as they are."""
    J = pseudo_inertia(phi.to(torch.float64))
    J = 0.5 * (J + J.transpose(-1, -2))
    lam, V = torch.linalg.eigh(J)
    body = lam.abs().amax(-1, keepdim=True)
    scale = torch.where(body > 0, body, torch.full_like(body, float(lam.abs().max().clamp_min(1e-12))))
    ok = lam[..., :1] > 1e-12 * scale
    fixed = V @ torch.diag_embed(torch.maximum(lam, rel * scale)) @ V.transpose(-1, -2)
    out = torch.where(ok, phi.to(torch.float64), parameters_from_pseudo_inertia(fixed))
    return out.to(phi.dtype)


class LogCholeskyParameters(nn.Module):
    """Physically consistent inertial parameters as an ``nn.Module``: ``theta`` (*batch, nb, 10) is an
    ``nn.Parameter`` of log-Cholesky coordinates and ``forward()`` returns the standard parameters
    (*batch, nb, 10) (``[m, m c, I_xx, I_xy, I_yy, I_xz, I_yz, I_zz]`` about the body frame origin), every
    body consistent by construction. Bodies listed in ``fixed`` keep their initial parameters.

    Args:
        phi0: initial parameters (*batch, nb, 10); bodies that are not strictly consistent (massless links,
            CAD inertias violating the triangle inequality) start from the nearest consistent pseudo-inertia
            (eigenvalues raised to 1e-6 of their scale).
        fixed: optional (nb,) bool, bodies not to fit (their rows of theta get no gradient).

    >>> import torch, torch_cmtm as tc
    >>> from torch_cmtm.identification import LogCholeskyParameters
    >>> phi0 = torch.tensor([[2.0, 0.0, 0.0, 1.0, 0.6, 0.0, 0.6, 0.0, 0.0, 0.1]])
    >>> p = LogCholeskyParameters(phi0)
    >>> torch.allclose(p(), phi0)
    True
    """

    def __init__(self, phi0: torch.Tensor, fixed: Optional[torch.Tensor] = None):
        super().__init__()
        phi0 = torch.as_tensor(phi0)
        if phi0.dim() < 2 or phi0.shape[-1] != 10:
            raise ValueError(f"LogCholeskyParameters: phi0 must be (*batch, nb, 10), got {tuple(phi0.shape)}")
        phi0 = phi0.detach().to(torch.float64 if not phi0.dtype.is_floating_point else phi0.dtype)
        self.theta = nn.Parameter(log_cholesky_from_parameters(_nearest_consistent(phi0)))
        fixed = torch.zeros(phi0.shape[-2], dtype=torch.bool) if fixed is None else torch.as_tensor(fixed, dtype=torch.bool)
        if fixed.shape != (phi0.shape[-2],):
            raise ValueError(f"LogCholeskyParameters: fixed must be (nb,) = ({phi0.shape[-2]},), got {tuple(fixed.shape)}")
        self.register_buffer("fixed", fixed.to(phi0.device))
        self.register_buffer("phi_fixed", phi0.clone())

    def forward(self) -> torch.Tensor:
        """The standard parameters (*batch, nb, 10)."""
        phi = parameters_from_log_cholesky(self.theta)
        if bool(self.fixed.any()):
            phi = torch.where(self.fixed[:, None], self.phi_fixed, phi)
        return phi


def entropic_divergence(J: torch.Tensor, J0: torch.Tensor) -> torch.Tensor:
    """The Bregman log-det divergence ``-log det(J0^-1 J) + tr(J0^-1 J) - 4`` of pseudo-inertias (..., 4, 4)
    (>= 0, zero iff J = J0): a unit-free distance between rigid bodies (Lee, Wensing and Park 2019), convex
    in J and infinite on the boundary of physical consistency."""
    def logdet(M):  # by Cholesky (torch.logdet's second derivative is NaN at J = J0 under torch.func)
        L, info = torch.linalg.cholesky_ex(M)
        ld = 2 * torch.log(L.diagonal(dim1=-2, dim2=-1).abs()).sum(-1)
        return torch.where(info == 0, ld, torch.full_like(ld, -math.inf))  # not positive definite: d = inf

    return logdet(J0) - logdet(J) + torch.linalg.solve(J0, J).diagonal(dim1=-2, dim2=-1).sum(-1) - 4.0


@dataclass
class FitInfo:
    """Details of :func:`fit_inertial_parameters`.

    Attributes:
        phi: (nb, 10) the fitted parameters (consistent).
        parameterization: the :class:`LogCholeskyParameters` module (its ``theta`` after the fit).
        rms: (rows,) root-mean-square residual of every channel (torque rows, then wrench rows).
        data_loss: the final weighted mean squared residual; prior_loss: the prior term (weighted).
        history: F after every step at the final prior weight; n_steps: the number of steps in all;
            converged: whether the stopping test at the final weight was met.
        noise_variance: the residual variance ``s^2`` of the unconstrained least-squares fit, which scales
            the data term.
    """
    phi: torch.Tensor
    parameterization: LogCholeskyParameters
    rms: torch.Tensor
    data_loss: float
    prior_loss: float
    history: List[float] = field(default_factory=list)
    n_steps: int = 0
    converged: bool = False
    noise_variance: float = float("nan")


def fit_inertial_parameters(model: Model, q, qd, qdd, tau=None, wrench=None, weights=None,
                            prior: Union[None, Model, torch.Tensor] = None, prior_weight: float = 1.0,
                            init: Union[None, Model, torch.Tensor] = None, fixed=None, gravity=None,
                            optimizer: str = "newton", max_steps: int = 200, tol: float = 1e-10,
                            return_info: bool = False):
    """A physically consistent model fitted to measured torques and/or wrenches.

    Minimises, over physically consistent parameters (positive mass, positive definite inertia satisfying
    the triangle inequalities, for every body),

        F(phi) = sum D r^2 / s^2  +  prior_weight * sum_b d(J_b, J_b^prior)

    with ``r = y - Y phi`` the residual of the measurements ``y`` (``tau`` (..., nv) and/or ``wrench`` (..., 6)
    at the states (..., n), one sample per leading index), ``D`` the ``weights`` (broadcastable to (..., rows)),
    ``s^2`` the residual variance of the unconstrained least-squares fit (so the data term counts
    measurements: about one per row at the optimum; floored at 1e-10 of the mean ``D y^2`` for exact data),
    and ``d`` the :func:`entropic_divergence` between pseudo-inertias, a unit-free pull towards the ``prior``
    (a model or (nb, 10) parameters; default: ``model``'s own, the CAD values). ``prior_weight`` is thus in
    units of measurements: the default 1 makes the prior of each body worth about one measurement row. The
    prior fixes what the data cannot identify (a fixed base's body 0 under torque data, every direction
    outside the base parameters) and hardly moves the rest.

    ``F`` is convex in phi (quadratic data term; ``d`` is convex in J, which is linear in phi, and its
    ``-log det J`` is a barrier on consistency). ``optimizer="newton"`` (default) minimises it by damped
    Newton steps in phi with a backtracking line search that keeps every body strictly consistent, following
    the barrier path (``prior_weight`` times 1e6, 1e5, ... 1, a few warm-started steps each) so that
    optima near the consistency boundary are reached in a few dozen steps however ill-conditioned the
    regressor; the result is held by the log-Cholesky module (``FitInfo.parameterization``, Rucker and
    Wensing 2022), ready for further training. ``optimizer="lbfgs"`` runs ``torch.optim.LBFGS`` (strong
    Wolfe) on the log-Cholesky coordinates directly, unconstrained and consistent at every iterate: far
    slower here (the directions only the prior fixes are nearly flat in those coordinates), there as the
    route for pipelines that add their own terms. The regressor is evaluated once (normal equations).

    Args:
        init: starting parameters (default: the prior's), made consistent if they are not.
        fixed: optional (nb,) bool or a list of body names: bodies kept at ``init``.
        optimizer: ``"newton"`` (needs ``prior_weight > 0``, the barrier) or ``"lbfgs"``.
        max_steps: Newton steps in all (L-BFGS: steps of 100 iterations); tol: stop when the Newton decrement
            at the final weight (L-BFGS: the relative decrease of F over a step) falls below ``tol``.
        return_info: also return a :class:`FitInfo`.

    Returns:
        ``model.with_inertial_parameters(phi)`` with the fitted ``phi`` (and the :class:`FitInfo`).
    """
    from .estimation import _kind_of, _measurements, _weights
    who = "fit_inertial_parameters"
    kind = _kind_of(tau, wrench, who)
    if not (isinstance(prior_weight, (int, float)) and prior_weight >= 0 and math.isfinite(prior_weight)):
        raise ValueError(f"{who}: prior_weight must be a finite float >= 0, got {prior_weight!r}")
    if optimizer not in ("newton", "lbfgs"):
        raise ValueError(f"{who}: optimizer must be 'newton' or 'lbfgs', got {optimizer!r}")
    if optimizer == "newton" and not prior_weight > 0:
        raise ValueError(f"{who}: optimizer='newton' needs prior_weight > 0 (its log-det term keeps the bodies "
                         "consistent); use optimizer='lbfgs' for prior_weight = 0")

    def params_of(x, name):
        if x is None:
            return inertial_parameters(model).detach().to(torch.float64)
        if isinstance(x, Model):
            if x.nb != model.nb:
                raise ValueError(f"{who}: the {name} model has {x.nb} bodies, the model {model.nb}")
            return inertial_parameters(x).detach().to(torch.float64)
        return check_parameters(model, x, who).detach().to(torch.float64)

    phi_prior = params_of(prior, "prior").cpu()
    phi_init = params_of(init, "init").cpu() if init is not None else phi_prior
    fixed_mask = _fixed_mask(model, fixed, who)
    with torch.no_grad():
        Y = regressor(model, q, qd, qdd, kind, gravity, who=who).to(torch.float64).cpu()
    y = _measurements(model, Y, tau, wrench, who).cpu()
    w = _weights(weights, y, who)
    nrow, ncol = y.shape[-1], model.nb * 10
    A = (Y * w.sqrt()[..., None, None]).reshape(-1, ncol)
    b = (y * w.sqrt()).reshape(-1)
    n = int((w.reshape(-1) > 0).sum())
    # residual variance of the unconstrained least squares (rank-revealing, columns normalised)
    cn = A.norm(dim=0).clamp_min(1e-300)
    ls = torch.linalg.lstsq(A / cn, b[:, None], rcond=1e-10, driver="gelsd")
    s2_ls = float((b - (A / cn) @ ls.solution[:, 0]).square().sum()) / max(n - int(ls.rank), 1)
    s2 = max(s2_ls, 1e-10 * float(b.square().sum()) / max(n, 1), 1e-300)
    G, g, c = A.T @ A / s2, A.T @ b / s2, float(b.square().sum()) / s2
    del A
    module = LogCholeskyParameters(phi_init, fixed=fixed_mask)
    J0 = pseudo_inertia(_nearest_consistent(phi_prior))

    def objective(phi, pw=float(prior_weight)):
        f = phi.reshape(-1)
        data = f @ (G @ f) - 2 * (g @ f) + c
        pri = pw * entropic_divergence(pseudo_inertia(phi), J0).sum() if pw > 0 else data.new_zeros(())
        return data, pri

    if optimizer == "newton":
        history, steps, converged = _newton(module, G, g, J0, float(prior_weight), fixed_mask, objective, max_steps,
                                            tol)
    else:
        history, steps, converged = _lbfgs(module, objective, max_steps, tol)
    with torch.no_grad():
        phi = module().detach()
        d, p = objective(phi)
        r = y - torch.einsum("...bk,bk->...", Y, phi)
        rms = r.reshape(-1, nrow).square().mean(0).sqrt()
    fitted = model.with_inertial_parameters(phi.to(model.dtype))
    if not return_info:
        return fitted
    return fitted, FitInfo(phi=phi, parameterization=module, rms=rms, data_loss=float(d), prior_loss=float(p),
                           history=history, n_steps=steps, converged=converged, noise_variance=s2_ls)


def _fixed_mask(model: Model, fixed, who: str) -> torch.Tensor:
    if fixed is None:
        return torch.zeros(model.nb, dtype=torch.bool)
    if isinstance(fixed, (list, tuple)) and fixed and isinstance(fixed[0], str):
        mask = torch.zeros(model.nb, dtype=torch.bool)
        for name in fixed:
            if name not in model.body_names:
                raise ValueError(f"{who}: unknown body {name!r} in fixed; bodies: {', '.join(model.body_names)}")
            mask[model.body_names.index(name)] = True
        return mask
    mask = torch.as_tensor(fixed, dtype=torch.bool)
    if mask.shape != (model.nb,):
        raise ValueError(f"{who}: fixed must be (nb,) = ({model.nb},) bools or a list of body names")
    return mask


def _lbfgs(module, objective, max_steps, tol):
    opt = torch.optim.LBFGS(module.parameters(), lr=1.0, max_iter=100, history_size=50,
                            line_search_fn="strong_wolfe", tolerance_grad=1e-14, tolerance_change=1e-16)

    def closure():
        opt.zero_grad()
        total = sum(objective(module()))
        total.backward()
        return total

    history = []
    with torch.no_grad():
        prev = float(sum(objective(module())))
    for step in range(1, max_steps + 1):
        opt.step(closure)
        with torch.no_grad():
            cur = float(sum(objective(module())))
        history.append(cur)
        if prev - cur <= tol * max(abs(prev), 1e-300):
            return history, step, True
        prev = cur
    return history, max_steps, False


def _pseudo_inertia_basis(dtype) -> torch.Tensor:
    """``E_k = pseudo_inertia(e_k)`` (10, 4, 4): J = sum_k phi_k E_k."""
    return pseudo_inertia(torch.eye(10, dtype=dtype))


def _newton(module, G, g, J0, pw, fixed, objective, max_steps, tol, path=(1e6, 1e5, 1e4, 1e3, 1e2, 1e1, 1.0)):
    """Damped Newton on the convex F in phi along the barrier path ``pw * path``: gradient
    ``2 (G phi - g) + w E^T (J0^-1 - J^-1)``, Hessian ``2 G + w [tr(J^-1 E_k J^-1 E_l)]`` per body
    (``J = sum_k phi_k E_k``); Armijo backtracking that keeps every pseudo-inertia positive definite. Each
    weight but the last stops at a decrement of 1e-6 relative to F; the last at ``tol`` (relative). The
    result is loaded into ``module`` (its log-Cholesky theta)."""
    free = (~fixed).repeat_interleave(10)
    E = _pseudo_inertia_basis(G.dtype)
    J0inv = torch.linalg.inv(J0)

    def consistent(phi):
        return bool((torch.linalg.cholesky_ex(pseudo_inertia(phi))[1] == 0).all())

    phi = module().detach().clone()
    history, steps, converged = [], 0, False
    with torch.no_grad():
        for k, factor in enumerate(path):
            w = pw * factor
            last = k == len(path) - 1
            F = lambda p: float(sum(objective(p, w)))
            f = F(phi)
            while steps < max_steps:
                steps += 1
                Jinv = torch.linalg.inv(pseudo_inertia(phi))
                grad = 2 * (G @ phi.reshape(-1) - g) + w * torch.einsum("kij,bij->bk", E, J0inv - Jinv).reshape(-1)
                JE = Jinv[:, None] @ E  # (nb, 10, 4, 4)
                H = 2 * G + w * torch.block_diag(*torch.einsum("bkij,blji->bkl", JE, JE))
                Hf = H[free][:, free]
                dphi = torch.zeros_like(grad)
                dphi[free] = -torch.linalg.solve(0.5 * (Hf + Hf.T), grad[free])
                decrement = float(-(grad @ dphi))
                if not decrement > (tol if last else 1e-6) * max(abs(f), 1.0):
                    converged = last
                    break
                dphi = dphi.reshape(phi.shape)
                t, ft = 1.0, math.inf
                while t > 1e-12:
                    trial = phi + t * dphi
                    if consistent(trial):
                        ft = F(trial)
                        if ft <= f - 0.25 * t * decrement:
                            break
                    t *= 0.5
                if not ft < f:  # no decrease left: this weight's minimum to rounding
                    converged = last
                    break
                phi, f = trial, ft
                if last:
                    history.append(f)
    module.theta.data.copy_(log_cholesky_from_parameters(phi))
    return history, steps, converged
