"""Trajectory parameterisations ``q(a, t)`` (seed section 2.1) as ``torch.nn.Module`` subclasses.

The decision variables ``a`` are the module's parameters; evaluating the module at a tensor of times
``t`` (T,) gives the value and its exact time derivatives (orders 0..3) shaped ``(*batch, T, dim)``,
where ``batch`` is a leading batch of independent trajectories. All three curves are linear in their
coefficients: ``y^(k)(t) = B^(k)(t) c`` with basis matrices ``B^(k)`` (T, n) computed once per time grid
(and cached), so the evaluation is one batched matmul per order.

* :class:`BSpline` — clamped B-spline of any degree (Cox–de Boor recursion, derivatives by the
  derivative recursion ``N'_{i,p} = p N_{i,p-1}/(u_{i+p}-u_i) - p N_{i+1,p-1}/(u_{i+p+1}-u_{i+1})``);
  fixed start/end values and zero end derivatives are imposed by construction (the first/last control
  points are fixed or tied), only the free control points are parameters. The seed's section 3.1
  parameterises spherical joints by B-splines of rotation vectors, as [29] does.
* :class:`Fourier` — finite Fourier series (the usual PE-trajectory parameterisation).
* :class:`Polynomial` — polynomial in normalised time.
* :class:`JointTrajectory` — maps a coordinate curve to a model's ``(q, qd, qdd)``: spherical and free
  joints are rotation vectors ``r`` with ``psi = Jr(r) r_dot`` and ``psi_dot = Jr r_ddot + Jr_dot r_dot``
  (``R^T R_dot = [psi x]``); a free joint's linear velocity is ``R^T p_dot`` with body-frame derivative
  ``R^T p_ddot - w x (R^T p_dot)``; a planar joint ``[x, y, theta]`` has ``qd = [R2^T (x_dot, y_dot);
  theta_dot]`` (the conventions page, docs/conventions.md).
"""
from __future__ import annotations

import math
from typing import Optional, Sequence, Tuple

import numpy as np
import torch
from torch import nn

from . import so3
from .model import FIXED, FREE, PLANAR, PRISMATIC, REVOLUTE, SPHERICAL, Model

__all__ = ["bspline_basis", "clamped_knots", "BSpline", "Fourier", "Polynomial", "JointTrajectory"]

MAX_ORDER = 3


def _check_times(t, t_span, who: str) -> torch.Tensor:
    if not isinstance(t, torch.Tensor):
        t = torch.as_tensor(np.asarray(t, dtype=np.float64))
    if t.dim() != 1:
        raise ValueError(f"{who}: times t must be a 1-D tensor (T,), got shape {tuple(t.shape)}")
    if t.numel() == 0:
        raise ValueError(f"{who}: times t is empty")
    if not torch.isfinite(t).all():
        raise ValueError(f"{who}: times t contain NaN or inf")
    t0, t1 = t_span
    eps = 1e-12 * max(1.0, abs(t1 - t0))
    lo, hi = float(t.min()), float(t.max())
    if lo < t0 - eps or hi > t1 + eps:
        raise ValueError(f"{who}: times must lie in the span [{t0}, {t1}], got [{lo}, {hi}]")
    return t


def _check_order(order: int, who: str) -> int:
    if not isinstance(order, int) or order < 0 or order > MAX_ORDER:
        raise ValueError(f"{who}: derivative order must be an int in 0..{MAX_ORDER}, got {order!r}")
    return order


def _check_span(t_span, who):
    try:
        t0, t1 = (float(x) for x in t_span)
    except Exception as e:  # noqa: BLE001
        raise ValueError(f"{who}: t_span must be a pair (t0, t1), got {t_span!r}") from e
    if not (math.isfinite(t0) and math.isfinite(t1) and t1 > t0):
        raise ValueError(f"{who}: t_span must satisfy t0 < t1 (finite), got {t_span!r}")
    return t0, t1


def clamped_knots(n_ctrl: int, degree: int, t_span: Tuple[float, float]) -> np.ndarray:
    """Clamped uniform knot vector: ``degree + 1`` copies of each end and uniform interior knots."""
    t0, t1 = t_span
    n_int = n_ctrl - degree - 1
    interior = np.linspace(t0, t1, n_int + 2)[1:-1]
    return np.concatenate((np.full(degree + 1, t0), interior, np.full(degree + 1, t1)))


