"""Obstacle avoidance and self-collision for shapes attached to links.

Link shapes are given as

- spheres ``(link, offset (3,), radius)``: centre ``p_link + R_link offset`` from the CMTM forward
  kinematics (Eq. 10), so autograd composes the distance gradient with the point's Jacobian;
- shapes ``(link, shape)`` with ``shape`` a :class:`~torch_cmtm.costs.Sphere`, ``Capsule``, ``Box``,
  ``Cylinder``, ``Mesh`` or ``HalfSpace`` in the link frame, or a dict ``{link: shape or [shapes]}``
  (what :func:`torch_cmtm.load_collision_geometry` returns).

Distances of link shapes come from :class:`~torch_cmtm.costs.shape_pairs.ShapePairs` (closed forms in torch
where they exist, python-fcl otherwise), differentiable in the link poses ``R_link, p_link`` of the forward
kinematics. A list of sphere tuples keeps its own (original) path.
"""
from __future__ import annotations

from typing import Optional, Sequence

import numpy as np
import torch

from ..model import Model
from .base import Context, Term, as_offset, link_index
from .fcl_distance import fcl_signed_distance
from .geometry import Obstacle, Sphere
from .points import safe_norm
from .shape_pairs import ShapePairs

__all__ = ["ObstacleDistance", "SelfCollision", "parse_spheres", "parse_link_shapes"]


def _is_sphere_tuple(s) -> bool:
    return isinstance(s, (tuple, list)) and len(s) == 3 and not isinstance(s[1], Obstacle)


def parse_link_shapes(model: Model, shapes, who: str):
    """Link shapes (a dict ``{link: shape or [shapes]}`` or a list of ``(link, shape)`` and
    ``(link, offset, radius)`` entries) -> ``[(link index, shape in the link frame)]``, and the link names
    in the same order."""
    if shapes is None or len(shapes) == 0:
        raise ValueError(f"{who}: empty list of link shapes")
    items = []
    if isinstance(shapes, dict):
        for link, v in shapes.items():
            for ob in (v if isinstance(v, (list, tuple)) else [v]):
                items.append((link, ob))
    else:
        for k, s in enumerate(shapes):
            if _is_sphere_tuple(s):
                link, off, r = s
                try:
                    ob = Sphere(as_offset(off, f"{who}: sphere {k}").numpy(), r)
                except (TypeError, ValueError) as e:
                    raise ValueError(f"{who}: sphere {k}: {e}") from None
                items.append((link, ob))
            elif isinstance(s, (tuple, list)) and len(s) == 2:
                items.append(tuple(s))
            else:
                raise ValueError(f"{who}: entry {k} must be (link, shape) or (link, offset(3,), radius), got {s!r}")
    out, names = [], []
    for k, (link, ob) in enumerate(items):
        if not isinstance(ob, Obstacle):
            raise TypeError(f"{who}: shape {k} of link {link!r} must be a Sphere, Capsule, Box, Cylinder, Mesh or "
                            f"HalfSpace, got {type(ob).__name__}")
        out.append((link_index(model, link, who), ob))
        names.append(link)
    if not out:
        raise ValueError(f"{who}: no link shapes given (every link's list is empty)")
    return out, names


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
    """``g = margin - d`` for every (time, link shape, obstacle), flattened from ``(*batch, T, P, O)`` to
    ``(*batch, T * P * O)``; ``d`` is the signed shape-obstacle distance (negative when penetrating).

    ``points``: the link shapes (module docstring): sphere tuples ``(link, offset, radius)``, ``(link,
    shape)`` entries or a dict ``{link: [shapes]}``; ``P`` counts them in that order (``self.shapes``).
    ``obstacles``: world shapes (Sphere, Capsule, Box, Cylinder, Mesh, HalfSpace).
    ``backend``: ``"auto"`` (closed forms where they exist, python-fcl for the rest), ``"fcl"`` (every
    pair without a half-space through python-fcl, gradient from its nearest points) or ``"closed_form"``.
    """

    name = who = "ObstacleDistance"

    def __init__(self, model: Model, points, obstacles: Sequence[Obstacle], margin: float = 0.0,
                 backend: str = "auto"):
        self.model = model
        if obstacles is None or len(obstacles) == 0:
            raise ValueError(f"{self.who}: empty obstacle list")
        for k, ob in enumerate(obstacles):
            if not isinstance(ob, Obstacle):
                raise TypeError(f"{self.who}: obstacle {k} must be a Sphere, Capsule, Box, Cylinder, Mesh or "
                                f"HalfSpace, got {type(ob).__name__}")
        if backend not in ("auto", "fcl", "closed_form"):
            raise ValueError(f"{self.who}: backend must be 'auto', 'fcl' or 'closed_form', got {backend!r}")
        self.obstacles = list(obstacles)
        self.backend = backend
        self.margin = float(margin)
        self._pairs = None
        if isinstance(points, dict) or not all(_is_sphere_tuple(s) for s in (points or [None])):
            entries, names = parse_link_shapes(model, points, self.who)
            self.shapes = list(zip(names, (ob for _, ob in entries)))
            O = len(self.obstacles)
            allent = entries + [(None, ob) for ob in self.obstacles]
            self._pairs = ShapePairs(allent, [(i, len(entries) + k) for i in range(len(entries)) for k in range(O)],
                                     backend, self.who)
            return
        self.links, self.offsets, self.radii = parse_spheres(model, points, self.who)
        self.shapes = [(model.link_names[l], Sphere(o.numpy(), float(r)))
                       for l, o, r in zip(self.links, self.offsets, self.radii)]
        if backend == "closed_form" and not all(ob.closed_form for ob in obstacles):
            raise ValueError(f"{self.who}: backend 'closed_form' has no closed form for Mesh obstacles")

    def distances(self, ctx: Context) -> torch.Tensor:
        """Signed distances ``(*batch, T, P, O)``."""
        if self._pairs is not None:
            d = self._pairs(*ctx.link_poses)
            return d.reshape(d.shape[:-1] + (len(self.shapes), len(self.obstacles)))
        c = ctx.points(self.links, self.offsets)
        r = self.radii.to(c)
        cols = [None] * len(self.obstacles)
        via_fcl = [k for k, ob in enumerate(self.obstacles)
                   if (self.backend == "fcl" or not ob.closed_form) and ob.kind != "halfspace"]
        if via_fcl:
            d = fcl_signed_distance(c, r.expand(c.shape[:-1]), [self.obstacles[k] for k in via_fcl])
            for j, k in enumerate(via_fcl):
                cols[k] = d[..., j]
        for k, ob in enumerate(self.obstacles):
            if cols[k] is None:
                cols[k] = ob.signed_distance(c) - r
        return torch.stack(cols, -1)

    def residual(self, ctx: Context) -> torch.Tensor:
        g = self.margin - self.distances(ctx)
        return g.reshape(g.shape[:-3] + (-1,))


