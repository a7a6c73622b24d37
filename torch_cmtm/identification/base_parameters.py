"""Base parameters: the combinations of the standard parameters that the regressor can identify.

The regressor ``Y`` (rows x nb*10, stacked over states) has a column space of dimension ``n_base``, fixed
by the kinematic tree alone: some parameters never act (a fixed base's body 0 in the torque regressor),
some act only in fixed combinations (a revolute joint's I_xx and I_yy about its own axis...). Gautier's
numerical method: QR with column pivoting of ``Y`` stacked over random states,
``Y P = Q [R_1 R_2]`` with ``R_1`` (n_base x n_base) upper triangular, the numerical rank ``n_base`` the
number of ``|R_ii|`` above ``tol |R_11|`` (columns scaled to unit norm first, so that the tolerance does
not depend on units). The pivoted columns ``P_1`` are the *independent* parameters; every other column is a
fixed linear combination of them, ``Y_2 = Y_1 X`` with ``X = R_1^-1 R_2`` (rescaled), so for every state::

    Y phi = Y_1 beta,    beta = K phi,    K[:, P_1] = E,  K[:, P_2] = X,

``beta`` being the base parameters (each independent parameter plus the dependent ones it absorbs).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import List, Optional

import numpy as np
import torch

from ..model import FREE, PRISMATIC, REVOLUTE, SPHERICAL, Model
from .parameters import parameter_names
from .regressor import REGRESSOR_KINDS, regressor

__all__ = ["BaseParameters", "base_parameters", "random_states"]


def random_states(model: Model, n: int, seed: int = 0, dtype: torch.dtype = torch.float64):
    """``n`` random states ``(q, qd, qdd)`` of ``model``: revolute/prismatic coordinates uniform within their
    finite limits (else in [-pi, pi] / [-1, 1]), spherical and free rotations uniform rotation vectors of
    angle < pi, free positions in [-1, 1]^3; velocities and accelerations standard normal. Seeded."""
    g = torch.Generator().manual_seed(int(seed))
    q = torch.zeros(n, model.nq, dtype=torch.float64)
    lo, hi = model.lower.detach().cpu().double(), model.upper.detach().cpu().double()
    u = lambda *s: torch.rand(*s, generator=g, dtype=torch.float64)

    def rotvec(k):
        ax = torch.randn(k, 3, generator=g, dtype=torch.float64)
        return ax / ax.norm(dim=-1, keepdim=True) * (u(k, 1) * (math.pi - 1e-3))

    for b in range(model.nb):
        t, s = model.jtype[b], model.q_start[b]
        if t in (REVOLUTE, PRISMATIC):
            span = math.pi if t == REVOLUTE else 1.0
            a, c = max(float(lo[s]), -span), min(float(hi[s]), span)
            if not a < c:
                a, c = float(lo[s]), float(hi[s]) if float(hi[s]) > float(lo[s]) else float(lo[s]) + 1.0
            q[:, s] = a + (c - a) * u(n)
        elif t == SPHERICAL:
            q[:, s:s + 3] = rotvec(n)
        elif t == FREE:
            q[:, s:s + 3] = 2 * u(n, 3) - 1
            q[:, s + 3:s + 6] = rotvec(n)
    qd = torch.randn(n, model.nv, generator=g, dtype=torch.float64)
    qdd = torch.randn(n, model.nv, generator=g, dtype=torch.float64)
    return tuple(x.to(dtype=dtype, device=model.device) for x in (q, qd, qdd))


@dataclass
class BaseParameters:
    """The identifiable combinations of a model's standard parameters for one regressor kind.

    Fields:

        - ``kind``: ``"torque"``, ``"wrench"`` or ``"both"``.
        - ``columns``: (n_base,) long, indices into the flattened nb*10 parameters of the independent columns
          (ascending).
        - ``K``: (n_base, nb*10) float64: ``beta = K @ phi.flatten()`` and ``Y.flatten(-2) == Y.flatten(-2)[...,
          columns] @ K`` for every state.
        - ``n_base``: number of base parameters (the numerical rank).
        - ``names``: name of each base parameter: its independent column's ``"<body>.<parameter>"``.
        - ``expressions``: ``"beta_k = ..."`` for each base parameter, in the standard parameters' names.
        - ``unidentifiable``: names of the parameters that never act (columns zero to rounding: norm below 1e-10
          times the largest column norm).
        - ``r_diag``: the pivoted ``|R_ii| / |R_11|`` (all nb*10 of them): the rank gap is between entries
          ``n_base - 1`` and ``n_base``.
        - ``tol``: the relative tolerance used; n_samples, seed: the random states used.
    """
    kind: str
    columns: torch.Tensor
    K: torch.Tensor
    n_base: int
    names: List[str]
    expressions: List[str]
    unidentifiable: List[str]
    r_diag: torch.Tensor
    tol: float
    n_samples: int
    seed: int
    parameter_names: List[str] = field(repr=False, default_factory=list)

    def beta(self, phi: torch.Tensor) -> torch.Tensor:
        """The base parameters ``K @ phi.flatten(-2)`` (..., n_base) of standard parameters (..., nb, 10)."""
        K = self.K.to(dtype=phi.dtype, device=phi.device)
        return phi.flatten(-2) @ K.T

    def reduce(self, Y: torch.Tensor) -> torch.Tensor:
        """The base regressor ``Y.flatten(-2)[..., columns]`` (..., rows, n_base) of a full regressor
        (..., rows, nb, 10)."""
        return Y.flatten(-2).index_select(-1, self.columns.to(Y.device))

    def describe(self, coefficients: torch.Tensor, top: int = 4) -> str:
        """A combination ``sum_k c_k beta_k`` of the base parameters (n_base,), its ``top`` largest terms named."""
        c = coefficients.detach().double().cpu()
        c = c / c.abs().max().clamp_min(1e-300)
        order = torch.argsort(c.abs(), descending=True)[:top]
        return " ".join(f"{float(c[k]):+.3g}*[{self.names[int(k)]}]" for k in order if abs(float(c[k])) > 1e-3)


def _expression(k: int, col: int, row: np.ndarray, names: List[str], tol: float = 1e-10) -> str:
    terms = [names[col]]
    for j in np.nonzero(np.abs(row) > tol)[0]:
        if j == col:
            continue
        terms.append(f"{row[j]:+.6g}*{names[j]}")
    return f"beta_{k} = " + " ".join(terms)


def base_parameters(model: Model, kind: str = "torque", n_samples: Optional[int] = None, seed: int = 0,
                    tol: float = 1e-8, gravity=None) -> BaseParameters:
    """The base parameters of ``model`` for the regressor ``kind`` (``"torque"``, ``"wrench"`` or ``"both"``),
    by QR with column pivoting of the regressor stacked over ``n_samples`` random states (Gautier's method).

    ``n_samples`` defaults to enough states for four times as many rows as columns (at least 20);
    the QR (``scipy.linalg.qr(pivoting=True)``) runs on ``torch.get_num_threads()`` BLAS threads;
    ``tol`` is the rank tolerance relative to the largest ``|R_ii|`` of the unit-norm columns; ``seed``
    seeds :func:`random_states`. Floating and fixed bases alike (a floating base's torque regressor and
    its wrench regressor differ by the joints' rows only).

    >>> import torch_cmtm as tc
    >>> b = tc.ModelBuilder()
    >>> _ = b.add_link("base").add_link("arm", mass=2.0, com=(0.0, 0.0, 0.5))
    >>> _ = b.add_joint("j", "revolute", "base", "arm", axis=(0, 1, 0))
    >>> bp = tc.base_parameters(b.build())
    >>> bp.n_base, bp.names          # a pendulum about y: m c_x, m c_z (gravity) and I_yy
    (3, ['arm.mcx', 'arm.mcz', 'arm.Iyy'])
    """
    if not isinstance(model, Model):
        raise TypeError(f"base_parameters: expected a torch_cmtm.Model, got {type(model).__name__}")
    if kind not in REGRESSOR_KINDS:
        raise ValueError(f"base_parameters: kind must be one of {REGRESSOR_KINDS}, got {kind!r}")
    if not (isinstance(tol, (int, float)) and 0 < tol < 1):
        raise ValueError(f"base_parameters: tol must be a float in (0, 1), got {tol!r}")
    ncol = model.nb * 10
    rows = {"torque": model.nv, "wrench": 6, "both": model.nv + 6}[kind]
    if rows == 0:
        raise ValueError(f"base_parameters: model {model.name!r} has no dof: the torque regressor is empty")
    if n_samples is None:
        n_samples = max(20, math.ceil(4 * ncol / rows))
    if not (isinstance(n_samples, int) and n_samples >= 1):
        raise ValueError(f"base_parameters: n_samples must be a positive int, got {n_samples!r}")
    m64 = model.to(dtype=torch.float64, device="cpu") if (model.dtype, model.device.type) != (torch.float64, "cpu") \
        else model
    q, qd, qdd = random_states(m64, n_samples, seed)
    with torch.no_grad():
        Y = regressor(m64, q, qd, qdd, kind, gravity, who="base_parameters").flatten(-2).reshape(-1, ncol)
    Yn = Y.numpy()
    norms = np.linalg.norm(Yn, axis=0)
    # columns at rounding level (a parameter that never acts, up to the roundoff of the kinematics) are zero
    zero = norms <= 1e-10 * norms.max() if norms.size and norms.max() > 0 else np.ones(ncol, dtype=bool)
    scale = np.where(zero, 1.0, norms)
    import scipy.linalg
    from threadpoolctl import threadpool_limits
    # scipy's BLAS threads follow torch's intra-op thread count (an oversubscribed multithreaded BLAS is slower
    # than one thread by orders of magnitude on a loaded machine)
    with threadpool_limits(torch.get_num_threads(), user_api="blas"):
        _, R, piv = scipy.linalg.qr(np.where(zero, 0.0, Yn / scale), mode="economic", pivoting=True)
    d = np.abs(np.diag(R))
    d = np.concatenate((d, np.zeros(ncol - d.shape[0])))
    r_diag = d / d[0] if d[0] > 0 else d
    n_base = int(np.sum(r_diag > tol))
    p1, p2 = piv[:n_base], piv[n_base:]
    K = np.zeros((n_base, ncol))
    K[np.arange(n_base), p1] = 1.0
    if n_base and p2.size:
        X = scipy.linalg.solve_triangular(R[:n_base, :n_base], R[:n_base, n_base:])
        K[:, p2] = (X / scale[p1][:, None]) * scale[p2][None, :]
    order = np.argsort(p1)
    cols, K = p1[order], K[order]
    names = parameter_names(model)
    return BaseParameters(
        kind=kind, columns=torch.as_tensor(cols, dtype=torch.long), K=torch.as_tensor(K), n_base=n_base,
        names=[names[c] for c in cols], expressions=[_expression(k, int(c), K[k], names) for k, c in enumerate(cols)],
        unidentifiable=[names[j] for j in np.nonzero(zero)[0]], r_diag=torch.as_tensor(r_diag), tol=float(tol),
        n_samples=n_samples, seed=int(seed), parameter_names=names)
