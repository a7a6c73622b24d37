"""Signed distances between shapes fixed in links (or in the world), batched over samples.

A :class:`ShapePairs` is compiled once from a list of ``(link index or None, shape)`` entries (``None``: a
world obstacle; shapes in the link's or the world's coordinates) and the pairs to measure. Called with the
world poses of every link, ``R (*batch, L, 3, 3)`` and ``p (*batch, L, 3)`` (``Context.link_poses``), it
returns the signed distances ``(*batch, K)`` (negative: penetration), differentiable in ``R`` and ``p``.

Pairs are grouped by the kinds of their two shapes:

- closed forms in torch (:mod:`torch_cmtm.costs.closed_form`), one batched evaluation per group, no loop
  over samples: sphere-{sphere, capsule, box, cylinder, half-space}, capsule-{capsule, box, half-space},
  box/cylinder/mesh-half-space (a mesh's lowest hull vertex);
- python-fcl (:func:`torch_cmtm.costs.fcl_distance.fcl_pair_distance`) for the others (box-box, anything
  with a cylinder or a mesh), one loop over samples and pairs, gradient from fcl's nearest points.

``backend="fcl"`` sends every pair without a half-space through python-fcl; ``"closed_form"`` refuses pairs
that have none.
"""
from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from . import closed_form as cf
from .fcl_distance import FCLPairSet, fcl_pair_distance
from .geometry import Box, Capsule, Cylinder, HalfSpace, Mesh, Obstacle, Sphere
from .points import safe_norm

__all__ = ["ShapePairs", "CLOSED_FORM_PAIRS"]

_RANK = {"sphere": 0, "capsule": 1, "box": 2, "cylinder": 3, "mesh": 4, "halfspace": 5}
CLOSED_FORM_PAIRS = {("sphere", "sphere"), ("sphere", "capsule"), ("sphere", "box"), ("sphere", "cylinder"),
                     ("sphere", "halfspace"), ("capsule", "capsule"), ("capsule", "box"),
                     ("capsule", "halfspace"), ("box", "halfspace"), ("cylinder", "halfspace"),
                     ("mesh", "halfspace")}


def _local_params(ob: Obstacle) -> Dict[str, np.ndarray]:
    """The numbers of a shape in its frame's coordinates (points ``x*``, directions ``u*``, rotations
    ``R*``, scalars)."""
    if isinstance(ob, Sphere):
        return {"xc": ob.center, "r": np.float64(ob.radius)}
    if isinstance(ob, (Capsule, Cylinder)):
        return {"xa": ob.p0, "xb": ob.p1, "r": np.float64(ob.radius)}
    if isinstance(ob, Box):
        return {"xc": ob.center, "RR": ob.R, "h": ob.half_extents}
    if isinstance(ob, HalfSpace):
        return {"un": ob.normal, "o": np.float64(ob.offset)}
    if isinstance(ob, Mesh):
        return {"xv": ob.convex_hull()[0]}
    raise TypeError(f"unsupported shape {type(ob).__name__}")


def _stack(params: List[Dict[str, np.ndarray]]) -> Dict[str, torch.Tensor]:
    out = {}
    for k in params[0]:
        if k == "xv":  # hull vertices of different counts: pad with the first vertex (harmless for a min)
            H = max(len(p[k]) for p in params)
            out[k] = torch.as_tensor(np.stack([np.concatenate((p[k], np.repeat(p[k][:1], H - len(p[k]), 0)))
                                               for p in params]))
        else:
            out[k] = torch.as_tensor(np.stack([p[k] for p in params]))
    return out


def _to_world(par: Dict[str, torch.Tensor], R: torch.Tensor, p: torch.Tensor, like: torch.Tensor):
    """Shape numbers in the world: points ``R x + p``, directions ``R u``, rotations ``R R_s``; ``R (..., G,
    3, 3)``, ``p (..., G, 3)`` are the frames' poses. A half-space's offset moves with its normal."""
    out = {}
    for k, v in par.items():
        v = v.to(like)
        if k == "xv":
            out[k] = p[..., None, :] + (R[..., None, :, :] @ v[..., None])[..., 0]
        elif k[0] == "x":
            out[k] = p + (R @ v[..., None])[..., 0]
        elif k[0] == "u":
            out[k] = (R @ v[..., None])[..., 0]
        elif k == "RR":
            out[k] = R @ v
        else:
            out[k] = v.expand(p.shape[:-1] + v.shape[1:]) if v.dim() > 1 else v.expand(p.shape[:-1])
    if "un" in out:
        out["o"] = out["o"] + (out["un"] * p).sum(-1)
    return out


