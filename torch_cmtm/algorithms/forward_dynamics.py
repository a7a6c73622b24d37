"""Forward dynamics by the articulated-body algorithm (pure torch reference; C++ twin csrc/aba.h).

The three sweeps of Featherstone's ABA, with the velocity-product terms folded into the inverse-dynamics
forward pass (the same body states and inertial forces as :mod:`.kinematics` and :mod:`.dynamics`):

1. root to leaves: the CMTM forward pass with ``qdd = 0`` and the base acceleration ``[-g; 0]``
   (``kinematics.body_states``) gives every body's twist ``v_b`` and acceleration ``a0_b``; the bias force
   is the inertial force at ``qdd = 0``, ``p_b = M_b a0_b - [v_b .]^T M_b v_b - fext_b`` (Eq. 18);
2. leaves to root, with ``B_c = (A_c^{p(c)})^-1`` (so ``B^T`` maps a child's wrench to its parent):
   ``IA_b = M_b + sum_c B_c^T Ia_c B_c``, ``pA_b = p_b + sum_c B_c^T pa_c``, and for the joint's
   ``K_b`` (6 x n_b): ``U = IA K``, ``D = K^T U`` (n_b x n_b, factorised ``L diag(d) L^T``),
   ``u = tau_b - K^T pA``, ``Ia = IA - U D^-1 U^T``, ``pa = pA + U D^-1 u``;
3. root to leaves, accelerations relative to ``a0``: ``da'_b = B_b da_p`` (zero at a root),
   ``qdd_b = D^-1 (u - U^T da'_b)``, ``da_b = da'_b + K_b qdd_b``.

Every joint type goes through ``K_b`` and ``joint_transform`` only. The pivots ``d`` are the articulated
inertia of the subtree of ``b`` along the joint's directions; a pivot that is not above
``pivot_thresholds(model)`` (a small multiple of the rounding of the subtree's inertia) means a singular
mass matrix (for example a massless leaf body); :func:`aba` reports those bodies and the public function
raises.
"""
from __future__ import annotations

from typing import List, Optional, Tuple

import torch

from ..model import Model
from ..spatial import A_inv, inv_transform_motion, transform_force
from .dynamics import inertial_forces
from .kinematics import _K_times, body_states

__all__ = ["aba", "pivot_thresholds", "ldl", "ldl_solve", "dof_parents", "ltdl_factor", "ltdl_solve", "PIVOT_RTOL"]

#: A pivot of the articulated-body (or LTDL) factorisation must exceed ``PIVOT_RTOL * eps(dtype)`` times
#: the scale of its subtree's inertia; below it the mass matrix is reported singular.
PIVOT_RTOL = 100.0


@torch._dynamo.assume_constant_result
def pivot_thresholds(model: Model) -> torch.Tensor:
    """Per dof (nv,): the smallest articulated-body pivot accepted for that joint direction.

    ``S_b = sum over the subtree of b of |M_c|`` (entrywise, each body about its own origin: a
    configuration-independent bound on the size of what the pivots are computed from), and the threshold
    of column ``k`` of ``K_b`` is ``PIVOT_RTOL * eps * |k|^T S_b |k|``: zero for a joint that moves no
    inertia at all. Cached on the model (:meth:`Model._cached`, rebuilt when ``M`` or ``axis`` changes);
    ``torch.compile`` runs it eagerly while tracing and keeps the result as a constant of the graph.
    """
    return model._cached("aba_pivot_min", ("M", "axis"), lambda: _pivot_thresholds(model))


def _pivot_thresholds(model: Model) -> torch.Tensor:
    S = list(model.M.detach().abs().unbind(0))
    for b in range(model.nb - 1, 0, -1):
        if model.parent[b] >= 0:
            S[model.parent[b]] = S[model.parent[b]] + S[b]
    eps = torch.finfo(model.M.dtype).eps
    parts = [((model.K[b].abs().T @ S[b]) * model.K[b].abs().T).sum(-1) for b in range(model.nb) if model.nqj[b]]
    return PIVOT_RTOL * eps * (torch.cat(parts) if parts else model.M.new_zeros(0))


