"""Integration on the configuration manifold and differentiable time stepping.

- :func:`integrate` ``q (+) v dt`` and :func:`difference` ``q1 (-) q0``, joint by joint: revolute and
  prismatic coordinates add; a spherical joint composes rotations, ``R(q') = R(q) exp([v dt x])``; a free
  joint moves on SE(3) by its exponential with the body twist ``[R^T p_dot, w]`` (as Pinocchio's
  ``integrate``/``difference`` for a free-flyer); a planar joint (``q = [x, y, theta]``, body velocity
  ``[vx, vy, omega]``) by the SE(2) exponential. Rotation vectors come back with angle in ``[0, pi]``.
- :func:`semi_implicit_euler_step`, :func:`rk4_step` and :func:`rollout`: ``(q, v)`` advanced under
  joint torques held constant over a step, through :func:`torch_cmtm.forward_dynamics` (its analytic
  backward) and :func:`integrate` (closed-form torch operations); a rollout of N steps is a differentiable
  function of the initial state, the torques and the external wrenches. RK4 is the Runge-Kutta-Munthe-Kaas
  scheme: stage configurations through :func:`integrate`, stage velocities mapped back to the initial
  tangent space by ``dexp^-1`` (fourth order on the manifold, not only in flat coordinates).

Everything is batched over leading dimensions, any dtype/device the dynamics accept.
"""
from __future__ import annotations

from typing import Tuple

import torch

from . import backend, so3
from .model import FREE, PLANAR, PRISMATIC, REVOLUTE, SPHERICAL, Model
from .spatial import cross_motion
from .validation import check_f_ext, check_state, gravity_acc

__all__ = ["integrate", "difference", "semi_implicit_euler_step", "rk4_step", "rollout"]

def _left_jacobian(phi: torch.Tensor) -> torch.Tensor:
    """``Jl(phi) = E + b [phi x] + c [phi x]^2`` (= ``Jr(-phi)``): the translation of the SE(3) exponential."""
    return so3.right_jacobian(-phi)


def _se2_V(phi: torch.Tensor) -> torch.Tensor:
    """``V(phi)`` (..., 2, 2) of the SE(2) exponential: ``p' = p + R(theta) V(omega dt) v_xy dt``."""
    small = phi.abs() < (1e-4 if phi.dtype == torch.float64 else 1e-2)
    ph = torch.where(small, torch.ones_like(phi), phi)
    t2 = phi * phi
    a = torch.where(small, 1 - t2 / 6 + t2 * t2 / 120, torch.sin(ph) / ph)           # sin(phi)/phi
    b = torch.where(small, phi / 2 - phi * t2 / 24 + phi * t2 * t2 / 720, (1 - torch.cos(ph)) / ph)
    return torch.stack((torch.stack((a, -b), -1), torch.stack((b, a), -1)), -2)


