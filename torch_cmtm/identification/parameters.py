"""Standard inertial parameters of a model's bodies, their checks and their physical consistency.

Per body (the fixed-joint-merged links, in ``model.body_names`` order) ten numbers in Pinocchio's order
(``Inertia.toDynamicParameters``)::

    phi_b = [m, m c_x, m c_y, m c_z, I_xx, I_xy, I_yy, I_xz, I_yz, I_zz]

the mass, the first moment ``h = m c`` and the rotational inertia ``I`` about the body frame's origin, in
the body frame (the conventions page, docs/conventions.md). They enter Eq. (16) linearly.

A body is *physically consistent* when some mass density realises it; with the 4 x 4 pseudo-inertia::

    J = [[Sigma, h], [h^T, m]],   Sigma = tr(I)/2 E - I   (the second moment of the density)

that is ``J`` positive semi-definite (Wensing, Kim and Slotine 2017); strictly, ``J`` positive definite:
``m > 0`` and the inertia about the centre of mass ``I_c = I - m [c x]^T [c x]`` has eigenvalues satisfying
the strict triangle inequalities ``l_i + l_j > l_k`` (which imply ``I_c`` positive definite).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Union

import torch

from .._compat import is_functorch_wrapped
from ..algorithms.regressor import PARAMETER_NAMES, parameters_from_inertia
from ..model import Model

__all__ = ["inertial_parameters", "parameter_names", "check_parameters", "pseudo_inertia",
           "parameters_from_pseudo_inertia", "Consistency", "physical_consistency",
           "check_physical_consistency"]


def _wrapped(t: torch.Tensor) -> bool:
    return is_functorch_wrapped(t)


def inertial_parameters(model: Model) -> torch.Tensor:
    """The model's own standard parameters (nb, 10), rows in ``model.body_names`` order, columns
    ``[m, m c_x, m c_y, m c_z, I_xx, I_xy, I_yy, I_xz, I_yz, I_zz]`` (inertia about the body frame's origin,
    body frame). A fixed base's body 0 is the root link with everything welded to it.

    >>> import torch_cmtm as tc
    >>> b = tc.ModelBuilder()
    >>> _ = b.add_link("base").add_link("arm", mass=2.0, com=(0.0, 0.0, 0.5))
    >>> _ = b.add_joint("j", "revolute", "base", "arm", axis=(0, 1, 0))
    >>> tc.inertial_parameters(b.build())[1].tolist()
    [2.0, 0.0, 0.0, 1.0, 0.5, 0.0, 0.5, 0.0, 0.0, 0.0]
    """
    if not isinstance(model, Model):
        raise TypeError(f"inertial_parameters: expected a torch_cmtm.Model, got {type(model).__name__}")
    return parameters_from_inertia(model.M)


def parameter_names(model: Model) -> List[str]:
    """``"<body name>.<parameter>"`` for the nb * 10 flattened parameters (e.g. ``"panda_link3.mcx"``)."""
    return [f"{body}.{p}" for body in model.body_names for p in PARAMETER_NAMES]


def check_parameters(model: Model, phi, who: str) -> torch.Tensor:
    """``phi`` as a (nb, 10) tensor of the model's dtype and device (differentiable cast), or a clear error
    (not a tensor / wrong shape / not floating point / non-finite)."""
    if not isinstance(model, Model):
        raise TypeError(f"{who}: expected a torch_cmtm.Model, got {type(model).__name__}")
    if not isinstance(phi, torch.Tensor):
        try:
            phi = torch.as_tensor(phi, dtype=model.dtype, device=model.device)
        except Exception as e:  # noqa: BLE001
            raise TypeError(f"{who}: phi must be a (nb, 10) tensor, got {type(phi).__name__}") from e
    if not phi.dtype.is_floating_point:
        raise TypeError(f"{who}: phi must be a floating-point tensor, got {phi.dtype}")
    if tuple(phi.shape) != (model.nb, 10):
        raise ValueError(f"{who}: phi has shape {tuple(phi.shape)}, expected (nb, 10) = ({model.nb}, 10) for model "
                         f"{model.name!r} (one row per body: {', '.join(model.body_names)})")
    if not _wrapped(phi) and not bool(torch.isfinite(phi.detach()).all()):
        bad = sorted({model.body_names[int(i)] for i in (~torch.isfinite(phi.detach())).nonzero()[:, 0]})
        raise ValueError(f"{who}: phi contains non-finite values (NaN or inf) for bodies {', '.join(bad)}")
    return phi.to(dtype=model.dtype, device=model.device)


def pseudo_inertia(phi: torch.Tensor) -> torch.Tensor:
    """The 4 x 4 pseudo-inertia ``J = [[tr(I)/2 E - I, h], [h^T, m]]`` (..., 4, 4) of parameters (..., 10)."""
    m, h = phi[..., 0], phi[..., 1:4]
    xx, xy, yy, xz, yz, zz = phi[..., 4:10].unbind(-1)
    I = torch.stack((torch.stack((xx, xy, xz), -1), torch.stack((xy, yy, yz), -1),
                     torch.stack((xz, yz, zz), -1)), -2)
    tr = (xx + yy + zz)[..., None, None]
    E = torch.eye(3, dtype=phi.dtype, device=phi.device)
    Sigma = 0.5 * tr * E - I
    top = torch.cat((Sigma, h[..., :, None]), -1)
    return torch.cat((top, torch.cat((h, m[..., None]), -1)[..., None, :]), -2)


def parameters_from_pseudo_inertia(J: torch.Tensor) -> torch.Tensor:
    """The standard parameters (..., 10) of pseudo-inertias (..., 4, 4): ``I = tr(Sigma) E - Sigma``."""
    Sigma = J[..., :3, :3]
    tr = Sigma.diagonal(dim1=-2, dim2=-1).sum(-1)
    I = tr[..., None, None] * torch.eye(3, dtype=J.dtype, device=J.device) - Sigma
    I6 = torch.stack((I[..., 0, 0], I[..., 0, 1], I[..., 1, 1], I[..., 0, 2], I[..., 1, 2], I[..., 2, 2]), -1)
    return torch.cat((J[..., 3, 3, None], J[..., :3, 3], I6), -1)


@dataclass
class Consistency:
    """Per-body physical consistency of standard parameters (see the module docstring).

    Fields:

        - ``consistent``: (nb,) bool, the pseudo-inertia is positive definite (all three conditions hold).
        - ``mass``: (nb,) the masses.
        - ``principal_inertias``: (nb, 3) eigenvalues of the inertia about the centre of mass (ascending; zero
          for a massless body).
        - ``triangle_margin``: (nb,) ``min(l_i + l_j - l_k)`` over the principal inertias (> 0 when the strict
          triangle inequalities hold).
        - ``pseudo_inertia_min_eigenvalue``: (nb,) the smallest eigenvalue of ``J``.
        - ``problems``: one message per inconsistent body, naming it.
    """
    consistent: torch.Tensor
    mass: torch.Tensor
    principal_inertias: torch.Tensor
    triangle_margin: torch.Tensor
    pseudo_inertia_min_eigenvalue: torch.Tensor
    problems: List[str]


def physical_consistency(x: Union[Model, torch.Tensor], names=None) -> Consistency:
    """Which bodies of a model (or of parameters ``phi`` (nb, 10)) are physically consistent: positive mass,
    inertia about the CoM positive definite and satisfying the triangle inequalities (strictly).

    ``names`` labels the bodies in the messages (default: ``model.body_names``, or ``body <i>``).

    >>> import torch, torch_cmtm as tc
    >>> phi = torch.tensor([[1.0, 0, 0, 0, 0.1, 0, 0.1, 0, 0, 0.3]])   # I_zz > I_xx + I_yy
    >>> tc.physical_consistency(phi).problems
    ['body 0: triangle inequality violated (principal inertias about the CoM 0.1, 0.1, 0.3)']
    """
    if isinstance(x, Model):
        names = x.body_names if names is None else names
        x = inertial_parameters(x)
    phi = torch.as_tensor(x).detach().to(device="cpu", dtype=torch.float64)
    if phi.dim() != 2 or phi.shape[-1] != 10:
        raise ValueError(f"physical_consistency: expected parameters of shape (nb, 10), got {tuple(phi.shape)}")
    nb = phi.shape[0]
    names = [f"body {i}" for i in range(nb)] if names is None else list(names)
    m, h = phi[:, 0], phi[:, 1:4]
    J = pseudo_inertia(phi)
    jmin = torch.linalg.eigvalsh(J)[:, 0]
    I = J[:, :3, :3].diagonal(dim1=-2, dim2=-1).sum(-1)[:, None, None] * torch.eye(3, dtype=phi.dtype) - J[:, :3, :3]
    safe_m = torch.where(m > 0, m, torch.ones_like(m))
    hx = torch.zeros(nb, 3, 3, dtype=phi.dtype)
    hx[:, 0, 1], hx[:, 0, 2], hx[:, 1, 2] = -h[:, 2], h[:, 1], -h[:, 0]
    hx = hx - hx.transpose(-1, -2)
    Ic = I - torch.where((m > 0)[:, None, None], hx.transpose(-1, -2) @ hx / safe_m[:, None, None], torch.zeros_like(I))
    lam = torch.linalg.eigvalsh(0.5 * (Ic + Ic.transpose(-1, -2)))
    tri = torch.stack((lam[:, 0] + lam[:, 1] - lam[:, 2], lam[:, 0] + lam[:, 2] - lam[:, 1],
                       lam[:, 1] + lam[:, 2] - lam[:, 0]), -1).amin(-1)
    scale = lam.abs().amax(-1).clamp_min(1e-300)
    ok = (m > 0) & (lam[:, 0] > 0) & (tri > 1e-12 * scale) & (jmin > 0)
    problems = []
    for b in range(nb):
        if bool(ok[b]):
            continue
        if not float(m[b]) > 0:
            problems.append(f"{names[b]}: mass {float(m[b]):.6g} is not positive")
            continue
        l3 = ", ".join(f"{float(v):.6g}" for v in lam[b])
        if not float(lam[b, 0]) > 0:
            problems.append(f"{names[b]}: inertia about the CoM is not positive definite (principal inertias {l3})")
        elif not float(tri[b]) > 1e-12 * float(scale[b]):
            problems.append(f"{names[b]}: triangle inequality violated (principal inertias about the CoM {l3})")
        else:
            problems.append(f"{names[b]}: pseudo-inertia not positive definite (min eigenvalue {float(jmin[b]):.3g})")
    return Consistency(ok, m, lam, tri, jmin, problems)


def check_physical_consistency(x: Union[Model, torch.Tensor], who: str, names=None) -> None:
    """Raise a ValueError naming every physically inconsistent body of ``x`` (a model or (nb, 10) parameters)."""
    c = physical_consistency(x, names)
    if c.problems:
        raise ValueError(f"{who}: physically inconsistent inertial parameters: " + "; ".join(c.problems))