def bspline_basis(t: np.ndarray, knots: np.ndarray, degree: int, max_order: int = 2):
    """B-spline basis matrices ``[N^(0), ..., N^(max_order)]``, each (T, n_ctrl), float64 numpy.

    Cox–de Boor: ``N_{i,0} = 1`` on ``[u_i, u_{i+1})`` (the last non-empty interval is closed on the right
    so ``t = t1`` is covered), ``N_{i,p} = (t-u_i)/(u_{i+p}-u_i) N_{i,p-1} + (u_{i+p+1}-t)/(u_{i+p+1}-u_{i+1})
    N_{i+1,p-1}``; derivatives by ``D^k N_{i,p} = p (D^{k-1}N_{i,p-1}/(u_{i+p}-u_i) - D^{k-1}N_{i+1,p-1}/
    (u_{i+p+1}-u_{i+1}))`` with 0/0 := 0.
    """
    t = np.asarray(t, dtype=np.float64)[:, None]
    u = np.asarray(knots, dtype=np.float64)
    m = len(u) - 1  # number of degree-0 functions
    left, right = u[:-1][None, :], u[1:][None, :]
    N0 = ((t >= left) & (t < right)).astype(np.float64)
    last = np.nonzero(u[1:] > u[:-1])[0][-1]  # last non-empty interval
    N0[:, last] += (t[:, 0] == u[-1]).astype(np.float64)
    Ns = [N0]
    for p in range(1, degree + 1):
        prev = Ns[-1]
        n = m - p
        i = np.arange(n)
        d1 = u[i + p] - u[i]
        d2 = u[i + p + 1] - u[i + 1]
        a = np.divide(t - u[i][None], d1[None], out=np.zeros((t.shape[0], n)), where=d1[None] > 0)
        b = np.divide(u[i + p + 1][None] - t, d2[None], out=np.zeros((t.shape[0], n)), where=d2[None] > 0)
        Ns.append(a * prev[:, :n] + b * prev[:, 1:n + 1])

    def deriv(k, p):
        if k == 0:
            return Ns[p]
        if p == 0:
            return np.zeros_like(Ns[0])
        lower = deriv(k - 1, p - 1)
        n = m - p
        i = np.arange(n)
        d1 = u[i + p] - u[i]
        d2 = u[i + p + 1] - u[i + 1]
        c1 = np.divide(p, d1, out=np.zeros(n), where=d1 > 0)
        c2 = np.divide(p, d2, out=np.zeros(n), where=d2 > 0)
        return c1[None] * lower[:, :n] - c2[None] * lower[:, 1:n + 1]

    return [deriv(k, degree) for k in range(max_order + 1)]


class _LinearCurve(nn.Module):
    """Shared machinery: ``y^(k) = B^(k)(t) @ C`` with ``C`` ``(*batch, n, dim)`` the coefficient tensor."""

    def __init__(self, dim: int, t_span, batch_shape, who: str):
        super().__init__()
        if not isinstance(dim, int) or dim < 1:
            raise ValueError(f"{who}: dim must be a positive int, got {dim!r}")
        self.dim = dim
        self.t_span = _check_span(t_span, who)
        self.batch_shape = torch.Size(tuple(int(b) for b in batch_shape))
        self._who = who
        self._cache = {}

    # subclasses: _basis_np(t_np, order) -> list of (T, n) arrays ; coefficients() -> (*batch, n, dim)
    def basis(self, t: torch.Tensor, order: int = 2):
        """Basis matrices for orders 0..order, (T, n) tensors in the coefficients' dtype (cached)."""
        ref = self.coefficients()
        key = (t.detach().cpu().double().numpy().tobytes(), order, ref.dtype, ref.device)
        if key not in self._cache:
            mats = self._basis_np(t.detach().cpu().double().numpy(), order)
            self._cache = {key: [torch.as_tensor(Bk, dtype=ref.dtype, device=ref.device) for Bk in mats]}
        return self._cache[key]

    def forward(self, t, order: int = 2):
        """Values and derivatives ``(y, y_dot, ...)`` up to ``order`` (<= 3), each ``(*batch, T, dim)``."""
        order = _check_order(order, self._who)
        t = _check_times(t, self.t_span, self._who)
        C = self.coefficients()
        return tuple(Bk @ C for Bk in self.basis(t, order))


