// Forward-dynamics Jacobians, fused per sample (the C++ path of torch_cmtm.forward_dynamics_jacobians):
//   qdd = ABA(q, qd, tau)                                      (aba.h)
//   dtau = d ID / d(q tangent, qd, qdd) at (q, qd, qdd)         (jacobians.cpp, Eqs. 32-38)
//   d qdd / d(q, qd) = -M^-1 dtau_(q, qd),  d qdd / d tau = M^-1 (Carpentier & Mansard 2018)
// with M = dtau_qdd factorised by the sparse LTDL of ltdl.h. Everything of one sample stays in a scratch
// buffer (about 3 nv^2 + 200 nb reals); only the three nv x nv results are written out.
//
// Registered as torch.ops.torch_cmtm.aba_jacobians; the wrapper is torch_cmtm/_cpp_derivatives.py.
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/zeros.h>
#include <torch/library.h>

#include <cstring>
#include <mutex>
#include <optional>
#include <tuple>
#include <vector>

#include "aba.h"
#include "derivatives.h"
#include "flat_model.h"
#include "ltdl.h"

namespace tcm {
namespace {

template <typename T>
void aba_jacobians_kernel(const FlatModel<T>& m, int64_t N, const T* q, const T* qd, const T* tau, const T* ba,
                          int64_t ba_stride, const T* fext, const T* pivot_min, T* J, bool* singular) {
  const int64_t nb = m.nb, nv = m.nv, nn = nv * nv, w = ltdl::padded(2 * nv), ld = ltdl::padded(nv);
  std::vector<int64_t> end, vend;
  der::subtree_ends(m, end, vend);
  const std::vector<int64_t> lam = ltdl::dof_parents(m), dof_vend = ltdl::dof_subtree_ends(m);
  std::vector<int64_t> dof_body(nv);
  for (int64_t b = 0; b < nb; ++b)
    for (int64_t i = 0; i < m.nqj[b]; ++i) dof_body[m.q_start[b] + i] = b;
  std::mutex mu;
  at::parallel_for(0, N, 1, [&](int64_t begin, int64_t stop) {
    std::vector<T> buf(fd::kAbaBody * nb + fd::kAbaDof * nv + der::rnea_jacobians_scratch(nb, nv) + 3 * nn +
                       18 * nv + nv * w + nv * ld + 2 * nv, T(0));  // aba | jacobians | dtau | wr | X | E | dinv | qdd
    T *body = buf.data(), *dof = body + fd::kAbaBody * nb, *js = dof + fd::kAbaDof * nv;
    T *dtau = js + der::rnea_jacobians_scratch(nb, nv), *wr = dtau + 3 * nn, *X = wr + 18 * nv, *E = X + nv * w,
      *dinv = E + nv * ld, *qdd = dinv + nv;
    std::vector<uint8_t> bad_body(nb, 0), bad_dof(nv, 0);
    for (int64_t n = begin; n < stop; ++n) {
      const T *qn = q + nv * n, *qdn = qd + nv * n, *ban = ba + ba_stride * n;
      const T* fn = fext ? fext + 6 * nb * n : nullptr;
      fd::aba_sample(m, qn, qdn, tau + nv * n, ban, fn, pivot_min, body, dof, qdd, bad_body.data());
      der::rnea_jacobians_sample(m, vend.data(), qn, qdn, qdd, ban, fn, js, dtau, wr);
      T* H = dtau + 2 * nn;  // M = dtau / dqdd, factorised in place
      ltdl::ltdl_factor(nv, lam.data(), H, pivot_min, dinv, bad_dof.data());
      for (int64_t i = 0; i < nv; ++i) {  // right-hand sides [dtau_dq | dtau_dqd], row i
        std::memcpy(X + i * w, dtau + i * nv, sizeof(T) * nv);
        std::memcpy(X + i * w + nv, dtau + nn + i * nv, sizeof(T) * nv);
      }
      ltdl::ltdl_solve(nv, w, lam.data(), dof_vend.data(), H, dinv, T(-1), X);
      ltdl::ltdl_inverse(nv, ld, lam.data(), dof_vend.data(), H, dinv, E);
      T* Jn = J + 3 * nn * n;
      for (int64_t i = 0; i < nv; ++i) {
        std::memcpy(Jn + i * nv, X + i * w, sizeof(T) * nv);
        std::memcpy(Jn + nn + i * nv, X + i * w + nv, sizeof(T) * nv);
        std::memcpy(Jn + 2 * nn + i * nv, E + i * ld, sizeof(T) * nv);
      }
    }
    for (int64_t i = 0; i < nv; ++i) bad_body[dof_body[i]] |= bad_dof[i];
    bool any = false;
    for (int64_t b = 0; b < nb; ++b) any = any || bad_body[b];
    if (any) {
      std::lock_guard<std::mutex> lock(mu);
      for (int64_t b = 0; b < nb; ++b) singular[b] = singular[b] || bad_body[b];
    }
  });
}

std::tuple<at::Tensor, at::Tensor> aba_jacobians(const at::Tensor& ints, const at::Tensor& reals,
                                                 const at::Tensor& q_, const at::Tensor& qd_, const at::Tensor& tau_,
                                                 const at::Tensor& base_acc_, const at::Tensor& pivot_min_,
                                                 const std::optional<at::Tensor>& f_ext_) {
  const char* fn = "torch_cmtm.aba_jacobians";
  const StateInputs in = check_state_inputs(fn, ints, reals, q_, qd_, tau_, base_acc_);
  const int64_t N = in.N, nv = in.nv, bas = in.ba_stride, nb = ints.data_ptr<int64_t>()[0];
  const at::Tensor fext = check_f_ext(f_ext_, fn, N, ints, reals);
  TORCH_CHECK(pivot_min_.device().is_cpu() && pivot_min_.scalar_type() == reals.scalar_type() &&
                  pivot_min_.dim() == 1 && pivot_min_.size(0) == nv,
              fn, ": pivot_min must be a CPU tensor (nv,) of the model's dtype, got ", pivot_min_.sizes());
  const at::Tensor pivot_min = pivot_min_.contiguous();
  at::Tensor J = at::empty({N, 3, nv, nv}, in.q.options());
  at::Tensor singular = at::zeros({nb}, in.q.options().dtype(at::kBool));
  AT_DISPATCH_FLOATING_TYPES(in.q.scalar_type(), "torch_cmtm_aba_jacobians", [&] {
    const auto m = view_model<scalar_t>(ints, reals);
    auto P = [](const at::Tensor& t) { return t.data_ptr<scalar_t>(); };
    aba_jacobians_kernel<scalar_t>(m, N, P(in.q), P(in.qd), P(in.qdd), P(in.ba), bas,
                                   fext.defined() ? P(fext) : nullptr, P(pivot_min), P(J), singular.data_ptr<bool>());
  });
  return {J, singular};
}

}  // namespace
}  // namespace tcm

TORCH_LIBRARY_FRAGMENT(torch_cmtm, m) {
  m.def("aba_jacobians(Tensor ints, Tensor reals, Tensor q, Tensor qd, Tensor tau, Tensor base_acc, "
        "Tensor pivot_min, Tensor? f_ext=None) -> (Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(torch_cmtm, CPU, m) { m.impl("aba_jacobians", &tcm::aba_jacobians); }
