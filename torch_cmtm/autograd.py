"""``torch.autograd.Function`` subclasses whose backward applies the analytic Jacobians (no graph through the recursions).

The Functions:
  - :class:`KinematicsFn` (q, qd, qdd) -> body poses, twists and accelerations; link frames, the CoM and
    anything a user builds on top compose by ordinary autograd (those are closed-form, not recursions);
    :class:`LinkKinematicsFn` is its fused form for link frames on the C++ path (forward kinematics);
  - :class:`DynamicsFn` (q, qd, qdd[, f_ext]; base acceleration) -> (tau, F_ex); the ZMP composes on F_ex;
    :class:`RneaFn` is its lean form for the common ``inverse_dynamics`` call on the C++ kernels;
  - :class:`ForwardDynamicsFn` (q, qd, tau, f_ext) -> qdd (the articulated-body algorithm), whose backward
    is one ``M^-1`` solve and one inverse-dynamics VJP;
  - :class:`MassMatrixFn` and :class:`MassMatrixInverseFn`: ``M(q)`` and ``M(q)^-1``.

These Functions are the one autograd path of the library: eager autograd, ``torch.func`` and
``torch.compile`` (which traces them, and the C++ custom operators inside through their fake
implementations) all go through them.

Backward passes are the O(n) VJPs of :mod:`torch_cmtm.algorithms.derivatives`, in the tangent coordinates
of the conventions page (docs/conventions.md), then mapped to the coordinates the user passed (:func:`tangent_to_coordinate_grad`).
Both support ``torch.func`` (``setup_context`` + ``generate_vmap_rule``) so ``jacrev``/``vmap`` work.
Double backward (Hessians) is not supported and raises.
"""
from __future__ import annotations

import torch

from . import so3
from ._compat import in_functorch_transform, is_functorch_wrapped
from .algorithms import derivatives as der
from .algorithms.dynamics import Forces
from .algorithms.kinematics import BodyStates
from .model import FREE, PLANAR, SPHERICAL, Model

__all__ = ["KinematicsFn", "LinkKinematicsFn", "DynamicsFn", "RneaFn", "ForwardDynamicsFn", "MassMatrixFn",
           "MassMatrixInverseFn", "RegressorFn", "tangent_to_coordinate_grad", "coordinate_jacobian"]


_MAPPED = (SPHERICAL, FREE, PLANAR)  # joints whose coordinates are not their local tangent