def ldl(D: torch.Tensor, pivot_min: torch.Tensor):
    """``D = L diag(d) L^T`` for a small symmetric (..., n, n).

    Returns L's strict lower entries ``L[i][k]`` (k < i), the pivots ``d[j]``, their inverses ``dinv[j]``
    and ``ok[j] = d[j] > pivot_min[j]`` (each (...,)); a pivot that is not ok is inverted as zero, so a
    singular joint does not spread NaN to the rest of the tree.
    """
    n = D.shape[-1]
    L = [[None] * n for _ in range(n)]
    d, dinv, ok = [None] * n, [None] * n, [None] * n
    for j in range(n):
        d[j] = D[..., j, j] - sum(L[j][k] * L[j][k] * d[k] for k in range(j))
        ok[j] = d[j] > pivot_min[j]  # False for NaN too
        dinv[j] = torch.where(ok[j], 1 / torch.where(ok[j], d[j], torch.ones_like(d[j])), torch.zeros_like(d[j]))
        for i in range(j + 1, n):
            L[i][j] = (D[..., i, j] - sum(L[i][k] * L[j][k] * d[k] for k in range(j))) * dinv[j]
    return L, d, dinv, ok


def ldl_solve(L, dinv, Y: torch.Tensor) -> torch.Tensor:
    """``X = D^-1 Y`` (..., n, r) from :func:`ldl`'s factors (``dinv`` the inverted pivots)."""
    n = Y.shape[-2]
    rows = list(Y.unbind(-2))
    for i in range(n):
        for k in range(i):
            rows[i] = rows[i] - L[i][k][..., None] * rows[k]
    rows = [r * di[..., None] for r, di in zip(rows, dinv)]
    for i in range(n - 1, -1, -1):
        for k in range(i + 1, n):
            rows[i] = rows[i] - L[k][i][..., None] * rows[k]
    return torch.stack(rows, -2)


def aba(model: Model, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor, base_acc: torch.Tensor,
        f_ext: Optional[torch.Tensor] = None) -> Tuple[torch.Tensor, torch.Tensor]:
    """Joint accelerations ``qdd`` (..., nv) with ``M(q) qdd + b(q, qd) = tau + (f_ext terms)``.

    ``base_acc`` (..., 6) is the world's acceleration (``[-g; 0]``), ``f_ext`` (..., nb, 6) optional
    body-frame external wrenches. Returns ``(qdd, singular)``, ``singular`` (nb,) bool: the bodies whose
    articulated pivot is not above :func:`pivot_thresholds` in some sample (their ``qdd`` is then
    meaningless; pivots found bad are inverted as zero so that the flags of other bodies stay meaningful).
    """
    nb = model.nb
    bs = body_states(model, q, qd, torch.zeros_like(qd), base_acc)  # sweep 1: v_b, a0_b
    p = inertial_forces(model, bs, f_ext)                           # bias forces at qdd = 0
    B = A_inv(bs.pr, bs.Rr)                                          # (..., nb, 6, 6)
    thr = pivot_thresholds(model)
    IA = list(model.M.expand(bs.v.shape[:-1] + (6, 6)).unbind(-3))
    pA = list(p.unbind(-2))
    Y, uh = [None] * nb, [None] * nb
    flags = [torch.zeros((), dtype=torch.bool, device=q.device)] * nb
    for b in range(nb - 1, -1, -1):                                   # sweep 2, leaves to root
        n, s = model.nqj[b], model.v_start[b]
        Ia, pa = IA[b], pA[b]
        if n:
            K = model.K[b]
            U = IA[b] @ K                                             # (..., 6, n)
            D = K.T @ U
            u = tau[..., s:s + n] - pA[b] @ K
            Lf, _, dinv, ok = ldl(D, thr[s:s + n])
            flags[b] = ~torch.stack(ok, -1).all()
            X = ldl_solve(Lf, dinv, torch.cat((U.transpose(-1, -2), u[..., None]), -1))  # D^-1 [U^T, u]
            Y[b], uh[b] = X[..., :6], X[..., 6]
            Ia = IA[b] - U @ Y[b]
            pa = pA[b] + (U @ uh[b][..., None])[..., 0]
        par = model.parent[b]
        if par >= 0:
            Bb = B[..., b, :, :]
            IA[par] = IA[par] + Bb.transpose(-1, -2) @ Ia @ Bb
            pA[par] = pA[par] + transform_force(bs.Rr[..., b, :, :], bs.pr[..., b, :], pa)
    da = [None] * nb
    parts = []
    for b in range(nb):                                               # sweep 3, root to leaves
        par = model.parent[b]
        dap = torch.zeros_like(bs.v[..., b, :]) if par < 0 else \
            inv_transform_motion(bs.Rr[..., b, :, :], bs.pr[..., b, :], da[par])
        n = model.nqj[b]
        if n:
            qdd_b = uh[b] - (Y[b] @ dap[..., None])[..., 0]
            parts.append(qdd_b)
            da[b] = dap + _K_times(model, b, qdd_b)
        else:
            da[b] = dap
    qdd = torch.cat(parts, -1) if parts else qd.new_zeros(qd.shape)
    return qdd, torch.stack(flags)


