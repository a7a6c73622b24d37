"""The evaluation context shared by all terms, and the :class:`Term` / :class:`Cost` base classes.

A trajectory is sampled as tensors shaped ``(*batch, T, n)``: ``batch`` independent problems, ``T`` time
samples. A :class:`Context` holds one such sample set and computes, once and lazily, what the terms need:
forward kinematics (the CMTM chain product, Eq. 10), joint torques (Eq. 36), the external wrench (Eq. 39),
the ZMP (Eq. 40) and world points attached to links. Every term is a small object whose ``residual`` is
``g (*batch, m)`` with the convention *feasible iff g <= 0*; ``penalty`` is ``sum relu(g)^2`` and
``violation`` is ``max relu(g)`` (0 when feasible). Costs (:class:`Cost`) are terms whose penalty is their
value and whose violation is 0.
"""
from __future__ import annotations

from typing import Dict, Optional, Sequence, Tuple

import numpy as np
import torch

from ..algorithms.dynamics import zmp_from_wrench
from ..algorithms.kinematics import body_states
from ..api import external_wrench, forward_kinematics, inverse_dynamics
from ..model import Model
from ..validation import check_state

__all__ = ["Context", "Term", "Cost", "link_index", "as_offset", "total_penalty", "max_violation"]


def link_index(model: Model, link: str, who: str) -> int:
    """Index of ``link`` in ``model.link_names`` or a ValueError naming the term and the known links."""
    if not isinstance(link, str):
        raise TypeError(f"{who}: link must be a link name (str), got {type(link).__name__}")
    if link not in model.link_index:
        raise ValueError(f"{who}: unknown link {link!r}; links of {model.name!r}: {', '.join(model.link_names)}")
    return model.link_index[link]


def as_offset(offset, who: str) -> torch.Tensor:
    """A finite (3,) float64 offset."""
    o = torch.as_tensor(np.asarray(offset if offset is not None else (0.0, 0.0, 0.0), dtype=np.float64))
    if o.shape != (3,):
        raise ValueError(f"{who}: offset must have shape (3,), got {tuple(o.shape)}")
    if not bool(torch.isfinite(o).all()):
        raise ValueError(f"{who}: offset contains non-finite values")
    return o


class Context:
    """Trajectory samples ``q, qd, qdd[, qddd]`` of shape ``(*batch, T, n)`` and lazily cached quantities.

    ``qd``/``qdd`` may be omitted for purely kinematic terms; terms that need them raise a ValueError.
    """

    def __init__(self, model: Model, q, qd=None, qdd=None, gravity=None, qddd=None):
        if not isinstance(model, Model):
            raise TypeError(f"Context: model must be a torch_cmtm.Model, got {type(model).__name__}")
        if not isinstance(q, torch.Tensor):
            q = torch.as_tensor(q, dtype=model.dtype)
        if q.dim() < 2:
            raise ValueError(f"Context: q must be shaped (*batch, T, nq) with a time axis, got {tuple(q.shape)}")
        self.m, q, qd_, qdd_ = check_state(model, "Context", q, qd, qdd)
        self.model = model
        self.q = q
        self.qd = qd_ if qd is not None else None
        self.qdd = qdd_ if qdd is not None else None
        if qddd is not None:
            qddd = torch.as_tensor(qddd, dtype=q.dtype, device=q.device)
            if qddd.shape != q.shape[:-1] + (model.nv,):
                raise ValueError(f"Context: qddd has shape {tuple(qddd.shape)}, expected "
                                 f"{tuple(q.shape[:-1]) + (model.nv,)}")
        self.qddd = qddd
        self.gravity = gravity
        self._cache: Dict[object, object] = {}

    # ---- shapes ---------------------------------------------------------------------------------------
    @property
    def batch_shape(self) -> torch.Size:
        """The leading batch dims of the samples (``q.shape[:-2]``)."""
        return self.q.shape[:-2]

    @property
    def T(self) -> int:
        """The number of time samples (``q.shape[-2]``)."""
        return self.q.shape[-2]

    @property
    def dtype(self) -> torch.dtype:
        """The dtype of the samples."""
        return self.q.dtype

    def require(self, *names: str, who: str = "term"):
        """Raise a ValueError naming ``who`` unless every sample array in ``names`` (e.g. ``"qd"``) was given."""
        for n in names:
            if getattr(self, n) is None:
                raise ValueError(f"{who}: needs {n}; pass it to Context(model, q, qd, qdd, ..., {n}=...)")

    def _cached(self, key, fn):
        if key not in self._cache:
            self._cache[key] = fn()
        return self._cache[key]

    # ---- cached quantities ----------------------------------------------------------------------------
    @property
    def fk(self):
        """:func:`torch_cmtm.forward_kinematics` of the samples (an ``FKResult``)."""
        return self._cached("fk", lambda: forward_kinematics(self.model, self.q, self.qd, self.qdd))

    @property
    def link_poses(self) -> Tuple[torch.Tensor, torch.Tensor]:
        """World ``R (*batch, T, L, 3, 3)`` and ``p (*batch, T, L, 3)`` of every link (Eq. 10's pose part)."""
        def f():
            z = self.q.new_zeros(self.q.shape[:-1] + (self.m.nv,))
            bs = body_states(self.m, self.q, z, z, self.q.new_zeros(self.q.shape[:-1] + (6,)))
            idx = torch.as_tensor(self.m.link_body, device=self.q.device)
            Rb, pb = bs.R.index_select(-3, idx), bs.p.index_select(-2, idx)
            return Rb @ self.m.link_R, pb + (Rb @ self.m.link_p[..., None])[..., 0]
        return self._cached("poses", f)

    @property
    def tau(self) -> torch.Tensor:
        """Joint torques ``(*batch, T, nv)`` (Eq. 36)."""
        self.require("qd", "qdd", who="Context.tau")
        return self._cached("tau", lambda: inverse_dynamics(self.model, self.q, self.qd, self.qdd, self.gravity))

    @property
    def wrench(self) -> torch.Tensor:
        """External wrench ``(*batch, T, 6)`` (Eq. 39), world frame, about the origin."""
        self.require("qd", "qdd", who="Context.wrench")
        return self._cached("wrench", lambda: external_wrench(self.model, self.q, self.qd, self.qdd,
                                                              self.gravity))

    def zmp(self, plane_height: float = 0.0) -> torch.Tensor:
        """ZMP ``(*batch, T, 2)`` on the plane ``z = plane_height`` (Eq. 40)."""
        h = float(plane_height)
        return self._cached(("zmp", h), lambda: zmp_from_wrench(self.wrench, h))

    def points(self, links: Sequence[int], offsets: torch.Tensor) -> torch.Tensor:
        """World positions ``(*batch, T, P, 3)`` of points ``offsets (P, 3)`` fixed in links ``links``
        (indices into ``model.link_names``): ``p_l + R_l o``."""
        key = ("points", tuple(int(i) for i in links), tuple(np.asarray(offsets, dtype=np.float64).ravel()))

        def f():
            R, p = self.link_poses
            idx = torch.as_tensor(list(links), dtype=torch.long, device=self.q.device)
            o = torch.as_tensor(offsets, dtype=self.dtype, device=self.q.device)
            return p.index_select(-2, idx) + (R.index_select(-3, idx) @ o[..., None])[..., 0]
        return self._cached(key, f)

    def point(self, link: str, offset=(0.0, 0.0, 0.0)) -> torch.Tensor:
        """World position ``(*batch, T, 3)`` of ``offset`` in link ``link`` (``(0,0,0)``: the link origin,
        i.e. the joint centre)."""
        i = link_index(self.model, link, "Context.point")
        return self.points([i], as_offset(offset, "Context.point")[None])[..., 0, :]


