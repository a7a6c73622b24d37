"""Smoothness cost: mean squared joint acceleration (order 2) or jerk (order 3)."""
from __future__ import annotations

import math

from .base import Context, Cost

__all__ = ["Smoothness"]


class Smoothness(Cost):
    """``weight * mean(x^2)`` over time and joints, ``x = qdd`` (order 2) or ``qddd`` (order 3, from
    ``Context(..., qddd=...)``). ``residual`` is ``sqrt(weight / (T n)) x`` flattened, so that
    ``penalty = sum residual^2`` (a least-squares form for Gauss-Newton solvers)."""

    name = who = "Smoothness"

    def __init__(self, order: int = 2, weight: float = 1.0):
        if order not in (2, 3):
            raise ValueError(f"{self.who}: order must be 2 (acceleration) or 3 (jerk), got {order!r}")
        if not (weight >= 0 and math.isfinite(weight)):
            raise ValueError(f"{self.who}: weight must be finite and >= 0, got {weight}")
        self.order, self.weight = int(order), float(weight)

    def residual(self, ctx: Context):
        """``sqrt(weight / (T n)) x`` flattened over time and joints, ``(*batch, T * n)``."""
        attr = "qdd" if self.order == 2 else "qddd"
        ctx.require(attr, who=self.who)
        x = getattr(ctx, attr)
        x = x.reshape(x.shape[:-2] + (-1,))
        if x.shape[-1] == 0:
            return x
        return x * math.sqrt(self.weight / x.shape[-1])