def _closed_form(ka: str, kb: str, A, B) -> torch.Tensor:
    """Signed distance of the shapes ``A`` (kind ``ka``) and ``B`` (``kb``), world numbers, ``ka <= kb``."""
    if ka == "sphere":
        c, r = A["xc"], A["r"]
        if kb == "sphere":
            return safe_norm(c - B["xc"]) - r - B["r"]
        if kb == "capsule":
            return cf.sd_point_segment(c, B["xa"], B["xb"]) - r - B["r"]
        if kb == "box":
            return cf.sd_point_box(c, B["xc"], B["RR"], B["h"]) - r
        if kb == "cylinder":
            return cf.sd_point_cylinder(c, B["xa"], B["xb"], B["r"]) - r
        return (c * B["un"]).sum(-1) - B["o"] - r
    if kb == "halfspace":
        n, o = B["un"], B["o"]
        if ka == "capsule":
            return torch.minimum((A["xa"] * n).sum(-1), (A["xb"] * n).sum(-1)) - o - A["r"]
        if ka == "box":
            return cf.sd_box_halfspace(A["xc"], A["RR"], A["h"], n, o)
        if ka == "cylinder":
            return cf.sd_cylinder_halfspace(A["xa"], A["xb"], A["r"], n, o)
        return (A["xv"] * n[..., None, :]).sum(-1).amin(-1) - o
    if (ka, kb) == ("capsule", "capsule"):
        return cf.dist_segment_segment(A["xa"], A["xb"], B["xa"], B["xb"]) - A["r"] - B["r"]
    if (ka, kb) == ("capsule", "box"):
        return cf.sd_segment_box(A["xa"], A["xb"], B["xc"], B["RR"], B["h"]) - A["r"]
    raise AssertionError((ka, kb))


class ShapePairs:
    """Compiled signed distances of ``pairs`` of ``entries`` (see the module docstring).

    ``entries``: ``[(link index or None, shape)]``; ``pairs``: ``[(i, j)]`` into ``entries``; ``backend``:
    ``"auto"``, ``"fcl"`` or ``"closed_form"``; ``who`` names the caller in errors.
    """

    def __init__(self, entries: Sequence[Tuple[Optional[int], Obstacle]], pairs: Sequence[Tuple[int, int]],
                 backend: str = "auto", who: str = "ShapePairs"):
        if backend not in ("auto", "fcl", "closed_form"):
            raise ValueError(f"{who}: backend must be 'auto', 'fcl' or 'closed_form', got {backend!r}")
        self.entries = list(entries)
        self.pairs = [(int(i), int(j)) for i, j in pairs]
        groups: Dict[Tuple[str, str], List[Tuple[int, int, int]]] = {}
        fcl_pairs: List[Tuple[int, int, int]] = []
        for k, (i, j) in enumerate(self.pairs):
            (li, si), (lj, sj) = self.entries[i], self.entries[j]
            if si.kind == "halfspace" and sj.kind == "halfspace":
                raise ValueError(f"{who}: no distance between two half-spaces ({si!r}, {sj!r})")
            if _RANK[si.kind] > _RANK[sj.kind]:
                i, j, si, sj = j, i, sj, si
            key = (si.kind, sj.kind)
            closed = key in CLOSED_FORM_PAIRS and (backend != "fcl" or "halfspace" in key)
            if backend == "closed_form" and not closed:
                raise ValueError(f"{who}: backend 'closed_form' has no closed form for a {key[0]}-{key[1]} pair "
                                 f"({si!r}, {sj!r})")
            (groups.setdefault(key, []) if closed else fcl_pairs).append((k, i, j))
        self._groups = []
        for (ka, kb), items in groups.items():
            ks, ia, ib = zip(*items)
            self._groups.append((ka, kb, list(ks), self._links(ia), self._links(ib),
                                 _stack([_local_params(self.entries[i][1]) for i in ia]),
                                 _stack([_local_params(self.entries[j][1]) for j in ib])))
        self._fcl = None
        if fcl_pairs:
            ks, ia, ib = zip(*fcl_pairs)
            used = sorted(set(ia) | set(ib))
            slot = {e: s for s, e in enumerate(used)}
            self._fcl = (list(ks), self._links(used),
                         FCLPairSet([self.entries[e][1] for e in used], [(slot[a], slot[b]) for a, b in zip(ia, ib)]))
        order = [k for g in self._groups for k in g[2]] + (self._fcl[0] if self._fcl else [])
        self._inverse = torch.as_tensor(np.argsort(np.asarray(order, dtype=np.int64)))

    def _links(self, entry_ids) -> List[int]:
        """Link index of each entry, ``-1`` for the world."""
        return [-1 if self.entries[e][0] is None else int(self.entries[e][0]) for e in entry_ids]

    @staticmethod
    def _gather(Rw, pw, links, L):
        idx = torch.as_tensor([L if l < 0 else l for l in links], dtype=torch.long, device=pw.device)
        return Rw.index_select(-3, idx), pw.index_select(-2, idx)

    def __call__(self, R: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """Signed distances ``(*batch, K)`` for link poses ``R (*batch, L, 3, 3)``, ``p (*batch, L, 3)``."""
        L = p.shape[-2]
        eye = torch.eye(3, dtype=p.dtype, device=p.device).expand(R.shape[:-3] + (1, 3, 3))
        Rw = torch.cat((R, eye), -3)                       # the world is frame L
        pw = torch.cat((p, p.new_zeros(p.shape[:-2] + (1, 3))), -2)
        cols = []
        for ka, kb, _, la, lb, pa, pb in self._groups:
            A = _to_world(pa, *self._gather(Rw, pw, la, L), p)
            B = _to_world(pb, *self._gather(Rw, pw, lb, L), p)
            cols.append(_closed_form(ka, kb, A, B))
        if self._fcl is not None:
            _, links, pairset = self._fcl
            cols.append(fcl_pair_distance(*self._gather(Rw, pw, links, L), pairset))
        d = torch.cat(cols, -1)
        return d.index_select(-1, self._inverse.to(d.device))