def tangent_to_coordinate_grad(model: Model, q: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """Map a cotangent w.r.t. the local tangent ``dq`` to one w.r.t. the coordinates ``q``.

    Spherical: ``d alpha = Jr(r) dr`` so ``g_r = Jr^T g``. Free ``[p, r]``: ``d alpha_lin = exp(r)^T dp``
    (the world position moves the body along ``R``), so ``g_p = exp(r) g_lin`` and ``g_r = Jr^T g_ang``.
    Planar ``[x, y, theta]``: the local in-plane tangent is ``R2(theta)^T (dx, dy)``, so
    ``g_xy = R2(theta) g_lin`` and ``g_theta = g_ang``. The C++ twin is csrc/vjp.cpp::coordinate_grad_kernel.
    """
    if not any(t in _MAPPED for t in model.jtype):
        return g
    from . import backend
    if backend._cpp_der_ok(q, g) and hasattr(backend._cppd, "coordinate_grad") and not g.requires_grad:
        return backend._cppd.coordinate_grad(model, q, g)
    parts, last = [], 0
    for b in range(model.nb):
        t, s, n = model.jtype[b], model.q_start[b], model.nqj[b]
        if t not in _MAPPED:
            continue
        parts.append(g[..., last:s])
        if t == SPHERICAL:
            r = q[..., s:s + 3]
            parts.append((so3.right_jacobian(r).transpose(-1, -2) @ g[..., s:s + 3, None])[..., 0])
        elif t == PLANAR:
            c, sn = torch.cos(q[..., s + 2]), torch.sin(q[..., s + 2])
            g0, g1 = g[..., s], g[..., s + 1]
            parts.append(torch.stack((c * g0 - sn * g1, sn * g0 + c * g1, g[..., s + 2]), -1))
        else:
            r = q[..., s + 3:s + 6]
            parts.append((so3.exp(r) @ g[..., s:s + 3, None])[..., 0])
            parts.append((so3.right_jacobian(r).transpose(-1, -2) @ g[..., s + 3:s + 6, None])[..., 0])
        last = s + n
    if not parts:
        return g
    parts.append(g[..., last:])
    return torch.cat(parts, -1)


def coordinate_jacobian(model: Model, q: torch.Tensor) -> torch.Tensor:
    """``d(tangent)/d(q)`` (..., nv, nq): block diagonal, identity except spherical/free/planar joints."""
    eye = torch.eye(model.nv, dtype=q.dtype, device=q.device).expand(q.shape[:-1] + (model.nv, model.nv))
    # row i of C is the cotangent map applied to the unit covector e_i: e_i^T C
    return tangent_to_coordinate_grad(model, q.unsqueeze(-2).expand(eye.shape[:-1] + (model.nq,)), eye)


def _forward_impl():
    from . import backend
    return backend


def _check_no_double_backward(*grads):
    """``create_graph=True`` runs backward with grad mode on: the result would miss the dependence of the
    saved forward states on the inputs, so refuse (torch.func transforms pass wrapped grads and are fine)."""
    if torch.compiler.is_compiling() or not torch.is_grad_enabled() or in_functorch_transform():
        return
    if any(t is not None and is_functorch_wrapped(t) for t in grads):
        return
    if any(t is not None for t in grads):
        raise RuntimeError("torch_cmtm: double backward (Hessians) through the analytic Jacobians is not "
                           "supported; use torch_cmtm.set_gradient_mode('autograd') for higher derivatives")


class KinematicsFn(torch.autograd.Function):
    """(q, qd, qdd) -> body (R, p, v, a) with zero base acceleration, and saved intermediates."""

    generate_vmap_rule = True

    @staticmethod
    def forward(q, qd, qdd, model, base_acc):
        """The body states of one forward pass, as the tuple of :class:`~torch_cmtm.algorithms.kinematics.BodyStates`."""
        bs = _forward_impl().forward_states(model, q, qd, qdd, base_acc, with_forces=False)[0]
        return tuple(bs)

    @staticmethod
    def setup_context(ctx, inputs, output):
        """Save ``q``, ``qd`` and the states; the relative poses and the intermediates are not differentiable."""
        q, qd, qdd, model, base_acc = inputs
        ctx.model = model
        ctx.set_materialize_grads(False)  # unused outputs get no zero-filled grads
        ctx.mark_non_differentiable(*output[2:4], *output[6:8])
        ctx.save_for_backward(q, qd, *output)

    @staticmethod
    def backward(ctx, gR, gp, gRr, gpr, gv, ga, gvp, gap):
        """The VJP of the body poses, twists and accelerations (``fk_vjp``), mapped to the coordinates passed."""
        _check_no_double_backward(gR, gp, gv, ga)
        q, qd, *saved = ctx.saved_tensors
        bs = BodyStates(*saved)
        m = ctx.model
        z = lambda g, like: torch.zeros_like(like) if g is None else g
        gq, gqd, gqdd = _forward_impl().fk_vjp(m, bs, qd, z(gR, bs.R), z(gp, bs.p), z(gv, bs.v), z(ga, bs.a))
        return tangent_to_coordinate_grad(m, q, gq), gqd, gqdd, None, None


class LinkKinematicsFn(torch.autograd.Function):
    """(q, qd, qdd) -> link (R, p, v, a) with zero base acceleration, by the C++ kernels only: the forward is
    the fused link kernel, the backward the link VJP kernel recomputing the forward pass per sample
    (nothing but the inputs is saved). ``backend.link_kinematics`` takes it where the C++ path applies."""

    generate_vmap_rule = True

    @staticmethod
    def forward(q, qd, qdd, model):
        """Link ``(R, p, v, a)`` in ``model.link_names`` order by the fused C++ link kernel."""
        return _forward_impl()._cpp.link_kinematics(model, q, qd, qdd)

    @staticmethod
    def setup_context(ctx, inputs, output):
        """Save only the inputs: the backward recomputes the forward pass per sample."""
        q, qd, qdd, model = inputs
        ctx.model = model
        ctx.set_materialize_grads(False)
        ctx.save_for_backward(q, qd, qdd)

    @staticmethod
    def backward(ctx, gR, gp, gv, ga):
        """The VJP of the link states (the C++ ``link_vjp``), mapped to the coordinates passed."""
        _check_no_double_backward(gR, gp, gv, ga)
        q, qd, qdd = ctx.saved_tensors
        m = ctx.model
        L = len(m.link_names)
        batch = q.shape[:-1]
        z = lambda g, *inner: q.new_zeros(batch + inner) if g is None else g
        gq, gqd, gqdd = _forward_impl()._cppd.link_vjp(m, q, qd, qdd, z(gR, L, 3, 3), z(gp, L, 3), z(gv, L, 6),
                                                       z(ga, L, 6))
        return tangent_to_coordinate_grad(m, q, gq), gqd, gqdd, None


class DynamicsFn(torch.autograd.Function):
    """(q, qd, qdd[, f_ext]) -> (tau, F_ex) with the base acceleration ``[-g; 0]`` (not differentiated).

    ``which`` ("tau", "wrench" or "both") says which outputs the caller uses. ``f_ext`` (..., nb, 6),
    optional (pass it only when there are external wrenches): body-frame wrenches subtracted from each
    body's inertial force; its cotangent is minus the force cotangents of the force balance
    (``derivatives.force_cotangents``), and it enters the q-derivative through the joint forces. On the C++
    path the forward is the fused recursion and the backward recomputes the states per sample (nothing but
    the inputs is saved); on the torch path the forward states are saved for the backward.
    """

    generate_vmap_rule = True

    @staticmethod
    def forward(q, qd, qdd, model, base_acc, which, f_ext=None):
        """``(tau, F_ex)``, followed by the saved states when the forward ran on the torch reference."""
        impl = _forward_impl()
        if impl.fused_dynamics_ok(q, qd, qdd, f_ext):
            tau = impl._cpp.rnea(model, q, qd, qdd, base_acc, f_ext) if which != "wrench" else q.new_empty(0)
            F = impl._cpp.external_wrench(model, q, qd, qdd, base_acc, f_ext) if which != "tau" else q.new_empty(0)
            return (tau, F)
        bs, fr = impl.forward_states(model, q, qd, qdd, base_acc, with_forces=True, f_ext=f_ext)
        from .algorithms.dynamics import external_wrench_from, torques_from
        tau = torques_from(model, fr.fj)
        F = external_wrench_from(model, bs, fr.fj)
        return (tau, F) + tuple(bs) + (fr.fj,)

    @staticmethod
    def setup_context(ctx, inputs, output):
        """Save the inputs (and the states of a torch-reference forward); only tau and F_ex are differentiable."""
        q, qd, qdd, model, base_acc, which = inputs[:6]
        f_ext = inputs[6] if len(inputs) > 6 else None
        ctx.model = model
        ctx.n_inputs = len(inputs)
        ctx.has_f_ext = f_ext is not None
        ctx.set_materialize_grads(False)  # the saved intermediates never get (zero-filled) grads
        ctx.mark_non_differentiable(*output[2:])
        ctx.recompute = len(output) == 2
        ctx.which = which
        ctx.save_for_backward(q, qd, qdd, base_acc, f_ext, *output[2:])

    @staticmethod
    def backward(ctx, g_tau, g_F, *unused):
        """The VJP of ``(tau, F_ex)`` (``dynamics_vjp``, or the recomputing C++ ``rnea_vjp``) in the coordinates passed."""
        _check_no_double_backward(g_tau, g_F)
        # an output the caller did not ask for is empty; torch.compile may hand it a (zero) grad all the same
        g_tau = None if ctx.which == "wrench" else g_tau
        g_F = None if ctx.which == "tau" else g_F
        q, qd, qdd, base_acc, f_ext, *saved = ctx.saved_tensors
        pad = (None,) * (ctx.n_inputs - 3)
        if g_tau is None and g_F is None:
            return (None, None, None) + pad
        m = ctx.model
        impl = _forward_impl()
        g_fext = None
        if ctx.recompute and impl.fused_dynamics_ok(q, qd, qdd, g_tau, g_F, f_ext):
            # the kernel maps the q-cotangent to the coordinates itself
            out = impl._cppd.rnea_vjp(m, q, qd, qdd, base_acc, g_tau, g_F, f_ext, coordinates=True)
            grads = out[:3] + (None, None, None)
            return grads + ((out[3] if f_ext is not None else None,) if ctx.n_inputs > 6 else ())
        if ctx.recompute:  # saved nothing (C++ forward) but cannot use the C++ backward here
            bs, fr = impl.forward_states(m, q, qd, qdd, base_acc, with_forces=True, f_ext=f_ext)
        else:
            bs, fr = BodyStates(*saved[:8]), Forces(None, saved[8])
        gq, gqd, gqdd = impl.dynamics_vjp(m, bs, fr, qd, g_tau, g_F)
        if f_ext is not None and ctx.needs_input_grad[6]:
            g_fext = impl.f_ext_vjp(m, bs, g_tau, g_F)
        grads = (tangent_to_coordinate_grad(m, q, gq), gqd, gqdd, None, None, None)
        return grads + ((g_fext,) if ctx.n_inputs > 6 else ())


class RneaFn(torch.autograd.Function):
    """(q, qd, qdd) -> tau on the C++ kernels for the common call of :func:`torch_cmtm.inverse_dynamics`
    (``_cpp.rnea_fast``): (N, nv) CPU tensors of the model's dtype, already checked, the model's gravity, no
    external wrenches, eager mode outside torch.func. ``kernel_args`` is the model's ``(ints, reals,
    base_acc)``. The forward is one rnea kernel and saves only the inputs; the backward is one rnea_vjp
    kernel, which recomputes the forward states and maps the q-cotangent to the coordinates in its lanes.
    :class:`DynamicsFn` is the general form (any device, f_ext, F_ex, torch.func, torch.compile); the two
    compute the same numbers with the same kernels (tested)."""

    @staticmethod
    def forward(ctx, q, qd, qdd, kernel_args):
        """tau (N, nv): the rnea kernel."""
        ctx.kernel_args = kernel_args
        ctx.save_for_backward(q, qd, qdd)
        ints, reals, ba = kernel_args
        return _forward_impl()._cpp._rnea_call(ints, reals, q, qd, qdd, ba)

    @staticmethod
    def backward(ctx, g_tau):
        """The VJP of tau in the coordinates of q (the rnea_vjp kernel)."""
        _check_no_double_backward(g_tau)
        q, qd, qdd = ctx.saved_tensors
        ints, reals, ba = ctx.kernel_args
        gq, gqd, gqdd, _ = _forward_impl()._cpp._rnea_vjp_call(ints, reals, q, qd, qdd, ba, g_tau, None, None,
                                                                 True)
        return gq, gqd, gqdd, None


class ForwardDynamicsFn(torch.autograd.Function):
    """(q, qd, tau, f_ext or None) -> qdd by the articulated-body algorithm; base acceleration ``[-g; 0]``.

    Backward (never autograd through ABA): ``ID(q, qd, FD(q, qd, tau)) = tau`` gives
    ``d qdd = M^-1 (d tau - d ID)`` (Carpentier & Mansard 2018), so with ``lam = M^-1 g_qdd`` (O(n): the
    factorisation of ``M`` the C++ forward leaves, or the articulated-body algorithm itself)
    ``g_tau = lam`` and ``g_(q, qd, f_ext) = -`` the inverse-dynamics VJP at ``(q, qd, qdd)`` with
    cotangent ``lam`` (:func:`backend.rnea_vjp`, fused in C++ on the CPU). The second output is that
    factorisation (empty on the torch path; not differentiable).
    """

    generate_vmap_rule = True

    @staticmethod
    def forward(q, qd, tau, model, base_acc, f_ext):
        """``(qdd, factors)``: the articulated-body solution and the factorisation of ``M`` it leaves."""
        qdd, fac = _forward_impl().aba(model, q, qd, tau, base_acc, f_ext, save_factors=True)
        return qdd, (fac if fac is not None else q.new_empty(0))

    @staticmethod
    def setup_context(ctx, inputs, output):
        """Save the inputs, ``qdd`` and the factorisation; only ``qdd`` is differentiable."""
        q, qd, tau, model, base_acc, f_ext = inputs
        ctx.model = model
        ctx.set_materialize_grads(False)
        ctx.mark_non_differentiable(output[1])
        ctx.save_for_backward(q, qd, output[0], base_acc, f_ext, output[1])

    @staticmethod
    def backward(ctx, g_qdd, _unused):
        """``lam = M^-1 g_qdd``; then ``g_tau = lam`` and minus the inverse-dynamics VJP with cotangent ``lam``."""
        _check_no_double_backward(g_qdd)
        if g_qdd is None:
            return None, None, None, None, None, None
        q, qd, qdd, base_acc, f_ext, fac = ctx.saved_tensors
        m = ctx.model
        impl = _forward_impl()
        lam = impl.minv_apply(m, q, g_qdd, factors=fac)
        out = impl.rnea_vjp(m, q, qd, qdd, base_acc, lam, None, f_ext)
        g_fext = -out[3] if f_ext is not None else None
        return -out[0], -out[1], lam, None, None, g_fext


class MassMatrixFn(torch.autograd.Function):
    """q -> M(q) (..., nv, nv) by the composite rigid body algorithm, with an analytic backward.

    ``M_ij = tau_i(q, 0, e_j)`` without gravity, so ``d<G, M>/dq = sum_j`` VJP of the inverse dynamics at
    ``(q, 0, e_j)`` with cotangent ``G[:, j]``: one batched call of the O(n) VJP over the nv unit
    accelerations (O(n^2) per state, no autograd through CRBA).
    """

    generate_vmap_rule = True

    @staticmethod
    def forward(q, model):
        """``M(q)`` by the composite rigid body algorithm (C++ on the CPU)."""
        return _forward_impl().mass_matrix_values(model, q)

    @staticmethod
    def setup_context(ctx, inputs, output):
        """Save ``q`` (the backward runs the inverse-dynamics VJP at ``(q, 0, e_j)``)."""
        ctx.model = inputs[1]
        ctx.save_for_backward(inputs[0])

    @staticmethod
    def backward(ctx, G):
        """``d<G, M(q)>/dq``, mapped to the coordinates passed."""
        _check_no_double_backward(G)
        (q,) = ctx.saved_tensors
        return _forward_impl().mass_matrix_vjp(ctx.model, q, G), None


class MassMatrixInverseFn(torch.autograd.Function):
    """q -> M(q)^-1 (..., nv, nv) by the sparse LTDL factorisation of M; backward through
    ``d(M^-1) = -M^-1 dM M^-1`` and the analytic mass-matrix VJP of :class:`MassMatrixFn`."""

    generate_vmap_rule = True

    @staticmethod
    def forward(q, model):
        """``M(q)^-1`` from the CRBA mass matrix and its sparse LTDL factorisation."""
        impl = _forward_impl()
        M = impl.mass_matrix_values(model, q)
        return impl.mass_matrix_solve(model, M, M.new_zeros(M.shape[:-2] + (0,) + M.shape[-2:]), 1.0, True)[1]

    @staticmethod
    def setup_context(ctx, inputs, output):
        """Save ``q`` and ``M^-1``."""
        ctx.model = inputs[1]
        ctx.save_for_backward(inputs[0], output)

    @staticmethod
    def backward(ctx, G):
        """``-M^-T G M^-T`` through the mass-matrix VJP, mapped to the coordinates passed."""
        _check_no_double_backward(G)
        q, Minv = ctx.saved_tensors
        GM = -(Minv.transpose(-1, -2) @ G @ Minv.transpose(-1, -2))
        return _forward_impl().mass_matrix_vjp(ctx.model, q, GM), None


class RegressorFn(torch.autograd.Function):
    """(q, qd, qdd) -> the joint-torque or external-wrench regressor (``kind`` "torque" / "wrench"), with the
    base acceleration ``[-g; 0]`` (not differentiated).

    The regressor is a closed-form function of the body states (R, p world; v, dv body frame; see
    :mod:`torch_cmtm.algorithms.regressor`): the backward maps the cotangent of Y to cotangents of the body
    states (:func:`~torch_cmtm.algorithms.regressor.regressor_vjp`) and then applies the kinematics VJP of
    Eqs. (25-27), the same as :class:`KinematicsFn`'s (the base acceleration carries gravity into the
    accelerations). On the C++ path the forward and the backward are the kernels of csrc/regressor.cpp (the
    backward recomputes the states); elsewhere the torch reference.
    """

    generate_vmap_rule = True

    @staticmethod
    def forward(q, qd, qdd, model, base_acc, kind):
        """The regressor (..., rows, nb, 10) of the states (no graph)."""
        return _forward_impl().regressor_values(model, q, qd, qdd, base_acc, kind)

    @staticmethod
    def setup_context(ctx, inputs, output):
        """Saves the inputs only (the backward recomputes the states)."""
        q, qd, qdd, model, base_acc, kind = inputs
        ctx.model, ctx.kind = model, kind
        ctx.save_for_backward(q, qd, qdd, base_acc)

    @staticmethod
    def backward(ctx, gY):
        """Cotangents of (q, qd, qdd) from the cotangent of the regressor."""
        _check_no_double_backward(gY)
        q, qd, qdd, base_acc = ctx.saved_tensors
        m = ctx.model
        impl = _forward_impl()
        if impl.regressor_vjp_ok(q, qd, qdd, gY):
            gq, gqd, gqdd = impl._cppr.regressor_vjp(m, q, qd, qdd, base_acc, gY, ctx.kind)
        else:
            from .algorithms.regressor import regressor_vjp
            bs = impl.forward_states(m, q, qd, qdd, base_acc, with_forces=False)[0]
            gR, gp, gv, ga = regressor_vjp(m, bs, gY, ctx.kind)
            gq, gqd, gqdd = impl.fk_vjp(m, bs, qd, gR, gp, gv, ga)
        return tangent_to_coordinate_grad(m, q, gq), gqd, gqdd, None, None, None
