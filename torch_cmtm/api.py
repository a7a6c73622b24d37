"""Public kinematics and dynamics functions.

Every function validates its inputs, casts the model to the inputs' dtype/device, then evaluates the
recursions; gradients come from the analytic Jacobians (:mod:`torch_cmtm.autograd`) unless the
gradient mode is ``"autograd"`` (the pure-autograd twin, see :func:`set_gradient_mode`).
"""
from __future__ import annotations

from typing import Optional

import torch

from . import _cpp, backend
from ._compat import is_functorch_wrapped
from .algorithms import dynamics as dyn
from .model import Model
from .spatial import A, cmtm
from .validation import check_f_ext, check_state, gravity_acc

__all__ = ["FKResult", "forward_kinematics", "inverse_dynamics", "joint_forces", "external_wrench", "zmp",
           "center_of_mass", "mass_matrix", "mass_matrix_inverse", "bias_forces", "forward_dynamics",
           "contact_wrench"]


class FKResult:
    """Link states in ``model.link_names`` order: R (..., L, 3, 3), p (..., L, 3) in the world;
    v, w, dv, dw (..., L, 3) in the link frame; ``X`` (..., L, 18, 18) the world CMTM of each link."""

    __slots__ = ("R", "p", "v", "w", "dv", "dw")

    def __init__(self, R, p, v, w, dv, dw):
        self.R, self.p, self.v, self.w, self.dv, self.dw = R, p, v, w, dv, dw

    @property
    def twist(self) -> torch.Tensor:
        """The body twist ``[v; w]`` (..., L, 6) of every link, in the link frame."""
        return torch.cat((self.v, self.w), -1)

    @property
    def acc(self) -> torch.Tensor:
        """The body acceleration ``[dv; dw]`` (..., L, 6), the time derivative of :attr:`twist` (link frame)."""
        return torch.cat((self.dv, self.dw), -1)

    @property
    def X(self) -> torch.Tensor:
        """Eq. (10) for every link (formed on demand)."""
        return cmtm(A(self.p, self.R), self.twist, self.acc)

    def __iter__(self):
        return iter((self.R, self.p, self.v, self.w, self.dv, self.dw))


def forward_kinematics(model: Model, q, qd=None, qdd=None) -> FKResult:
    """Pose, body velocity and body acceleration of every link by CMTM products (no gravity)."""
    m, q, qd, qdd = check_state(model, "forward_kinematics", q, qd, qdd)
    R, p, v, a = backend.link_kinematics(m, q, qd, qdd)
    return FKResult(R, p, v[..., :3], v[..., 3:], a[..., :3], a[..., 3:])


def inverse_dynamics(model: Model, q, qd, qdd, gravity=None, f_ext=None) -> torch.Tensor:
    """Joint torques ``tau`` (..., nv) (Eq. 36); a floating base's first 6 are its wrench in the base frame.

    ``f_ext`` (..., nb, 6), optional: external wrenches, one per body (``model.nb`` bodies: the
    fixed-joint-merged links, in body order; :func:`contact_wrench` builds the entry of a world-frame force
    at a point of a link), each in its body frame as ``[force; moment]`` about the body origin (Pinocchio's
    ``fext`` of ``rnea``/``aba``, which is given per joint in the joint frame: body ``b`` is the child of
    joint ``model.body_joint_names[b]``). They are subtracted from each body's inertial force before the
    force balance, ``f_b = M dv - [v .]^T M v - fext_b`` (Eq. 18). A ``(nb, 6)`` tensor is shared by the
    batch.
    """
    if gravity is None and f_ext is None and not torch.compiler.is_compiling():
        tau = _cpp.rnea_fast(model, q, qd, qdd)  # the common call, validated in one pass (None otherwise)
        if tau is not None:
            return tau
    m, q, qd, qdd = check_state(model, "inverse_dynamics", q, qd, qdd, need=("q", "qd", "qdd"))
    fe = check_f_ext(m, "inverse_dynamics", f_ext, q)
    return backend.rnea(m, q, qd, qdd, gravity_acc(m, gravity, q), fe)


def joint_forces(model: Model, q, qd, qdd, gravity=None, f_ext=None):
    """Per body: inertial forces ``f_b`` (Eq. 18, minus ``f_ext`` when given) and joint constraint forces
    ``f_b^{p(b)}`` (Eq. 31), each (..., nb, 6) in the body frame (bodies are fixed-joint-merged links; see
    ``model.parent``). ``f_ext`` as in :func:`inverse_dynamics`."""
    m, q, qd, qdd = check_state(model, "joint_forces", q, qd, qdd, need=("q", "qd", "qdd"))
    fe = check_f_ext(m, "joint_forces", f_ext, q)
    return backend.joint_forces(m, q, qd, qdd, gravity_acc(m, gravity, q), fe)


