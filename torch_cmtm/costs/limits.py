"""Box limits on joint torques (Eq. 36's ``tau``), joint positions and joint velocities.

Limits are given as a float (every joint except a floating base's free joint), a per-coordinate vector
``(nv,)`` (``+-inf``: no limit), a ``{joint_name: float or (n_j,)}`` dict (unnamed joints unlimited) or
``None`` (the model's URDF limits). Only finite limits produce constraint components; the residual of a
trajectory ``(*batch, T, n)`` is the per-sample residual flattened time-major into ``(*batch, T * k)``.
"""
from __future__ import annotations

import numpy as np
import torch

from ..model import FREE, Model
from .base import Context, Term

__all__ = ["TorqueLimit", "JointPositionLimit", "JointVelocityLimit", "per_coordinate", "BoxBounds"]


def per_coordinate(model: Model, value, default: torch.Tensor, fill: float, who: str) -> np.ndarray:
    """Expand a limit specification to a float64 vector over the ``nv`` coordinates.

    ``fill`` is the value of coordinates a dict leaves out (``inf`` or ``-inf``)."""
    n = model.nv
    free = np.zeros(n, dtype=bool)
    for b in range(model.nb):
        if model.jtype[b] == FREE:
            free[model.q_start[b]:model.q_start[b] + 6] = True
    if value is None:
        out = default.detach().cpu().double().numpy().copy()
    elif isinstance(value, dict):
        out = np.full(n, fill)
        for name, v in value.items():
            if name not in model.joint_names:
                raise ValueError(f"{who}: unknown joint {name!r}; joints of {model.name!r}: "
                                 f"{', '.join(model.joint_names)}")
            s = model.q_slice(name)
            arr = np.asarray(v, dtype=np.float64)
            k = s.stop - s.start
            if arr.shape not in ((), (k,)):
                raise ValueError(f"{who}: limit of joint {name!r} must be a float or shape ({k},), "
                                 f"got shape {arr.shape}")
            out[s] = arr
    elif np.ndim(value) == 0:
        out = np.full(n, float(value))
        out[free] = fill
    else:
        arr = np.asarray(value.detach().cpu() if isinstance(value, torch.Tensor) else value, dtype=np.float64)
        if arr.shape != (n,):
            raise ValueError(f"{who}: limit must be a float, a dict or shape ({n},) (nv of {model.name!r}), "
                             f"got shape {arr.shape}")
        out = arr.copy()
    if np.isnan(out).any():
        raise ValueError(f"{who}: limit contains NaN")
    return out


class BoxBounds:
    """``lower <= x <= upper`` on the last dim of x; only finite bounds give components: the residual is
    ``[x - upper, lower - x]`` on those, (..., k)."""

    def __init__(self, lo: np.ndarray, up: np.ndarray):
        self.up_index = torch.as_tensor(np.flatnonzero(np.isfinite(up)), dtype=torch.long)
        self.lo_index = torch.as_tensor(np.flatnonzero(np.isfinite(lo)), dtype=torch.long)
        self.upper = torch.as_tensor(up[np.isfinite(up)])
        self.lower = torch.as_tensor(lo[np.isfinite(lo)])

    def residual(self, x: torch.Tensor) -> torch.Tensor:
        """``[x - upper, lower - x]`` on the finite bounds, ``(..., k)``."""
        gu = x.index_select(-1, self.up_index.to(x.device)) - self.upper.to(x)
        gl = self.lower.to(x) - x.index_select(-1, self.lo_index.to(x.device))
        return torch.cat((gu, gl), -1)


def _flat(g: torch.Tensor) -> torch.Tensor:
    """(*batch, T, k) -> (*batch, T * k)."""
    return g.reshape(g.shape[:-2] + (-1,))


class _SymmetricLimit(Term):
    """``g = |x| - limit`` on the coordinates with a finite limit."""

    who = "limit"

    def __init__(self, model: Model, limit, default: torch.Tensor):
        lim = per_coordinate(model, limit, default, np.inf, self.who)
        if (lim < 0).any():
            raise ValueError(f"{self.who}: limits must be >= 0, got {lim[lim < 0]}")
        self.model = model
        self.index = torch.as_tensor(np.flatnonzero(np.isfinite(lim)), dtype=torch.long)
        self.limit = torch.as_tensor(lim[np.isfinite(lim)])

    def _values(self, ctx: Context) -> torch.Tensor:
        raise NotImplementedError

    def residual(self, ctx: Context) -> torch.Tensor:
        """``|x_i| - limit_i`` on the limited coordinates per time sample, ``(*batch, T * k)``."""
        x = self._values(ctx)
        idx = self.index.to(x.device)
        return _flat(x.index_select(-1, idx).abs() - self.limit.to(x))


class TorqueLimit(_SymmetricLimit):
    """``|tau_i| <= limit_i`` with ``tau`` from inverse dynamics (Eq. 36). Needs ``qd`` and ``qdd``.

    A float limit applies to every joint but a floating base's free joint (its "torque" is the base wrench)."""

    name = who = "TorqueLimit"

    def __init__(self, model: Model, limit=None):
        super().__init__(model, limit, model.effort_limit)

    def _values(self, ctx):
        return ctx.tau


class JointVelocityLimit(_SymmetricLimit):
    """``|qd_i| <= limit_i`` (spherical/free joints: components of their local velocities)."""

    name = who = "JointVelocityLimit"

    def __init__(self, model: Model, limit=None):
        super().__init__(model, limit, model.velocity_limit)

    def _values(self, ctx):
        ctx.require("qd", who=self.who)
        return ctx.qd


class JointPositionLimit(Term):
    """``lower_i <= q_i <= upper_i``: ``g = [q - upper, lower - q]`` on the finite bounds (rotation-vector
    components for spherical/free joints). ``None``: the model's limits."""

    name = who = "JointPositionLimit"

    def __init__(self, model: Model, lower=None, upper=None):
        lo = per_coordinate(model, lower, model.lower, -np.inf, self.who)
        up = per_coordinate(model, upper, model.upper, np.inf, self.who)
        if (lo > up).any():
            i = int(np.flatnonzero(lo > up)[0])
            raise ValueError(f"{self.who}: lower > upper at coordinate {i} ({lo[i]} > {up[i]})")
        self.model = model
        self.bounds = BoxBounds(lo, up)

    def residual(self, ctx: Context) -> torch.Tensor:
        """``[q - upper, lower - q]`` on the finite bounds per time sample, ``(*batch, T * k)``."""
        return _flat(self.bounds.residual(ctx.q))
