"""Obstacle avoidance and self-collision for spheres attached to links.

Each sphere is ``(link, offset (3,), radius)``: centre ``p_link + R_link offset`` from the CMTM forward
kinematics (Eq. 10), so autograd composes the distance gradient with the point's Jacobian.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from ..model import Model
from .base import Context, Term, as_offset, link_index
from .fcl_distance import fcl_signed_distance
from .geometry import Obstacle
from .points import safe_norm

__all__ = ["ObstacleDistance", "SelfCollision", "parse_spheres"]


def parse_spheres(model: Model, spheres, who: str):
    """``[(link, offset, radius)]`` -> (link indices, offsets (P, 3) float64, radii (P,) float64)."""
    if spheres is None or len(spheres) == 0:
        raise ValueError(f"{who}: empty list of (link, offset, radius) spheres")
    idx, offs, rads = [], [], []
    for k, s in enumerate(spheres):
        try:
            link, off, r = s
        except (TypeError, ValueError):
            raise ValueError(f"{who}: sphere {k} must be (link, offset(3,), radius), got {s!r}") from None
        idx.append(link_index(model, link, who))
        offs.append(as_offset(off, f"{who}: sphere {k}"))
        r = float(r)
        if not (np.isfinite(r) and r >= 0):
            raise ValueError(f"{who}: sphere {k} radius must be finite and >= 0, got {r}")
        rads.append(r)
    return idx, torch.stack(offs), torch.tensor(rads, dtype=torch.float64)


class ObstacleDistance(Term):
    """``g = margin - d`` for every (time, sphere, obstacle), flattened from ``(*batch, T, P, O)`` to
    ``(*batch, T * P * O)``; ``d`` is the signed sphere-obstacle distance (negative when penetrating).

    ``backend``: ``"auto"`` (closed form for sphere/capsule/box, python-fcl for meshes), ``"fcl"`` (every
    obstacle through python-fcl, gradient from its nearest points) or ``"closed_form"``.
    """

    name = who = "ObstacleDistance"

    def __init__(self, model: Model, points, obstacles: Sequence[Obstacle], margin: float = 0.0,
                 backend: str = "auto"):
        self.model = model
        self.links, self.offsets, self.radii = parse_spheres(model, points, self.who)
        if obstacles is None or len(obstacles) == 0:
            raise ValueError(f"{self.who}: empty obstacle list")
        for k, ob in enumerate(obstacles):
            if not isinstance(ob, Obstacle):
                raise TypeError(f"{self.who}: obstacle {k} must be a Sphere, Capsule, Box or Mesh, "
                                f"got {type(ob).__name__}")
        if backend not in ("auto", "fcl", "closed_form"):
            raise ValueError(f"{self.who}: backend must be 'auto', 'fcl' or 'closed_form', got {backend!r}")
        if backend == "closed_form" and not all(ob.closed_form for ob in obstacles):
            raise ValueError(f"{self.who}: backend 'closed_form' has no closed form for Mesh obstacles")
        self.obstacles = list(obstacles)
        self.backend = backend
        self.margin = float(margin)

    def distances(self, ctx: Context) -> torch.Tensor:
        """Signed distances ``(*batch, T, P, O)``."""
        c = ctx.points(self.links, self.offsets)
        r = self.radii.to(c)
        cols = [None] * len(self.obstacles)
        via_fcl = [k for k, ob in enumerate(self.obstacles) if self.backend == "fcl" or not ob.closed_form]
        if via_fcl:
            d = fcl_signed_distance(c, r.expand(c.shape[:-1]), [self.obstacles[k] for k in via_fcl])
            for j, k in enumerate(via_fcl):
                cols[k] = d[..., j]
        for k, ob in enumerate(self.obstacles):
            if cols[k] is None:
                cols[k] = ob.signed_distance(c) - r
        return torch.stack(cols, -1)

    def residual(self, ctx: Context) -> torch.Tensor:
        """``margin - d`` for every (time, sphere, obstacle), ``(*batch, T * P * O)``."""
        g = self.margin - self.distances(ctx)
        return g.reshape(g.shape[:-3] + (-1,))


class SelfCollision(Term):
    """``g = min_distance - (|c_i - c_j| - r_i - r_j)`` for sphere pairs ``i < j``, flattened from
    ``(*batch, T, n_pairs)``. Pairs on the same rigid body (constant distance) are skipped; ``exclude``
    lists further pairs, as sphere indices ``(i, j)`` or link names ``(link_a, link_b)`` (every sphere pair
    between the two links). ``self.pairs`` lists the pairs kept."""

    name = who = "SelfCollision"

    def __init__(self, model: Model, spheres, min_distance: float = 0.0, exclude=()):
        self.model = model
        self.links, self.offsets, self.radii = parse_spheres(model, spheres, self.who)
        n = len(self.links)
        skip_idx, skip_links = set(), set()
        for e in exclude:
            try:
                a, b = e
            except (TypeError, ValueError):
                raise ValueError(f"{self.who}: exclude entries must be pairs, got {e!r}") from None
            if isinstance(a, str) and isinstance(b, str):
                ia, ib = link_index(model, a, self.who), link_index(model, b, self.who)
                skip_links.add(frozenset((ia, ib)))
            elif isinstance(a, (int, np.integer)) and isinstance(b, (int, np.integer)):
                if not (0 <= a < n and 0 <= b < n) or a == b:
                    raise ValueError(f"{self.who}: exclude pair {e!r} is not two distinct sphere indices in "
                                     f"[0, {n})")
                skip_idx.add(frozenset((int(a), int(b))))
            else:
                raise ValueError(f"{self.who}: exclude pair {e!r} must be two sphere indices or two link names")
        body = model.link_body
        self.pairs = [(i, j) for i in range(n) for j in range(i + 1, n)
                      if body[self.links[i]] != body[self.links[j]]
                      and frozenset((i, j)) not in skip_idx
                      and frozenset((self.links[i], self.links[j])) not in skip_links]
        if not self.pairs:
            raise ValueError(f"{self.who}: no sphere pairs left to check (all on one body or excluded)")
        self.min_distance = float(min_distance)
        self._i = torch.tensor([p[0] for p in self.pairs])
        self._j = torch.tensor([p[1] for p in self.pairs])

    def distances(self, ctx: Context) -> torch.Tensor:
        """Sphere-sphere distances ``(*batch, T, n_pairs)`` (negative when overlapping)."""
        c = ctx.points(self.links, self.offsets)
        i, j = self._i.to(c.device), self._j.to(c.device)
        r = self.radii.to(c)
        return safe_norm(c.index_select(-2, i) - c.index_select(-2, j)) - r[i] - r[j]

    def residual(self, ctx: Context) -> torch.Tensor:
        """``min_distance - (|c_i - c_j| - r_i - r_j)`` for every time and checked pair, ``(*batch, T * n_pairs)``."""
        g = self.min_distance - self.distances(ctx)
        return g.reshape(g.shape[:-2] + (-1,))
