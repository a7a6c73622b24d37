"""Via points: a point fixed in a link passes within ``tol`` of a target at one time sample."""
from __future__ import annotations

import numpy as np
import torch

from ..model import Model
from .base import Context, Term, as_offset, link_index

__all__ = ["ViaPoint", "safe_norm"]


def safe_norm(x: torch.Tensor) -> torch.Tensor:
    """``|x|`` over the last axis whose gradient at ``x = 0`` is 0 instead of NaN."""
    s = x.square().sum(-1)
    pos = s > 0
    return torch.where(pos, torch.sqrt(torch.where(pos, s, torch.ones_like(s))), torch.zeros_like(s))


class ViaPoint(Term):
    """``g = |p(t_i) - target| - tol`` (``(*batch, 1)``), ``p = p_link + R_link offset`` from the CMTM
    forward kinematics (Eq. 10). ``time_index`` may be negative (from the end); ``target`` is (3,) or
    broadcastable to ``(*batch, 3)``."""

    name = who = "ViaPoint"

    def __init__(self, model: Model, link: str, offset, time_index: int, target, tol: float = 1e-3):
        self.model = model
        self.link = link
        self.link_i = link_index(model, link, self.who)
        self.offset = as_offset(offset, self.who)
        if not isinstance(time_index, (int, np.integer)) or isinstance(time_index, bool):
            raise TypeError(f"{self.who}: time_index must be an int, got {type(time_index).__name__}")
        self.time_index = int(time_index)
        self.target = torch.as_tensor(target, dtype=torch.float64) if not isinstance(target, torch.Tensor) \
            else target
        if self.target.shape[-1:] != (3,):
            raise ValueError(f"{self.who}: target must have shape (..., 3), got {tuple(self.target.shape)}")
        if not bool(torch.isfinite(self.target).all()):
            raise ValueError(f"{self.who}: target contains non-finite values")
        if not (tol >= 0):
            raise ValueError(f"{self.who}: tol must be >= 0, got {tol}")
        self.tol = float(tol)

    def residual(self, ctx: Context) -> torch.Tensor:
        """``|p(t_i) - target| - tol``, ``(*batch, 1)``."""
        T = ctx.T
        if not -T <= self.time_index < T:
            raise ValueError(f"{self.who}: time_index {self.time_index} out of range for T = {T} samples")
        p = ctx.points([self.link_i], self.offset[None])[..., self.time_index, 0, :]
        return (safe_norm(p - self.target.to(p)) - self.tol)[..., None]