class BSpline(_LinearCurve):
    """Clamped B-spline ``y(t) = sum_i N_{i,p}(t) c_i`` with ``n_ctrl`` control points of size ``dim``.

    Args:
      dim: size of each sample; n_ctrl: number of control points (> degree); degree: spline degree.
      t_span: (t0, t1), the clamped span; times outside it raise ValueError.
      batch_shape: leading batch of independent curves (the parameters are ``(*batch, n_free, dim)``).
      start, end: fixed values (dim,) or ``(*batch, dim)`` at t0 / t1, or None (free).
      start_zero_derivs, end_zero_derivs: k >= 0 makes derivatives 1..k vanish at that end, by tying the
        first (last) k + 1 control points together (clamped spline: y^(j)(t0) depends on c_0..c_j only).
      init: initial control points (n_ctrl, dim) or ``(*batch, n_ctrl, dim)``; the fixed ones are ignored.
        Default: linear interpolation from start to end (zeros where neither is given).
    """

    def __init__(self, dim: int, n_ctrl: int, degree: int = 5, t_span=(0.0, 1.0), batch_shape=(),
                 start=None, end=None, start_zero_derivs: int = 0, end_zero_derivs: int = 0, init=None,
                 dtype=torch.float64):
        super().__init__(dim, t_span, batch_shape, "BSpline")
        if not isinstance(degree, int) or degree < 1:
            raise ValueError(f"BSpline: degree must be an int >= 1, got {degree!r}")
        if not isinstance(n_ctrl, int) or n_ctrl < degree + 1:
            raise ValueError(f"BSpline: n_ctrl must be an int >= degree + 1 = {degree + 1}, got {n_ctrl!r}")
        for nm, k in (("start_zero_derivs", start_zero_derivs), ("end_zero_derivs", end_zero_derivs)):
            if not isinstance(k, int) or k < 0 or k >= degree:
                raise ValueError(f"BSpline: {nm} must be an int in 0..{degree - 1}, got {k!r}")
        ns = (start_zero_derivs + 1) if (start is not None or start_zero_derivs > 0) else 0
        ne = (end_zero_derivs + 1) if (end is not None or end_zero_derivs > 0) else 0
        if ns + ne > n_ctrl:
            raise ValueError(f"BSpline: {ns} + {ne} constrained control points exceed n_ctrl = {n_ctrl}")
        self.degree, self.n_ctrl = degree, n_ctrl
        self.n_start, self.n_end = ns, ne
        self.knots = clamped_knots(n_ctrl, degree, self.t_span)
        B = self.batch_shape

        def as_end(v, nm):
            if v is None:
                return None
            v = torch.as_tensor(v, dtype=dtype)
            if v.shape[-1:] != (dim,):
                raise ValueError(f"BSpline: {nm} must have last dimension {dim}, got shape {tuple(v.shape)}")
            try:
                return v.expand(*B, dim).clone()
            except RuntimeError as e:
                raise ValueError(f"BSpline: {nm} shape {tuple(v.shape)} does not broadcast to batch "
                                 f"{tuple(B)} + ({dim},)") from e

        s, e = as_end(start, "start"), as_end(end, "end")
        if init is None:
            a = s if s is not None else (e if e is not None else torch.zeros(*B, dim, dtype=dtype))
            b = e if e is not None else a
            w = torch.linspace(0, 1, n_ctrl, dtype=dtype)[:, None]
            init = a[..., None, :] * (1 - w) + b[..., None, :] * w
        init = torch.as_tensor(init, dtype=dtype)
        if init.shape[-2:] != (n_ctrl, dim):
            raise ValueError(f"BSpline: init must be (..., n_ctrl={n_ctrl}, dim={dim}), got {tuple(init.shape)}")
        init = init.expand(*B, n_ctrl, dim).clone()
        self.register_buffer("start_value", s if s is not None else torch.zeros(0, dtype=dtype))
        self.register_buffer("end_value", e if e is not None else torch.zeros(0, dtype=dtype))
        self._start_fixed, self._end_fixed = s is not None, e is not None
        # free end values (tied blocks without a fixed value) are parameters of their own
        self.start_free = nn.Parameter(init[..., :1, :].clone()) if (ns and s is None) else None
        self.end_free = nn.Parameter(init[..., -1:, :].clone()) if (ne and e is None) else None
        self.free = nn.Parameter(init[..., ns:n_ctrl - ne, :].clone())

    def _basis_np(self, t, order):
        return bspline_basis(t, self.knots, self.degree, order)

    def coefficients(self) -> torch.Tensor:
        """All control points ``(*batch, n_ctrl, dim)``, fixed and tied ones included."""
        parts = []
        if self.n_start:
            c0 = self.start_value[..., None, :] if self._start_fixed else self.start_free
            parts.append(c0.expand(*c0.shape[:-2], self.n_start, self.dim))
        parts.append(self.free)
        if self.n_end:
            c1 = self.end_value[..., None, :] if self._end_fixed else self.end_free
            parts.append(c1.expand(*c1.shape[:-2], self.n_end, self.dim))
        dt = self.free.dtype
        return torch.cat([p.to(dt) for p in parts], -2)

    @torch.no_grad()
    def fit_(self, t, y) -> "BSpline":
        """Least-squares fit of the free control points to samples ``y`` ``(*batch, T, dim)`` at times ``t``."""
        t = _check_times(t, self.t_span, "BSpline.fit_")
        y = torch.as_tensor(y, dtype=self.free.dtype)
        if y.shape[-2:] != (t.shape[0], self.dim):
            raise ValueError(f"BSpline.fit_: y must be (..., T={t.shape[0]}, dim={self.dim}), got {tuple(y.shape)}")
        y = y.expand(*self.batch_shape, t.shape[0], self.dim)
        N = self.basis(t, 0)[0]
        C = self.coefficients()
        ns, ne = self.n_start, self.n_ctrl - self.n_end
        rhs = y - N[:, :ns] @ C[..., :ns, :] - N[:, ne:] @ C[..., ne:, :]
        if self.start_free is not None or self.end_free is not None:
            raise ValueError("BSpline.fit_: only supported when tied end blocks have fixed values")
        sol = torch.linalg.lstsq(N[:, ns:ne].expand(*self.batch_shape, *N[:, ns:ne].shape), rhs).solution
        self.free.copy_(sol)
        return self


