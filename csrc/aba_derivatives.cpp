// Forward-dynamics Jacobians, fused per sample or block of lanes (the C++ path of
// torch_cmtm.forward_dynamics_jacobians):
//   qdd = ABA(q, qd, tau)                                      (aba.h)
//   dtau = d ID / d(q tangent, qd, qdd) at (q, qd, qdd)         (der::rnea_jacobians_block, Eqs. 32-38)
//   d qdd / d(q, qd) = -M^-1 dtau_(q, qd),  d qdd / d tau = M^-1 (Carpentier & Mansard 2018)
// with M = dtau_qdd factorised by the sparse LTDL of ltdl.h. W samples per step (lanes.h); everything of
// one block stays in a per-thread scratch (about 4 nv^2 + 200 nb values of the lane type) except the
// three nv x nv results.
//
// Registered as torch.ops.torch_cmtm.aba_jacobians (nb sizes the singular flags for the fake
// implementation); the wrapper is torch_cmtm/_cpp_derivatives.py.
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/zeros.h>
#include <torch/library.h>

#include <atomic>
#include <optional>
#include <tuple>
#include <vector>

#include "aba.h"
#include "derivatives.h"
#include "flat_model.h"
#include "lanes.h"
#include "ltdl.h"

namespace tcm {
namespace {

template <typename T>
void aba_jacobians_kernel(const FlatModel<T>& m, int64_t N, const T* q, const T* qd, const T* tau, const T* ba,
                          int64_t ba_stride, const T* fext, const T* pivot_min, T* J, std::atomic<bool>* singular,
                          lanes::Flag& nonfinite) {
  const int64_t nb = m.nb, nv = m.nv, nn = nv * nv;
  std::vector<int64_t> end, vend;
  der::subtree_ends(m, end, vend);
  const std::vector<int64_t> lam = ltdl::dof_parents(m), dof_vend = ltdl::dof_subtree_ends(m);
  std::vector<int64_t> dof_body(nv);
  for (int64_t b = 0; b < nb; ++b)
    for (int64_t i = 0; i < m.nqj[b]; ++i) dof_body[m.q_start[b] + i] = b;
  auto body = [&](auto tag, int64_t n0) {
    using V = typename decltype(tag)::type;
    const int64_t js = der::rnea_jacobians_scratch(nb, nv);
    V* buf = lanes::scratch<V>(fd::kAbaBody * nb + fd::kAbaDof * nv + js + 3 * nn + 18 * nv + nn + 5 * nv + 6 +
                               (fext ? 6 * nb : 0));
    V *abs = buf, *dof = abs + fd::kAbaBody * nb, *jsc = dof + fd::kAbaDof * nv, *dtau = jsc + js, *wr = dtau + 3 * nn,
      *E = wr + 18 * nv, *dinv = E + nn, *qv = dinv + nv, *qdv = qv + nv, *tv = qdv + nv, *qddv = tv + nv,
      *bav = qddv + nv, *fv = bav + 6;
    if constexpr (!lanes::is_pack<V>()) dtau = J + n0 * 3 * nn;  // one sample: straight into its output rows
    nonfinite |= lanes::load(q, nv, n0, nv, qv) | lanes::load(qd, nv, n0, nv, qdv) | lanes::load(tau, nv, n0, nv, tv);
    if (fext) nonfinite |= lanes::load(fext, 6 * nb, n0, 6 * nb, fv);
    if (ba_stride) lanes::load(ba, ba_stride, n0, 6, bav); else sm::copy6(ba, bav);
    const V* fe = fext ? static_cast<const V*>(fv) : nullptr;
    uint8_t* bad = lanes::scratch<uint8_t>(nb + nv);
    for (int64_t i = 0; i < nb + nv; ++i) bad[i] = 0;
    fd::aba_sample(m, qv, qdv, tv, bav, fe, pivot_min, abs, dof, qddv, bad);
    der::rnea_jacobians_block(m, vend.data(), qv, qdv, qddv, bav, fe, jsc, dtau, wr);
    V* H = dtau + 2 * nn;  // M = dtau / dqdd, factorised in place
    ltdl::ltdl_factor(nv, lam.data(), H, pivot_min, dinv, bad + nb);
    // [dqdd/dq | dqdd/dqd] = -M^-1 [dtau/dq | dtau/dqd], in place, then M^-1 into E
    ltdl::ltdl_solve(nv, nv, nv, lam.data(), dof_vend.data(), H, dinv, T(-1), dtau);
    ltdl::ltdl_solve(nv, nv, nv, lam.data(), dof_vend.data(), H, dinv, T(-1), dtau + nn);
    ltdl::ltdl_inverse<T>(nv, nv, lam.data(), dof_vend.data(), H, dinv, E);
    if constexpr (lanes::is_pack<V>()) {
      lanes::store_lines(dtau, 2 * nn, J, 3 * nn, n0);
      lanes::store_lines(E, nn, J + 2 * nn, 3 * nn, n0);
    } else {
      for (int64_t i = 0; i < nn; ++i) H[i] = E[i];
    }
    for (int64_t i = 0; i < nv; ++i) bad[dof_body[i]] |= bad[nb + i];
    for (int64_t b = 0; b < nb; ++b)
      if (bad[b]) singular[b].store(true, std::memory_order_relaxed);
  };
  // as rnea_jacobians: a block's 4 nv^2 values per lane must stay in L2, else the one-sample path
  if (der::lanes_fit_l2<T>(4 * nn)) {
    lanes::batch_for<T>(N, body);
  } else {
    at::parallel_for(0, N, 1, [&](int64_t b, int64_t e) {
      for (int64_t n = b; n < e; ++n) body(lanes::Tag<T>{}, n);
    });
  }
}

std::tuple<at::Tensor, at::Tensor> aba_jacobians(const at::Tensor& ints, const at::Tensor& reals,
                                                 const at::Tensor& q_, const at::Tensor& qd_, const at::Tensor& tau_,
                                                 const at::Tensor& base_acc_, const at::Tensor& pivot_min_,
                                                 int64_t nb_, const std::optional<at::Tensor>& f_ext_) {
  const char* fn = "torch_cmtm.aba_jacobians";
  const StateInputs in = check_state_inputs(fn, ints, reals, q_, qd_, tau_, base_acc_);
  const int64_t N = in.N, nv = in.nv, bas = in.ba_stride, nb = ints.data_ptr<int64_t>()[0];
  TORCH_CHECK(nb_ == nb, fn, ": nb = ", nb_, " but the model has ", nb, " bodies");
  const at::Tensor fext = check_f_ext(f_ext_, fn, N, ints, reals);
  TORCH_CHECK(pivot_min_.device().is_cpu() && pivot_min_.scalar_type() == reals.scalar_type() &&
                  pivot_min_.dim() == 1 && pivot_min_.size(0) == nv,
              fn, ": pivot_min must be a CPU tensor (nv,) of the model's dtype, got ", pivot_min_.sizes());
  const at::Tensor pivot_min = pivot_min_.contiguous();
  at::Tensor J = at::empty({N, 3, nv, nv}, in.q.options());
  std::vector<std::atomic<bool>> flags(nb);
  for (auto& f : flags) f.store(false, std::memory_order_relaxed);
  lanes::Flag bad;
  AT_DISPATCH_FLOATING_TYPES(in.q.scalar_type(), "torch_cmtm_aba_jacobians", [&] {
    const auto m = view_model<scalar_t>(ints, reals);
    auto P = [](const at::Tensor& t) { return t.data_ptr<scalar_t>(); };
    aba_jacobians_kernel<scalar_t>(m, N, P(in.q), P(in.qd), P(in.qdd), P(in.ba), bas,
                                   fext.defined() ? P(fext) : nullptr, P(pivot_min), P(J), flags.data(), bad);
  });
  TORCH_CHECK_VALUE(!bad, fn, ": q, qd, tau or f_ext contains non-finite values (NaN or inf)");
  at::Tensor singular = at::zeros({nb}, in.q.options().dtype(at::kBool));
  bool* S = singular.data_ptr<bool>();
  for (int64_t b = 0; b < nb; ++b) S[b] = flags[b].load();
  return {J, singular};
}

}  // namespace
}  // namespace tcm

TORCH_LIBRARY_FRAGMENT(torch_cmtm, m) {
  m.def("aba_jacobians(Tensor ints, Tensor reals, Tensor q, Tensor qd, Tensor tau, Tensor base_acc, "
        "Tensor pivot_min, int nb, Tensor? f_ext=None) -> (Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(torch_cmtm, CPU, m) { m.impl("aba_jacobians", &tcm::aba_jacobians); }