def external_wrench(model: Model, q, qd, qdd, gravity=None, f_ext=None) -> torch.Tensor:
    """``F_ex`` (..., 6) of Eq. (39): the wrench the world applies to the root, world frame, about the origin.

    With external wrenches ``f_ext`` (as in :func:`inverse_dynamics`), the wrench the world must add to them.
    """
    m, q, qd, qdd = check_state(model, "external_wrench", q, qd, qdd, need=("q", "qd", "qdd"))
    fe = check_f_ext(m, "external_wrench", f_ext, q)
    return backend.external_wrench(m, q, qd, qdd, gravity_acc(m, gravity, q), fe)


def zmp(model: Model, q, qd, qdd, plane_height: float = 0.0, gravity=None, f_ext=None) -> torch.Tensor:
    """Zero-moment point (..., 2) on the plane ``z = plane_height`` (Eq. 40 generalised; the formula is on
    the conventions page, docs/conventions.md) of :func:`external_wrench` (``f_ext`` as in
    :func:`inverse_dynamics`)."""
    m, q, qd, qdd = check_state(model, "zmp", q, qd, qdd, need=("q", "qd", "qdd"))
    fe = check_f_ext(m, "zmp", f_ext, q)
    F = backend.external_wrench(m, q, qd, qdd, gravity_acc(m, gravity, q), fe)
    return dyn.zmp_from_wrench(F, plane_height)


def center_of_mass(model: Model, q, qd=None, qdd=None):
    """CoM position (..., 3) in the world; with ``qd`` also its velocity, with ``qdd`` its acceleration.

    Returns the position alone, or a tuple ``(c, c_dot[, c_ddot])``.
    """
    m, q, qd_, qdd_ = check_state(model, "center_of_mass", q, qd, qdd)
    out = backend.center_of_mass(m, q, qd_, qdd_, qd is not None, qdd is not None)
    return out[0] if len(out) == 1 else tuple(out)


def mass_matrix(model: Model, q) -> torch.Tensor:
    """Joint-space inertia matrix (..., nv, nv) by the composite rigid body algorithm (= dtau/dqdd).

    Its gradient with respect to ``q`` is analytic (:class:`torch_cmtm.autograd.MassMatrixFn`: the
    inverse-dynamics VJP at ``(q, 0, e_j)`` for every column ``j``, O(n^2)).
    """
    m, q, qd, qdd = check_state(model, "mass_matrix", q)
    return backend.mass_matrix(m, q)


def mass_matrix_inverse(model: Model, q) -> torch.Tensor:
    """``M(q)^-1`` (..., nv, nv): the inverse of :func:`mass_matrix` by its sparse LTDL factorisation
    (Featherstone's ``M = L^T D L``, no fill-in along the tree; C++ on the CPU).

    Differentiable with respect to ``q`` (``d(M^-1) = -M^-1 dM M^-1`` with the analytic mass-matrix
    VJP). To apply ``M^-1`` to a few vectors ``b`` (..., nv) without forming it, use the O(n)
    articulated-body solve ``forward_dynamics(model, q, 0 * b, b, gravity=(0, 0, 0))``. Raises
    ``ValueError`` naming the joints when ``M`` is singular.
    """
    m, q, qd, qdd = check_state(model, "mass_matrix_inverse", q)
    return backend.mass_matrix_inverse(m, q)


def bias_forces(model: Model, q, qd, gravity=None) -> torch.Tensor:
    """``tau(q, qd, qdd = 0)``: Coriolis, centrifugal and gravity terms (..., nv)."""
    m, q, qd, qdd = check_state(model, "bias_forces", q, qd, None, need=("q", "qd"))
    return backend.rnea(m, q, qd, torch.zeros_like(qd), gravity_acc(m, gravity, q))