class Term:
    """A constraint ``g(ctx) <= 0`` (or, for :class:`Cost`, a cost). Subclasses implement ``residual``."""

    name: str = "term"
    is_constraint: bool = True

    def residual(self, ctx: Context) -> torch.Tensor:
        """``g (*batch, m)``; feasible iff every component is <= 0."""
        raise NotImplementedError

    def penalty(self, ctx: Context) -> torch.Tensor:
        """``sum relu(g)^2`` over the constraint components, ``(*batch,)``."""
        return torch.relu(self.residual(ctx)).square().sum(-1)

    def violation(self, ctx: Context) -> torch.Tensor:
        """``max relu(g)`` ``(*batch,)``: the worst violation, 0 when feasible."""
        g = self.residual(ctx)
        if g.shape[-1] == 0:
            return g.new_zeros(g.shape[:-1])
        return torch.relu(g).amax(-1)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r})"


class Cost(Term):
    """A cost term: ``penalty`` is its value (``sum residual^2``), ``violation`` is 0."""

    is_constraint = False

    def violation(self, ctx: Context) -> torch.Tensor:
        """Zeros ``(*batch,)``: a cost is never violated."""
        r = self.residual(ctx)
        return r.new_zeros(r.shape[:-1])

    def penalty(self, ctx: Context) -> torch.Tensor:
        """The cost's value ``sum residual^2`` ``(*batch,)``."""
        return self.residual(ctx).square().sum(-1)


def total_penalty(terms: Sequence[Term], ctx: Context, weights: Optional[Sequence[float]] = None):
    """``sum_k w_k penalty_k`` over a list of terms, ``(*batch,)``."""
    if not terms:
        raise ValueError("total_penalty: empty list of terms")
    w = [1.0] * len(terms) if weights is None else list(weights)
    if len(w) != len(terms):
        raise ValueError(f"total_penalty: {len(terms)} terms but {len(w)} weights")
    return sum(wk * t.penalty(ctx) for wk, t in zip(w, terms))


def max_violation(terms: Sequence[Term], ctx: Context) -> torch.Tensor:
    """The worst violation over the constraints in ``terms``, ``(*batch,)`` (0 when all are feasible)."""
    vs = [t.violation(ctx) for t in terms if t.is_constraint]
    if not vs:
        return ctx.q.new_zeros(ctx.batch_shape)
    return torch.stack(vs, -1).amax(-1)