def _visible_parent(model: Model, body: int) -> int:
    """The nearest ancestor body carrying a (non-hidden) link: the body joined to ``body`` by a joint as a
    user sees it (an MJCF body with several joints is a chain of hidden bodies here)."""
    visible = set(model.link_body)
    a = model.parent[body]
    while a >= 0 and a not in visible:
        a = model.parent[a]
    return a


class SelfCollision(Term):
    """``g = min_distance - d_ij`` for pairs ``i < j`` of link shapes, flattened from ``(*batch, T, n_pairs)``.

    ``spheres``: the link shapes (module docstring): sphere tuples ``(link, offset, radius)``, ``(link,
    shape)`` entries or a dict ``{link: [shapes]}`` (:func:`torch_cmtm.load_collision_geometry`); shape
    ``i`` is ``self.shapes[i]`` (in the order given). Pairs on the same rigid body (constant distance) are
    skipped; ``skip_adjacent`` also skips pairs on bodies joined by a joint (parent and child), by default
    for shapes (``(link, shape)`` entries or a dict) and not for a list of sphere tuples (their original
    behaviour). ``exclude`` lists further pairs, as shape indices ``(i, j)`` or link names ``(link_a,
    link_b)`` (every pair between the two links). ``self.pairs`` lists the pairs kept. ``backend`` as for
    :class:`ObstacleDistance`."""

    name = who = "SelfCollision"

    def __init__(self, model: Model, spheres, min_distance: float = 0.0, exclude=(),
                 skip_adjacent: Optional[bool] = None, backend: str = "auto"):
        self.model = model
        legacy = not isinstance(spheres, dict) and all(_is_sphere_tuple(s) for s in (spheres or [None]))
        if legacy:
            self.links, self.offsets, self.radii = parse_spheres(model, spheres, self.who)
            entries = [(l, Sphere(o.numpy(), float(r))) for l, o, r in zip(self.links, self.offsets, self.radii)]
        else:
            entries, _ = parse_link_shapes(model, spheres, self.who)
            self.links = [l for l, _ in entries]
        self.shapes = [(model.link_names[l], ob) for l, ob in entries]
        if skip_adjacent is None:
            skip_adjacent = not legacy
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
                    raise ValueError(f"{self.who}: exclude pair {e!r} is not two distinct shape indices in "
                                     f"[0, {n})")
                skip_idx.add(frozenset((int(a), int(b))))
            else:
                raise ValueError(f"{self.who}: exclude pair {e!r} must be two shape indices or two link names")
        body = model.link_body

        def adjacent(i, j):
            bi, bj = body[self.links[i]], body[self.links[j]]
            return skip_adjacent and (_visible_parent(model, bi) == bj or _visible_parent(model, bj) == bi)

        self.pairs = [(i, j) for i in range(n) for j in range(i + 1, n)
                      if body[self.links[i]] != body[self.links[j]] and not adjacent(i, j)
                      and frozenset((i, j)) not in skip_idx
                      and frozenset((self.links[i], self.links[j])) not in skip_links]
        if not self.pairs:
            raise ValueError(f"{self.who}: no shape pairs left to check (all on one body, adjacent or excluded)")
        self.min_distance = float(min_distance)
        self._i = torch.tensor([p[0] for p in self.pairs])
        self._j = torch.tensor([p[1] for p in self.pairs])
        self._pairs = None if legacy and backend == "auto" else ShapePairs(entries, self.pairs, backend, self.who)

    def distances(self, ctx: Context) -> torch.Tensor:
        """Signed distances of the pairs ``(*batch, T, n_pairs)`` (negative when overlapping)."""
        if self._pairs is not None:
            return self._pairs(*ctx.link_poses)
        c = ctx.points(self.links, self.offsets)
        i, j = self._i.to(c.device), self._j.to(c.device)
        r = self.radii.to(c)
        return safe_norm(c.index_select(-2, i) - c.index_select(-2, j)) - r[i] - r[j]

    def residual(self, ctx: Context) -> torch.Tensor:
        g = self.min_distance - self.distances(ctx)
        return g.reshape(g.shape[:-2] + (-1,))