# ------------------------------------------------------------------------------------------------------
# solves with the mass matrix: its sparse LTDL factorisation (Featherstone, RBDA 6.5)
# ------------------------------------------------------------------------------------------------------

def dof_parents(model: Model) -> List[int]:
    """``lambda(i)`` for every dof: the previous dof of the same joint, else the last dof of the nearest
    ancestor body that has dofs (-1 at a root). ``M_ij != 0`` only when i and j lie on one such chain."""
    lam, last = [0] * model.nv, [-1] * model.nb
    for b in range(model.nb):
        par, s, n = model.parent[b], model.v_start[b], model.nqj[b]
        up = -1 if par < 0 else last[par]
        for i in range(n):
            lam[s + i] = up if i == 0 else s + i - 1
        last[b] = s + n - 1 if n else up
    return lam


def ltdl_factor(model: Model, M: torch.Tensor, pivot_min: torch.Tensor):
    """``M = L^T D L`` (..., nv, nv) without fill-in (L unit lower triangular, ``L_ij != 0`` only for j an
    ancestor of i): for k from the leaves, ``d_k = H_kk``, and for the ancestors i of k
    ``a = H_ki / d_k``, ``H_ij -= a H_kj`` (j = i and its ancestors), ``H_ki = a``.

    Returns ``(L, dinv, ok)``: ``L[(i, j)]`` (...,), the inverted pivots (zero where a pivot is not above
    ``pivot_min``, i.e. where ``ok`` is False).
    """
    lam = dof_parents(model)
    nv = model.nv
    H = {}
    for i in range(nv):
        j = i
        while j >= 0:
            H[(i, j)] = M[..., i, j]
            j = lam[j]
    dinv, ok = [None] * nv, [None] * nv
    for k in range(nv - 1, -1, -1):
        dk = H[(k, k)]
        ok[k] = dk > pivot_min[k]
        dinv[k] = torch.where(ok[k], 1 / torch.where(ok[k], dk, torch.ones_like(dk)), torch.zeros_like(dk))
        i = lam[k]
        while i >= 0:
            a = H[(k, i)] * dinv[k]
            j = i
            while j >= 0:
                H[(i, j)] = H[(i, j)] - a * H[(k, j)]
                j = lam[j]
            H[(k, i)] = a
            i = lam[i]
    return H, dinv, ok


def ltdl_solve(model: Model, factors, B: torch.Tensor) -> torch.Tensor:
    """``M^-1 B`` (..., nv, r) from :func:`ltdl_factor`'s factors: ``L^-T``, ``D^-1``, ``L^-1`` in turn."""
    L, dinv, _ = factors
    lam = dof_parents(model)
    rows = list(B.unbind(-2))
    for i in range(model.nv - 1, -1, -1):
        j = lam[i]
        while j >= 0:
            rows[j] = rows[j] - L[(i, j)][..., None] * rows[i]
            j = lam[j]
    rows = [r * d[..., None] for r, d in zip(rows, dinv)]
    for i in range(model.nv):
        j = lam[i]
        while j >= 0:
            rows[i] = rows[i] - L[(i, j)][..., None] * rows[j]
            j = lam[j]
    return torch.stack(rows, -2) if rows else B
