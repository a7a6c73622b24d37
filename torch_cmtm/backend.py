"""Dispatch between the pure-torch reference and (later) the C++ extension and custom autograd."""
from __future__ import annotations

import torch

from .algorithms import dynamics as dyn
from .algorithms.kinematics import body_states, link_states


def _zero_acc(q):
    return q.new_zeros(q.shape[:-1] + (6,))


def link_kinematics(m, q, qd, qdd):
    bs = body_states(m, q, qd, qdd, _zero_acc(q))
    return link_states(m, bs)


def rnea(m, q, qd, qdd, base_acc):
    bs = body_states(m, q, qd, qdd, base_acc)
    return dyn.torques_from(m, dyn.body_forces(m, bs).fj)


def external_wrench(m, q, qd, qdd, base_acc):
    bs = body_states(m, q, qd, qdd, base_acc)
    return dyn.external_wrench_from(m, bs, dyn.body_forces(m, bs).fj)


def center_of_mass(m, q, qd, qdd, with_vel, with_acc):
    bs = body_states(m, q, qd, qdd, _zero_acc(q))
    return dyn.com_from_states(m, bs, with_vel, with_acc)


def mass_matrix(m, q):
    z = q.new_zeros(q.shape[:-1] + (m.nv,))
    bs = body_states(m, q, z, z, _zero_acc(q))
    return dyn.mass_matrix_from(m, bs)
