"""Balance constraints: the ZMP (Eq. 40) inside a convex support polygon, box limits on the external
wrench (Eq. 39). Both need ``qd`` and ``qdd``."""
from __future__ import annotations

import numpy as np
import torch

from ..model import Model
from .base import Context, Term
from .limits import BoxBounds

__all__ = ["ZMPSupport", "WrenchLimit", "check_polygon"]


def check_polygon(polygon, who: str) -> np.ndarray:
    """A strictly convex counter-clockwise polygon ``(k, 2)``, or a ValueError saying what is wrong."""
    P = np.asarray(polygon, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 2 or P.shape[0] < 3:
        raise ValueError(f"{who}: polygon must have shape (k, 2) with k >= 3, got {P.shape}")
    if not np.isfinite(P).all():
        raise ValueError(f"{who}: polygon contains non-finite values")
    E = np.roll(P, -1, 0) - P
    if (np.linalg.norm(E, axis=1) == 0).any():
        raise ValueError(f"{who}: polygon has repeated consecutive vertices")
    cross = E[:, 0] * np.roll(E, -1, 0)[:, 1] - E[:, 1] * np.roll(E, -1, 0)[:, 0]
    area2 = float((P[:, 0] * np.roll(P, -1, 0)[:, 1] - P[:, 1] * np.roll(P, -1, 0)[:, 0]).sum())
    if (cross < 0).all():
        raise ValueError(f"{who}: polygon is clockwise; give its vertices counter-clockwise (reverse them)")
    if not (cross > 0).all() or area2 <= 0:
        raise ValueError(f"{who}: polygon is not strictly convex (turns at vertices "
                         f"{np.flatnonzero(cross <= 0).tolist()} are not left turns)")
    # a polygon that winds around more than once also has only left turns
    ang = np.arctan2(E[:, 1], E[:, 0])
    turn = np.mod(np.diff(np.append(ang, ang[0])), 2 * np.pi).sum()
    if turn > 2 * np.pi + 1e-9:
        raise ValueError(f"{who}: polygon is self-intersecting (winds {turn / (2 * np.pi):.0f} times)")
    return P


class ZMPSupport(Term):
    """ZMP inside the convex CCW ``polygon (k, 2)`` shrunk by ``margin``: per edge ``a -> b`` with outward
    unit normal ``n``, ``g = n . (zmp - a) + margin``, flattened from ``(*batch, T, k)``."""

    name = who = "ZMPSupport"

    def __init__(self, model: Model, polygon, plane_height: float = 0.0, margin: float = 0.0):
        P = check_polygon(polygon, self.who)
        E = np.roll(P, -1, 0) - P
        N = np.stack((E[:, 1], -E[:, 0]), 1) / np.linalg.norm(E, axis=1, keepdims=True)
        self.model = model
        self.polygon = torch.as_tensor(P)
        self.normals = torch.as_tensor(N)
        self.offsets = torch.as_tensor((N * P).sum(1))
        self.plane_height = float(plane_height)
        self.margin = float(margin)

    def residual(self, ctx: Context) -> torch.Tensor:
        """``g = n . (zmp - a) + margin`` per time sample and polygon edge, ``(*batch, T * k)``."""
        z = ctx.zmp(self.plane_height)
        g = z @ self.normals.to(z).T - self.offsets.to(z) + self.margin
        return g.reshape(g.shape[:-2] + (-1,))


class WrenchLimit(Term):
    """``lower <= F_ex <= upper`` component-wise on the external wrench ``[f; n]`` (world, about the origin);
    ``+-inf`` disables a bound. ``g = [F - upper, lower - F]`` on the finite bounds, flattened over time."""

    name = who = "WrenchLimit"

    def __init__(self, model: Model, lower, upper):
        lo, up = (np.asarray(x, dtype=np.float64) for x in (lower, upper))
        for nm, x in (("lower", lo), ("upper", up)):
            if x.shape != (6,):
                raise ValueError(f"{self.who}: {nm} must have shape (6,), got {x.shape}")
            if np.isnan(x).any():
                raise ValueError(f"{self.who}: {nm} contains NaN")
        if (lo > up).any():
            raise ValueError(f"{self.who}: lower > upper at components {np.flatnonzero(lo > up).tolist()}")
        self.model = model
        self.bounds = BoxBounds(lo, up)

    def residual(self, ctx: Context) -> torch.Tensor:
        """``[F - upper, lower - F]`` on the finite bounds per time sample, ``(*batch, T * k)``."""
        g = self.bounds.residual(ctx.wrench)
        return g.reshape(g.shape[:-2] + (-1,))