def _rot2(theta: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(theta), torch.sin(theta)
    return torch.stack((torch.stack((c, -s), -1), torch.stack((s, c), -1)), -2)


def _joint_integrate(t: int, qb: torch.Tensor, dv: torch.Tensor) -> torch.Tensor:
    """One joint: ``qb (+) dv`` with the increment ``dv = v dt`` in the joint's tangent space."""
    if t in (REVOLUTE, PRISMATIC):
        return qb + dv
    if t == SPHERICAL:
        return so3.log(so3.exp(qb) @ so3.exp(dv))
    if t == FREE:
        R = so3.exp(qb[..., 3:])
        p = qb[..., :3] + (R @ (_left_jacobian(dv[..., 3:]) @ dv[..., :3, None]))[..., 0]
        return torch.cat((p, so3.log(R @ so3.exp(dv[..., 3:]))), -1)
    if t == PLANAR:
        th = qb[..., 2]
        p = qb[..., :2] + (_rot2(th) @ (_se2_V(dv[..., 2]) @ dv[..., :2, None]))[..., 0]
        return torch.cat((p, (th + dv[..., 2])[..., None]), -1)
    raise ValueError(f"integrate: unsupported joint type {t}")


def _joint_difference(t: int, q0: torch.Tensor, q1: torch.Tensor) -> torch.Tensor:
    """One joint: the tangent ``d`` with ``q0 (+) d = q1``."""
    if t in (REVOLUTE, PRISMATIC):
        return q1 - q0
    if t == SPHERICAL:
        return so3.log(so3.exp(q0).transpose(-1, -2) @ so3.exp(q1))
    if t == FREE:
        R0t = so3.exp(q0[..., 3:]).transpose(-1, -2)
        phi = so3.log(R0t @ so3.exp(q1[..., 3:]))
        dp = (R0t @ (q1[..., :3] - q0[..., :3])[..., None])
        lin = (so3.right_jacobian_inv(-phi) @ dp)[..., 0]  # Jl(phi)^-1 R0^T (p1 - p0)
        return torch.cat((lin, phi), -1)
    if t == PLANAR:
        dth = q1[..., 2] - q0[..., 2]
        dp = (_rot2(q0[..., 2]).transpose(-1, -2) @ (q1[..., :2] - q0[..., :2])[..., None])
        lin = torch.linalg.solve(_se2_V(dth), dp)[..., 0]
        return torch.cat((lin, dth[..., None]), -1)
    raise ValueError(f"difference: unsupported joint type {t}")


def _joint_groups(model: Model):
    """Joints grouped by type: ``[(jtype, idx (k, n))]`` with the coordinate indices of the k joints of
    that type (revolute and prismatic together, as one "vector" group), and the permutation that puts
    the concatenated groups back in q order. Cached on the model (it depends on the structure only; q and v
    share the layout: nq_j = nv_j)."""
    return model._cached("integration_groups", (), lambda: _build_joint_groups(model))


def _build_joint_groups(model: Model):
    groups = {}
    for j in range(model.nb):
        n, t = model.nqj[j], model.jtype[j]
        if n == 0:
            continue
        key = REVOLUTE if t in (REVOLUTE, PRISMATIC) else t
        groups.setdefault(key, []).append(list(range(model.q_start[j], model.q_start[j] + n)))
    out, order = [], []
    for t, rows in groups.items():
        if t == REVOLUTE:  # scalar coordinates: one flat group
            rows = [[i for r in rows for i in r]]
        idx = torch.tensor(rows, dtype=torch.long)
        out.append((t, idx if t != REVOLUTE else idx.reshape(1, -1)))
        order.extend(idx.reshape(-1).tolist())
    inv = torch.empty(len(order), dtype=torch.long)
    inv[torch.tensor(order, dtype=torch.long)] = torch.arange(len(order))
    return out, (None if order == sorted(order) else inv)  # None: already in q order


def _per_joint(model: Model, fn, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``fn(jtype, a_g, b_g)`` on each group of joints of one type (``a_g`` (..., k, n): the k joints'
    coordinates), the results put back in q order."""
    a, b = torch.broadcast_tensors(a, b)
    groups, inv = _joint_groups(model)
    if not groups:
        return a[..., :0]
    parts = []
    for t, idx in groups:
        idx = idx.to(a.device)
        ag, bg = a[..., idx], b[..., idx]
        parts.append(fn(t, ag, bg).reshape(a.shape[:-1] + (-1,)))
    out = torch.cat(parts, -1) if len(parts) > 1 else parts[0]
    return out if inv is None else out.index_select(-1, inv.to(a.device))


def _dt_tensor(dt, like: torch.Tensor) -> torch.Tensor:
    t = dt if isinstance(dt, torch.Tensor) else torch.as_tensor(dt, dtype=like.dtype, device=like.device)
    return t[..., None] if t.dim() else t


def integrate(model: Model, q, v, dt=1.0) -> torch.Tensor:
    """``q (+) v dt`` (..., nq): the configuration reached from ``q`` moving with the (constant) tangent
    velocity ``v`` (..., nv) for ``dt`` (a float or a tensor broadcasting against the batch).

    Revolute/prismatic: ``q + v dt``; spherical: ``R(q') = R(q) exp([v dt x])``; free: the SE(3)
    exponential of the body twist, ``R' = R exp([w dt x])``, ``p' = p + R Jl(w dt) v_lin dt`` (Pinocchio's
    ``integrate``); planar: the SE(2) exponential. Differentiable with respect to ``q``, ``v`` and ``dt``.
    """
    m, q, v, _ = check_state(model, "integrate", q, v, need=("q", "qd"), names=("q", "v", "qdd"))
    return _per_joint(m, _joint_integrate, q, v * _dt_tensor(dt, v))


def difference(model: Model, q0, q1) -> torch.Tensor:
    """The tangent vector ``d`` (..., nv) with ``integrate(q0, d, 1) = q1`` (``q1 (-) q0``).

    Revolute/prismatic ``q1 - q0``; spherical ``log(R0^T R1)``; free the SE(3) logarithm of
    ``M0^-1 M1`` as a body twist (Pinocchio's ``difference``); planar the SE(2) logarithm, with the angle
    difference ``theta1 - theta0`` (not wrapped, as for revolute coordinates). Rotations are compared as
    rotations: rotation vectors that differ by a full turn have difference zero.
    """
    m, q0, _, _ = check_state(model, "difference", q0)
    _, q1, _, _ = check_state(model, "difference", q1)
    if q0.shape != q1.shape:
        raise ValueError(f"difference: q0 has shape {tuple(q0.shape)} but q1 has shape {tuple(q1.shape)}")
    return _per_joint(m, _joint_difference, q0, q1)


# ------------------------------------------------------------------------------------------------------
# time stepping
# ------------------------------------------------------------------------------------------------------

def _bracket(t: int, u: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    """Lie bracket ``[u, k]`` of one joint's tangent vectors (zero for revolute/prismatic joints)."""
    if t == SPHERICAL:
        return torch.linalg.cross(u, k)
    if t == FREE:  # se(3) with body twists [v; w]: the motion cross product (Eq. 8)
        return cross_motion(u, k)
    if t == PLANAR:  # se(2): [w_u x k_l - w_k x u_l; 0]
        return torch.stack((u[..., 1] * k[..., 2] - u[..., 2] * k[..., 1],
                            u[..., 2] * k[..., 0] - u[..., 0] * k[..., 2], torch.zeros_like(u[..., 2])), -1)
    return torch.zeros_like(k)


_LIE = (SPHERICAL, FREE, PLANAR)


def _dexpinv(model: Model, u: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    """``dexp^-1_{-u}(k) = k + [u, k]/2 + [u, [u, k]]/12`` (truncated; enough for fourth order): the rate of
    the increment ``u`` whose ``q (+) u`` moves with body velocity ``k`` (``k`` itself for vector joints)."""
    if not any(t in _LIE for t in model.jtype):
        return k

    def one(t, ub, kb):
        c = _bracket(t, ub, kb)
        return kb + 0.5 * c + _bracket(t, ub, c) / 12.0
    return _per_joint(model, one, u, k)


def _step_inputs(model, fn, q, v, tau, gravity, f_ext):
    """Validated (model, q, v, tau, base acceleration, f_ext) for the steps."""
    m, q, v, tau = check_state(model, fn, q, v, tau, need=("q", "qd", "qdd"), names=("q", "v", "tau"))
    return m, q, v, tau, gravity_acc(m, gravity, q), check_f_ext(m, fn, f_ext, q)


def _euler(m, q, v, tau, h, ba, fe):
    a = backend.forward_dynamics(m, q, v, tau, ba, fe)
    v1 = v + h * a
    return _per_joint(m, _joint_integrate, q, v1 * h), v1


def _rk4(m, q, v, tau, h, ba, fe):
    fd = lambda qq, vv: backend.forward_dynamics(m, qq, vv, tau, ba, fe)
    a1 = fd(q, v)
    k1 = v
    u2 = 0.5 * h * k1
    v2 = v + 0.5 * h * a1
    a2 = fd(_per_joint(m, _joint_integrate, q, u2), v2)
    k2 = _dexpinv(m, u2, v2)
    u3 = 0.5 * h * k2
    v3 = v + 0.5 * h * a2
    a3 = fd(_per_joint(m, _joint_integrate, q, u3), v3)
    k3 = _dexpinv(m, u3, v3)
    u4 = h * k3
    v4 = v + h * a3
    a4 = fd(_per_joint(m, _joint_integrate, q, u4), v4)
    k4 = _dexpinv(m, u4, v4)
    q1 = _per_joint(m, _joint_integrate, q, (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4))
    return q1, v + (h / 6) * (a1 + 2 * a2 + 2 * a3 + a4)


def semi_implicit_euler_step(model: Model, q, v, tau, dt, gravity=None, f_ext=None) -> Tuple[torch.Tensor, torch.Tensor]:
    """One symplectic (semi-implicit) Euler step: ``v' = v + dt FD(q, v, tau)``, ``q' = q (+) v' dt``.

    Returns ``(q', v')``. ``tau`` (..., nv) and ``f_ext`` (..., nb, 6, optional) are held over the step;
    ``dt`` a float or a tensor broadcasting against the batch.
    """
    m, q, v, tau, ba, fe = _step_inputs(model, "semi_implicit_euler_step", q, v, tau, gravity, f_ext)
    return _euler(m, q, v, tau, _dt_tensor(dt, v), ba, fe)


def rk4_step(model: Model, q, v, tau, dt, gravity=None, f_ext=None) -> Tuple[torch.Tensor, torch.Tensor]:
    """One classical Runge-Kutta step on the manifold (Runge-Kutta-Munthe-Kaas, fourth order).

    Stage i evaluates ``a_i = FD(q (+) u_i, v + c_i dt a_{i-1})`` at the increments ``u_2 = dt k_1 / 2``,
    ``u_3 = dt k_2 / 2``, ``u_4 = dt k_3``, where ``k_i = dexp^-1(u_i, v_i)`` are the stage velocities seen
    in the tangent space at ``q``; then ``q' = q (+) dt (k_1 + 2 k_2 + 2 k_3 + k_4) / 6`` and
    ``v' = v + dt (a_1 + 2 a_2 + 2 a_3 + a_4) / 6``. Returns ``(q', v')``.
    """
    m, q, v, tau, ba, fe = _step_inputs(model, "rk4_step", q, v, tau, gravity, f_ext)
    return _rk4(m, q, v, tau, _dt_tensor(dt, v), ba, fe)


_STEPS = {"euler": _euler, "rk4": _rk4}


def rollout(model: Model, q0, v0, taus, dt, method: str = "rk4", gravity=None, f_ext=None
            ) -> Tuple[torch.Tensor, torch.Tensor]:
    """Simulate ``T = taus.shape[-2]`` steps from ``(q0, v0)``: returns ``(qs (..., T+1, nq), vs (..., T+1, nv))``
    with the initial state first.

    ``taus`` (..., T, nv): joint torques held constant over each step. ``method``: ``"rk4"``
    (:func:`rk4_step`) or ``"euler"`` (:func:`semi_implicit_euler_step`). ``f_ext``: None, per step
    ``(..., T, nb, 6)`` (shape ``taus.shape[:-1] + (nb, 6)``), or one set ``(..., nb, 6)`` for every step
    (body-frame wrenches as in :func:`torch_cmtm.forward_dynamics`). Differentiable with respect to
    ``q0``, ``v0``, ``taus``, ``f_ext`` and ``dt`` through the analytic forward-dynamics backward (no
    autograd through the articulated-body recursion).
    """
    fn = "rollout"
    if method not in _STEPS:
        raise ValueError(f"rollout: method must be 'rk4' or 'euler', got {method!r}")
    m, q, v, _ = check_state(model, fn, q0, v0, need=("q", "qd"), names=("q0", "v0", "qdd"))
    taus = torch.as_tensor(taus, dtype=q.dtype, device=q.device) if not isinstance(taus, torch.Tensor) else taus
    if taus.dim() < 2 or taus.shape[-1] != m.nv or taus.shape[:-2] != q.shape[:-1]:
        raise ValueError(f"rollout: taus has shape {tuple(taus.shape)}, expected {tuple(q.shape[:-1]) + ('T', m.nv)} "
                         f"(the batch shape of q0, then steps, then nv = {m.nv})")
    T = taus.shape[-2]
    check_state(m, fn, taus.new_zeros(taus.shape[:-1] + (m.nq,)), None, taus, names=("q", "qd", "taus"))
    per_step = isinstance(f_ext, torch.Tensor) and f_ext.dim() == taus.dim() + 1 and f_ext.shape[:-2] == taus.shape[:-1]
    if per_step:
        fes = check_f_ext(m, fn, f_ext, taus)
    else:
        fes = check_f_ext(m, fn, f_ext, q)
    ba = gravity_acc(m, gravity, q)
    h = _dt_tensor(dt, v)
    step = _STEPS[method]
    qs, vs = [q], [v]
    for k in range(T):
        fe = fes[..., k, :, :] if per_step else fes
        q, v = step(m, q, v, taus[..., k, :], h, ba, fe)
        qs.append(q)
        vs.append(v)
    return torch.stack(qs, -2), torch.stack(vs, -2)