class Fourier(_LinearCurve):
    """Finite Fourier series ``y(t) = a_0 + sum_k a_k cos(k w s) + b_k sin(k w s)``, ``s = t - t0``,
    ``w = 2 pi / period`` (period defaults to the span length). Coefficients ``(*batch, 1 + 2 K, dim)``."""

    def __init__(self, dim: int, n_harmonics: int, t_span=(0.0, 1.0), period: Optional[float] = None,
                 batch_shape=(), init=None, dtype=torch.float64):
        super().__init__(dim, t_span, batch_shape, "Fourier")
        if not isinstance(n_harmonics, int) or n_harmonics < 1:
            raise ValueError(f"Fourier: n_harmonics must be an int >= 1, got {n_harmonics!r}")
        period = self.t_span[1] - self.t_span[0] if period is None else float(period)
        if not (math.isfinite(period) and period > 0):
            raise ValueError(f"Fourier: period must be positive, got {period!r}")
        self.n_harmonics, self.period = n_harmonics, period
        n = 1 + 2 * n_harmonics
        init = torch.zeros(n, dim, dtype=dtype) if init is None else torch.as_tensor(init, dtype=dtype)
        if init.shape[-2:] != (n, dim):
            raise ValueError(f"Fourier: init must be (..., {n}, {dim}), got {tuple(init.shape)}")
        self.coef = nn.Parameter(init.expand(*self.batch_shape, n, dim).clone())

    def coefficients(self):
        """The coefficients ``[a_0, a_1..a_K, b_1..b_K]`` ``(*batch, 1 + 2 K, dim)`` (the parameter ``coef``)."""
        return self.coef

    def _basis_np(self, t, order):
        w = 2 * np.pi / self.period
        k = np.arange(1, self.n_harmonics + 1)[None] * w
        ph = (t[:, None] - self.t_span[0]) * k
        out = []
        for d in range(order + 1):
            # d/ds^d cos(ks) = k^d cos(ks + d pi/2); same for sin
            c = k ** d * np.cos(ph + d * np.pi / 2)
            s = k ** d * np.sin(ph + d * np.pi / 2)
            const = np.full((t.shape[0], 1), 1.0 if d == 0 else 0.0)
            out.append(np.concatenate((const, c, s), 1))
        return out


class Polynomial(_LinearCurve):
    """Polynomial ``y(t) = sum_k c_k s^k`` in normalised time ``s = (t - t0) / (t1 - t0)``, degree ``degree``.
    Coefficients ``(*batch, degree + 1, dim)``."""

    def __init__(self, dim: int, degree: int, t_span=(0.0, 1.0), batch_shape=(), init=None, dtype=torch.float64):
        super().__init__(dim, t_span, batch_shape, "Polynomial")
        if not isinstance(degree, int) or degree < 0:
            raise ValueError(f"Polynomial: degree must be an int >= 0, got {degree!r}")
        self.degree = degree
        init = torch.zeros(degree + 1, dim, dtype=dtype) if init is None else torch.as_tensor(init, dtype=dtype)
        if init.shape[-2:] != (degree + 1, dim):
            raise ValueError(f"Polynomial: init must be (..., {degree + 1}, {dim}), got {tuple(init.shape)}")
        self.coef = nn.Parameter(init.expand(*self.batch_shape, degree + 1, dim).clone())

    def coefficients(self):
        """The coefficients ``c_0..c_degree`` ``(*batch, degree + 1, dim)`` (the parameter ``coef``)."""
        return self.coef

    def _basis_np(self, t, order):
        h = self.t_span[1] - self.t_span[0]
        s = (t - self.t_span[0]) / h
        k = np.arange(self.degree + 1)
        out = []
        for d in range(order + 1):
            # d^d/dt^d s^k = k!/(k-d)! s^(k-d) / h^d
            fall = np.ones(self.degree + 1)
            for j in range(d):
                fall = fall * (k - j)
            powk = np.clip(k - d, 0, None)
            out.append(fall[None] * s[:, None] ** powk[None] / h ** d)
        return out


