"""Least-squares identification of the base parameters, and the regressor's condition number.

Data: states ``(q, qd, qdd)`` (..., n) and measured joint torques ``tau`` (..., nv) and/or external wrenches
``wrench`` (..., 6) (world frame about the origin, as :func:`torch_cmtm.external_wrench`), every leading
index one sample. The stacked base regressor ``W = [Y_1(x_1); Y_1(x_2); ...]`` (rows: samples x channels,
columns: the base parameters of :func:`torch_cmtm.base_parameters`) gives ``y = W beta + noise``; the
weighted least-squares estimate and its usual statistics (e.g. Gautier 1997; Swevers et al. 1997) are::

    beta = (W^T D W)^-1 W^T D y,   sigma^2 = |r|_D^2 / (rows - n_base),   cov(beta) = sigma^2 (W^T D W)^-1,

``D`` the diagonal weights, ``r = y - W beta`` the residual; the relative standard deviation
``std(beta_k) / |beta_k|`` (``100x`` it is the literature's %sigma) says how well each base parameter is
identified. The condition number of the (column-scaled) ``W`` measures how well a trajectory excites the
parameters: the persistently exciting trajectory of the seed's section 3.2 minimises it.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Optional, Union

import torch

from ..model import Model
from .base_parameters import BaseParameters, base_parameters
from .regressor import regressor

__all__ = ["IdentificationError", "IdentificationResult", "identify_base_parameters", "regressor_condition_number"]


class IdentificationError(ValueError):
    """The data do not determine the base parameters (a rank-deficient stacked regressor)."""


def _kind_of(tau, wrench, who: str) -> str:
    if tau is None and wrench is None:
        raise ValueError(f"{who}: give the measured joint torques (tau=...) and/or external wrenches (wrench=...)")
    return "both" if (tau is not None and wrench is not None) else ("torque" if tau is not None else "wrench")


def _base_for(model: Model, base: Optional[BaseParameters], kind: str, who: str) -> BaseParameters:
    if base is None:
        return base_parameters(model, kind)
    if not isinstance(base, BaseParameters):
        raise TypeError(f"{who}: base must be a BaseParameters (torch_cmtm.base_parameters), got {type(base).__name__}")
    if base.K.shape[-1] != model.nb * 10:
        raise ValueError(f"{who}: base has {base.K.shape[-1]} parameter columns but the model has nb * 10 = "
                         f"{model.nb * 10}")
    if base.kind != kind:
        raise ValueError(f"{who}: base was computed for the {base.kind!r} regressor but the data are {kind!r} "
                         f"(call torch_cmtm.base_parameters(model, kind={kind!r}))")
    return base


def _measurements(model: Model, Y: torch.Tensor, tau, wrench, who: str) -> torch.Tensor:
    """The measurements (..., rows) in the row order of the regressor Y (..., rows, nb, 10), float64."""
    parts, batch = [], tuple(Y.shape[:-3])
    for name, x, n in (("tau", tau, model.nv), ("wrench", wrench, 6)):
        if x is None:
            continue
        x = torch.as_tensor(x, dtype=torch.float64, device=Y.device) if not isinstance(x, torch.Tensor) else x
        if tuple(x.shape) != batch + (n,):
            raise ValueError(f"{who}: {name} has shape {tuple(x.shape)}, expected {batch + (n,)} "
                             "(one row per state)")
        if not bool(torch.isfinite(x).all()):
            raise ValueError(f"{who}: {name} contains non-finite values (NaN or inf)")
        parts.append(x.detach().to(torch.float64))
    return torch.cat(parts, -1)


def _weights(weights, y: torch.Tensor, who: str) -> torch.Tensor:
    if weights is None:
        return torch.ones_like(y)
    w = torch.as_tensor(weights, dtype=torch.float64, device=y.device)
    try:
        w = torch.broadcast_to(w, y.shape)
    except RuntimeError as e:
        raise ValueError(f"{who}: weights of shape {tuple(w.shape)} do not broadcast to the measurements "
                         f"{tuple(y.shape)} (e.g. one weight per channel, shape ({y.shape[-1]},))") from e
    if not bool(torch.isfinite(w).all()) or bool((w < 0).any()):
        raise ValueError(f"{who}: weights must be finite and non-negative")
    return w


@dataclass
class IdentificationResult:
    """Outcome of :func:`identify_base_parameters`.

    Fields:

        - ``beta``: (n_base,) the estimated base parameters (``base.names`` order).
        - ``std``: (n_base,) their standard deviations ``sqrt(diag(sigma^2 (W^T D W)^-1))``.
        - ``relative_std``: (n_base,) ``std / |beta|`` (100x: the literature's %sigma).
        - ``covariance``: (n_base, n_base) ``sigma^2 (W^T D W)^-1``.
        - ``residual``: the measurements minus the prediction, shaped like the measurements (..., rows).
        - ``rms``: (rows,) root-mean-square residual of every channel (torque rows, then wrench rows).
        - ``sigma2``: the residual variance estimate ``|r|_D^2 / (n_rows - n_base)``.
        - ``condition_number``: of the column-normalised, weighted stacked base regressor.
        - ``singular_values``: of that matrix (descending).
        - ``rank``: its numerical rank (``n_base`` unless the data are rank deficient and ``on_rank_deficient="warn"``).
        - ``base``: the :class:`BaseParameters` used; kind: ``"torque"``, ``"wrench"`` or ``"both"``.
    """
    beta: torch.Tensor
    std: torch.Tensor
    relative_std: torch.Tensor
    covariance: torch.Tensor
    residual: torch.Tensor
    rms: torch.Tensor
    sigma2: float
    condition_number: float
    singular_values: torch.Tensor
    rank: int
    base: BaseParameters
    kind: str

    def predict(self, model: Model, q, qd, qdd, gravity=None) -> torch.Tensor:
        """The measurements predicted by ``beta`` for states (..., n): (..., rows) in float64."""
        Y = regressor(model, q, qd, qdd, self.kind, gravity, who="IdentificationResult.predict")
        return self.base.reduce(Y.detach().to(torch.float64)) @ self.beta.to(Y.device)


def identify_base_parameters(model: Model, q, qd, qdd, tau=None, wrench=None, weights=None,
                             base: Optional[BaseParameters] = None, gravity=None, rcond: float = 1e-10,
                             on_rank_deficient: str = "raise") -> IdentificationResult:
    """Weighted least-squares estimate of the base parameters from measured torques and/or wrenches.

    Args:
        model: the kinematic model (its inertial parameters are not used).
        q, qd, qdd: the states (..., nq), (..., nv), (..., nv); every leading index is one sample.
        tau: measured joint torques (..., nv) (a floating base's first 6: the base wrench in the base frame).
        wrench: measured external wrenches (..., 6), world frame about the origin (Eq. 39). With both, the
            torque and wrench rows are stacked (kind ``"both"``).
        weights: non-negative weights broadcastable to the measurements (..., rows), e.g. ``1 / sigma_j^2``
            per channel (rows: the torques, then the wrench).
        base: :func:`torch_cmtm.base_parameters` of the same kind (computed here when None).
        rcond: numerical rank tolerance, relative to the largest singular value of the column-normalised
            weighted regressor.
        on_rank_deficient: ``"raise"`` (an :class:`IdentificationError`) or ``"warn"`` (a warning, and the
            minimum-norm estimate in the excited directions, with infinite standard deviations).

    Rank-deficient data (a base parameter combination the trajectory does not excite) are reported with the
    numerical rank and the unexcited combinations, never solved silently.
    """
    who = "identify_base_parameters"
    if on_rank_deficient not in ("raise", "warn"):
        raise ValueError(f"{who}: on_rank_deficient must be 'raise' or 'warn', got {on_rank_deficient!r}")
    kind = _kind_of(tau, wrench, who)
    with torch.no_grad():
        Y = regressor(model, q, qd, qdd, kind, gravity, who=who)
    y = _measurements(model, Y, tau, wrench, who)
    base = _base_for(model, base, kind, who)
    Wb = base.reduce(Y.to(torch.float64))  # (..., rows, n_base)
    rows_shape = y.shape
    w = _weights(weights, y, who)
    A = (Wb * w.sqrt()[..., None]).reshape(-1, base.n_base)
    b = (y * w.sqrt()).reshape(-1)
    n_rows = int((w.reshape(-1) > 0).sum())
    if n_rows < base.n_base:
        raise IdentificationError(f"{who}: {n_rows} weighted measurement rows cannot determine {base.n_base} base "
                                  "parameters: give more samples")
    norms = A.norm(dim=0)
    scale = torch.where(norms > 0, norms, torch.ones_like(norms))
    # QR of [A / scale, b] = Q [[R, z], [0, rho]] (z = Q^T b), then the SVD of the small R: the singular values
    # of the normalised regressor and the least-squares solution without forming Q
    n = base.n_base
    Raug = torch.linalg.qr(torch.cat((A / scale, b[:, None]), -1), mode="r").R
    U, s, Vh = torch.linalg.svd(Raug[:n, :n])
    z = Raug[:n, n]
    rank = int((s > rcond * s[0]).sum()) if s.numel() and float(s[0]) > 0 else 0
    if rank < base.n_base:
        combos = [base.describe(Vh[k] / scale) for k in range(rank, base.n_base)]
        msg = (f"{who}: the data do not excite every base parameter: numerical rank {rank} of {base.n_base} "
               f"(rcond {rcond:g}); unexcited combinations of base parameters: "
               + "; ".join(combos[:8]) + (f"; ... ({len(combos)} in all)" if len(combos) > 8 else "")
               + ". Use a more exciting trajectory (torch_cmtm.regressor_condition_number) or more samples.")
        if on_rank_deficient == "raise":
            raise IdentificationError(msg)
        warnings.warn(msg, stacklevel=2)
    inv_s = torch.where(torch.arange(s.numel(), device=s.device) < rank, 1.0 / s, torch.zeros_like(s))
    beta = (Vh.T @ (inv_s * (U.T @ z))) / scale
    r = y - (Wb @ beta)
    dof = max(n_rows - base.n_base, 1)
    sigma2 = float(((r * w.sqrt()) ** 2).sum()) / dof
    Vs = Vh.T * inv_s
    cov = sigma2 * (Vs @ Vs.T) / scale[:, None] / scale[None, :]
    std = cov.diagonal().clamp_min(0).sqrt()
    if rank < base.n_base:
        std = torch.full_like(std, math.inf)
    rms = r.reshape(-1, rows_shape[-1]).square().mean(0).sqrt()
    cond = float(s[0] / s[-1]) if float(s[-1]) > 0 else math.inf
    return IdentificationResult(beta=beta, std=std, relative_std=std / beta.abs(), covariance=cov, residual=r,
                                rms=rms, sigma2=sigma2, condition_number=cond, singular_values=s, rank=rank,
                                base=base, kind=kind)


class _Gram(torch.autograd.Function):
    """``A^T A`` with the backward ``A (g + g^T)``: one product with the tall A instead of autograd's two."""

    generate_vmap_rule = True

    @staticmethod
    def forward(A):
        return A.mT @ A

    @staticmethod
    def setup_context(ctx, inputs, output):
        ctx.save_for_backward(inputs[0])

    @staticmethod
    def backward(ctx, g):
        (A,) = ctx.saved_tensors
        return A @ (g + g.mT)


def regressor_condition_number(model: Model, q, qd, qdd, base: Optional[BaseParameters] = None,
                               kind: str = "torque", scaling: Union[str, torch.Tensor] = "unit",
                               smooth: bool = False, temperature: float = 0.05, method: str = "gram",
                               gravity=None) -> torch.Tensor:
    """Condition number of the stacked base regressor of trajectories: the persistent-excitation cost.

    ``q`` ``(*batch, T, nq)``, ``qd``, ``qdd`` ``(*batch, T, nv)``: dim -2 indexes the T samples of one trajectory,
    leading dims independent trajectories; the result is ``(*batch,)``. The matrix is ``W`` (T rows x channels,
    n_base) of the base parameters (``base``, computed for ``kind`` when None), its columns scaled by
    ``scaling``:

    - ``"unit"`` (default): every column divided by its norm over the trajectory (the usual choice in the
      persistently-exciting-trajectory literature: the number no longer depends on the parameters' units);
    - ``"none"``: W as it is;
    - a tensor (n_base,): columns multiplied by it (e.g. nominal base-parameter magnitudes).

    ``smooth=False`` returns ``s_max / s_min`` of W's singular values. ``smooth=True`` returns a smooth upper
    bound of its logarithm for optimisation, the log-sum-exp soft maximum minus the soft minimum of the log
    singular values at ``temperature`` t: ``t logsumexp(log s / t) + t logsumexp(-log s / t)``, between
    ``log(s_max / s_min)`` and that plus ``2 t log n_base``.

    ``method="gram"`` (default) computes the singular values as the square roots of the eigenvalues of the
    column-scaled Gram matrix ``W^T W`` (n_base x n_base: one pass over the tall W, relative rounding about
    ``kappa^2 eps``), falling back to ``torch.linalg.svdvals`` of W itself where that would exceed about 1e-8
    (kappa above about 7e3 in float64, always in float32); ``method="svd"`` always takes the SVD of W (exact
    to rounding, about twice the time, far more for the gradient).

    Differentiable w.r.t. ``q``, ``qd``, ``qdd`` (and so trajectory parameters): the regressor's derivatives
    come from the link-state Jacobians (Eq. 27) through :class:`torch_cmtm.autograd.RegressorFn`, the
    eigenvalues' (or singular values') from ``torch.linalg.eigvalsh`` (``svdvals``), whose backward is
    numerically stable even for repeated values.
    ``s_max / s_min`` itself is not differentiable where the largest or smallest singular value is repeated
    (the gradient is then one of its one-sided values); the smooth variant is differentiable everywhere.
    """
    who = "regressor_condition_number"
    if not isinstance(q, torch.Tensor) or q.dim() < 2:
        raise ValueError(f"{who}: q must be a tensor (*batch, T, nq) with a sample axis at dim -2")
    Y = regressor(model, q, qd, qdd, kind, gravity, who=who)
    base = _base_for(model, base, kind, who)
    Wb = base.reduce(Y)  # (*batch, T, rows, n_base)
    A = Wb.reshape(Wb.shape[:-3] + (-1, base.n_base))
    if A.shape[-2] < base.n_base:
        raise ValueError(f"{who}: {A.shape[-2]} rows (T = {q.shape[-2]} samples) cannot excite {base.n_base} base "
                         "parameters: give more samples")
    # the squared singular values are the eigenvalues of the n_base x n_base Gram matrix, column-scaled there:
    # one pass over the tall matrix (and one in the backward); exact SVD of W itself when the Gram matrix is
    # too ill-conditioned for its eigenvalues to carry the small singular values
    if method not in ("gram", "svd"):
        raise ValueError(f"{who}: method must be 'gram' or 'svd', got {method!r}")
    Gm = _Gram.apply(A) if method == "gram" else None
    if isinstance(scaling, str):
        if scaling == "unit":
            sq = Gm.diagonal(dim1=-2, dim2=-1) if Gm is not None else A.square().sum(-2)
            c = sq.clamp_min(torch.finfo(A.dtype).tiny).rsqrt()
        elif scaling == "none":
            c = None
        else:
            raise ValueError(f"{who}: scaling must be 'unit', 'none' or a (n_base,) tensor, got {scaling!r}")
    else:
        c = torch.as_tensor(scaling, dtype=A.dtype, device=A.device)
        if c.shape != (base.n_base,):
            raise ValueError(f"{who}: a scaling tensor must have shape (n_base,) = ({base.n_base},), "
                             f"got {tuple(c.shape)}")
    exact = Gm is None
    if not exact:
        if c is not None:
            Gm = Gm * c[..., :, None] * c[..., None, :]
        lam = torch.linalg.eigvalsh(Gm).flip(-1)  # descending
        exact = bool((lam[..., -1] <= 1e8 * torch.finfo(A.dtype).eps * lam[..., 0]).any())
    if exact:
        s = torch.linalg.svdvals(A if c is None else A * c[..., None, :])
    else:
        s = lam.sqrt()
    if not smooth:
        return s[..., 0] / s[..., -1]
    if not temperature > 0:
        raise ValueError(f"{who}: temperature must be positive, got {temperature!r}")
    ls = torch.log(s)
    t = float(temperature)
    return t * torch.logsumexp(ls / t, -1) + t * torch.logsumexp(-ls / t, -1)
