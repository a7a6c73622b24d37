// Declarations of the tensor-level entry points bound in bindings.cpp. Every function takes the
// flattened model (ints, reals; see flat_model.h) and batched inputs with the batch flattened to N.
#pragma once

#include <ATen/core/Tensor.h>
#include <c10/util/Exception.h>

#include <optional>
#include <vector>

namespace tcm {

// forward.cpp: kinematics.BodyStates (R, p, Rr, pr, v, a, vp, ap) and, with_forces, Forces (f, fj)
std::vector<at::Tensor> forward(const at::Tensor& ints, const at::Tensor& reals, const at::Tensor& q,
                                const at::Tensor& qd, const at::Tensor& qdd, const at::Tensor& base_acc,
                                bool with_forces);
// link_kinematics.cpp: (R (N,L,3,3), p (N,L,3), v (N,L,6), a (N,L,6)) with zero base acceleration
std::vector<at::Tensor> link_kinematics(const at::Tensor& ints, const at::Tensor& reals, const at::Tensor& q,
                                        const at::Tensor& qd, const at::Tensor& qdd);
// rnea.cpp: fused inverse dynamics tau (N, nv) and the external wrench (N, 6) of Eq. (39); f_ext, when
// given, is (N, nb, 6): body-frame wrenches subtracted from each body's inertial force
at::Tensor rnea(const at::Tensor& ints, const at::Tensor& reals, const at::Tensor& q, const at::Tensor& qd,
                const at::Tensor& qdd, const at::Tensor& base_acc, const std::optional<at::Tensor>& f_ext);
at::Tensor external_wrench(const at::Tensor& ints, const at::Tensor& reals, const at::Tensor& q,
                           const at::Tensor& qd, const at::Tensor& qdd, const at::Tensor& base_acc,
                           const std::optional<at::Tensor>& f_ext);
// crba.cpp: joint-space inertia matrix (N, nv, nv)
at::Tensor mass_matrix(const at::Tensor& ints, const at::Tensor& reals, const at::Tensor& q);

}  // namespace tcm