class JointTrajectory(nn.Module):
    """A model's ``(q, qd, qdd)`` from a coordinate curve of size ``model.nq``.

    Curve coordinates follow ``model.q_slice``: revolute/prismatic angles, spherical rotation vectors
    ``r``, free ``[p_world, r]``, planar ``[x, y, theta]``. Velocities are the model's:
    ``psi = Jr(r) r_dot`` and ``psi_dot = Jr r_ddot + Jr_dot r_dot`` for rotations; a free joint's linear
    part ``R^T p_dot`` with derivative ``R^T p_ddot - w x (R^T p_dot)``; a planar joint's
    ``[R2(theta)^T (x_dot, y_dot); theta_dot]`` with derivative
    ``[R2^T (x_ddot, y_ddot) + theta_dot (vy, -vx); theta_ddot]``.
    """

    def __init__(self, model: Model, curve: nn.Module):
        super().__init__()
        if getattr(curve, "dim", None) != model.nq:
            raise ValueError(f"JointTrajectory: curve dim {getattr(curve, 'dim', None)} != model.nq {model.nq}")
        self.model = model
        self.curve = curve

    def forward(self, t):
        """Returns ``(q, qd, qdd)``, shaped ``(*batch, T, nq)``, ``(*batch, T, nv)``, ``(*batch, T, nv)``."""
        y, yd, ydd = self.curve(t, 2)
        m = self.model
        qd_parts, qdd_parts = [], []
        for b in range(len(m.jtype)):
            jt, n = m.jtype[b], m.nqj[b]
            if n == 0 or jt == FIXED:
                continue
            s = slice(m.q_start[b], m.q_start[b] + n)
            r, rd, rdd = y[..., s], yd[..., s], ydd[..., s]
            if jt in (REVOLUTE, PRISMATIC):
                qd_parts.append(rd); qdd_parts.append(rdd)
            elif jt == SPHERICAL:
                w, dw = _rot_rates(r, rd, rdd)
                qd_parts.append(w); qdd_parts.append(dw)
            elif jt == FREE:
                p_d, p_dd = rd[..., :3], rdd[..., :3]
                rr, rrd, rrdd = r[..., 3:], rd[..., 3:], rdd[..., 3:]
                w, dw = _rot_rates(rr, rrd, rrdd)
                Rt = so3.exp(rr).transpose(-1, -2)
                vb = (Rt @ p_d[..., None])[..., 0]
                dvb = (Rt @ p_dd[..., None])[..., 0] - torch.linalg.cross(w, vb)
                qd_parts.append(torch.cat((vb, w), -1)); qdd_parts.append(torch.cat((dvb, dw), -1))
            elif jt == PLANAR:
                c, sn = torch.cos(r[..., 2:]), torch.sin(r[..., 2:])
                x_d, y_d, th_d = rd[..., :1], rd[..., 1:2], rd[..., 2:]
                x_dd, y_dd = rdd[..., :1], rdd[..., 1:2]
                vx, vy = c * x_d + sn * y_d, -sn * x_d + c * y_d  # R2(theta)^T (x_dot, y_dot)
                ax, ay = c * x_dd + sn * y_dd + th_d * vy, -sn * x_dd + c * y_dd - th_d * vx
                qd_parts.append(torch.cat((vx, vy, th_d), -1))
                qdd_parts.append(torch.cat((ax, ay, rdd[..., 2:]), -1))
            else:
                raise ValueError(f"JointTrajectory: unsupported joint type {jt}")
        if not qd_parts:  # nv == 0
            z = y.new_zeros(y.shape[:-1] + (0,))
            return y, z, z
        return y, torch.cat(qd_parts, -1), torch.cat(qdd_parts, -1)


def _rot_rates(r, rd, rdd):
    J = so3.right_jacobian(r)
    Jd = so3.right_jacobian_dot(r, rd)
    w = (J @ rd[..., None])[..., 0]
    dw = (J @ rdd[..., None])[..., 0] + (Jd @ rd[..., None])[..., 0]
    return w, dw