def contact_wrench(model: Model, q, link: str, force_world, point_world=None, point_local=None) -> torch.Tensor:
    """The ``f_ext`` (..., nb, 6) of one force applied at a point of a link (a contact).

    ``force_world`` (..., 3) is the force in world coordinates, applied at ``point_world`` (..., 3, world
    coordinates) or at ``point_local`` (..., 3, in the frame of ``link``); with neither, at the link's
    origin. The result is zero except for the row of the link's body, which holds the wrench in the
    body frame, ``[R^T f; x_b x R^T f]`` about the body origin (``R`` the body's world rotation, ``x_b``
    the point in body coordinates): the convention of ``f_ext`` in :func:`inverse_dynamics` and
    :func:`forward_dynamics`. Sum the results for several contacts. Differentiable with respect to
    ``q`` (analytic forward-kinematics backward), the force and the point.
    """
    fn = "contact_wrench"
    if point_world is not None and point_local is not None:
        raise ValueError(f"{fn}: give point_world or point_local, not both")
    m, q, qd, qdd = check_state(model, fn, q)
    li = m.link(link)
    b = m.link_body[li]
    like = q.new_zeros(q.shape[:-1] + (3,))
    f = _vec3(fn, "force_world", force_world, like)
    bs = backend.body_kinematics(m, q, qd, qdd)
    R, p = bs.R[..., b, :, :], bs.p[..., b, :]
    Rt = R.transpose(-1, -2)
    fb = (Rt @ f[..., None])[..., 0]
    if point_world is not None:
        x = (Rt @ (_vec3(fn, "point_world", point_world, like) - p)[..., None])[..., 0]
    else:
        xl = like if point_local is None else _vec3(fn, "point_local", point_local, like)
        x = m.link_p[li] + (m.link_R[li] @ xl[..., None])[..., 0]
    w = torch.cat((fb, torch.linalg.cross(x.expand_as(fb), fb)), -1)
    out = q.new_zeros(w.shape[:-1] + (m.nb, 6))
    onehot = torch.zeros(m.nb, 1, dtype=q.dtype, device=q.device)
    onehot[b] = 1
    return out + onehot * w.unsqueeze(-2)


def _vec3(fn: str, name: str, x, like: torch.Tensor) -> torch.Tensor:
    """A (..., 3) tensor of ``like``'s dtype/device broadcast against ``like``'s batch shape."""
    t = torch.as_tensor(x, dtype=like.dtype, device=like.device) if not isinstance(x, torch.Tensor) else x
    if t.dtype != like.dtype:
        raise TypeError(f"{fn}: {name} has dtype {t.dtype}, expected {like.dtype} (the dtype of q)")
    if t.device != like.device:
        raise ValueError(f"{fn}: {name} is on {t.device} but q is on {like.device}")
    if t.dim() == 0 or t.shape[-1] != 3:
        raise ValueError(f"{fn}: {name} has shape {tuple(t.shape)}, expected (..., 3)")
    if not is_functorch_wrapped(t) and not bool(torch.isfinite(t).all()):
        raise ValueError(f"{fn}: {name} contains non-finite values (NaN or inf)")
    try:
        return torch.broadcast_tensors(t, like)[0]
    except RuntimeError as e:
        raise ValueError(f"{fn}: {name} of shape {tuple(t.shape)} does not broadcast to the batch shape "
                         f"{tuple(like.shape[:-1])} of q") from e


def forward_dynamics(model: Model, q, qd, tau, gravity=None, f_ext=None) -> torch.Tensor:
    """Joint accelerations ``qdd`` (..., nv) solving ``inverse_dynamics(q, qd, qdd, f_ext) = tau``.

    By the articulated-body algorithm in O(n) (torch reference ``algorithms/forward_dynamics.py`` on any
    device, its C++ twin on the CPU); every joint type. ``tau`` (..., nv) are the joint forces (a floating
    base's first 6 its wrench in the base frame, usually zero); ``f_ext`` (..., nb, 6), optional, external
    wrenches per body, body frame, ``[force; moment]`` about the body origin, as in
    :func:`inverse_dynamics` (:func:`contact_wrench` builds them). Gradients with respect to ``q``,
    ``qd``, ``tau`` and ``f_ext`` come from the analytic inverse-dynamics VJP and one ``M^-1`` solve
    (:class:`torch_cmtm.autograd.ForwardDynamicsFn`).

    Raises ``ValueError`` naming the joints when the mass matrix is singular (a joint that moves no
    inertia, e.g. a massless leaf body).
    """
    fn = "forward_dynamics"
    m, q, qd, tau = check_state(model, fn, q, qd, tau, need=("q", "qd", "qdd"), names=("q", "qd", "tau"))
    fe = check_f_ext(m, fn, f_ext, q)
    return backend.forward_dynamics(m, q, qd, tau, gravity_acc(m, gravity, q), fe)
