// Forward dynamics qdd = FD(q, qd, tau; base acceleration, f_ext) by the articulated-body algorithm
// (aba.h, the twin of torch_cmtm/algorithms/forward_dynamics.py::aba), batched over samples.
//
// Registered as torch.ops.torch_cmtm.aba (qdd, the singular-body flags and, with save_factors, the
// factorisation of M) and torch.ops.torch_cmtm.aba_solve (M^-1 x from that factorisation, O(n): the
// backward of torch_cmtm.autograd.ForwardDynamicsFn). The Python wrappers (torch_cmtm/_cpp_derivatives.py)
// flatten the batch and pack the model; Python raises on the flags.
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/zeros.h>
#include <torch/library.h>

#include <mutex>
#include <optional>
#include <tuple>
#include <vector>

#include "aba.h"
#include "flat_model.h"

namespace tcm {
namespace {

template <typename T>
void aba_kernel(const FlatModel<T>& m, int64_t N, const T* q, const T* qd, const T* tau, const T* ba,
                int64_t ba_stride, const T* fext, const T* pivot_min, T* qdd, bool* singular, T* fac) {
  const int64_t nb = m.nb, nv = m.nv;
  std::mutex mu;
  at::parallel_for(0, N, kGrain, [&](int64_t begin, int64_t end) {
    std::vector<T> scratch(fd::kAbaBody * nb + fd::kAbaDof * nv);
    std::vector<uint8_t> bad(nb, 0);
    T *body = scratch.data(), *dof = body + fd::kAbaBody * nb;
    for (int64_t n = begin; n < end; ++n)
      fd::aba_sample(m, q + n * nv, qd + n * nv, tau + n * nv, ba + n * ba_stride,
                      fext ? fext + 6 * nb * n : nullptr, pivot_min, body, dof, qdd + n * nv, bad.data(),
                      fac ? fac + fd::factor_size(nb, nv) * n : nullptr);
    bool any = false;
    for (int64_t b = 0; b < nb; ++b) any = any || bad[b];
    if (any) {  // rare: merge this chunk's flags
      std::lock_guard<std::mutex> lock(mu);
      for (int64_t b = 0; b < nb; ++b) singular[b] = singular[b] || bad[b];
    }
  });
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> aba(const at::Tensor& ints, const at::Tensor& reals,
                                                   const at::Tensor& q_, const at::Tensor& qd_, const at::Tensor& tau_,
                                                   const at::Tensor& base_acc_, const at::Tensor& pivot_min_,
                                                   const std::optional<at::Tensor>& f_ext_, bool save_factors) {
  const char* fn = "torch_cmtm.aba";
  // tau takes the place of qdd in the shared state checks
  const StateInputs in = check_state_inputs(fn, ints, reals, q_, qd_, tau_, base_acc_);
  const int64_t N = in.N, nv = in.nv, bas = in.ba_stride, nb = ints.data_ptr<int64_t>()[0];
  const at::Tensor fext = check_f_ext(f_ext_, fn, N, ints, reals);
  TORCH_CHECK(pivot_min_.device().is_cpu() && pivot_min_.scalar_type() == reals.scalar_type() &&
                  pivot_min_.dim() == 1 && pivot_min_.size(0) == nv,
              fn, ": pivot_min must be a CPU tensor (nv,) of the model's dtype, got ", pivot_min_.sizes());
  const at::Tensor pivot_min = pivot_min_.contiguous();
  at::Tensor qdd = at::empty({N, nv}, in.q.options());
  at::Tensor singular = at::zeros({nb}, in.q.options().dtype(at::kBool));
  at::Tensor fac = save_factors ? at::empty({N, fd::factor_size(nb, nv)}, in.q.options()) : at::empty({0}, in.q.options());
  AT_DISPATCH_FLOATING_TYPES(in.q.scalar_type(), "torch_cmtm_aba", [&] {
    const auto m = view_model<scalar_t>(ints, reals);
    auto P = [](const at::Tensor& t) { return t.data_ptr<scalar_t>(); };
    aba_kernel<scalar_t>(m, N, P(in.q), P(in.qd), P(in.qdd), P(in.ba), bas, fext.defined() ? P(fext) : nullptr,
                         P(pivot_min), P(qdd), singular.data_ptr<bool>(), save_factors ? P(fac) : nullptr);
  });
  return {qdd, singular, fac};
}

// M^-1 x (N, nv) from the factorisations (N, factor_size) that aba returns with save_factors.
at::Tensor aba_solve(const at::Tensor& ints, const at::Tensor& reals, const at::Tensor& fac_, const at::Tensor& x_) {
  const char* fn = "torch_cmtm.aba_solve";
  check_flat_model(ints, reals);
  const int64_t nb = ints.data_ptr<int64_t>()[0], nv = ints.data_ptr<int64_t>()[1];
  TORCH_CHECK(x_.dim() == 2 && x_.size(1) == nv, fn, ": x must be (N, ", nv, "), got ", x_.sizes());
  const int64_t N = x_.size(0);
  const at::Tensor x = check_joint_input(x_, fn, "x", N, nv, reals);
  TORCH_CHECK(fac_.device().is_cpu() && fac_.scalar_type() == reals.scalar_type() && fac_.dim() == 2 &&
                  fac_.size(0) == N && fac_.size(1) == fd::factor_size(nb, nv),
              fn, ": factors must be (", N, ", ", fd::factor_size(nb, nv), ") of the model's dtype, got ", fac_.sizes());
  const at::Tensor fac = fac_.contiguous();
  at::Tensor out = at::empty({N, nv}, x.options());
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "torch_cmtm_aba_solve", [&] {
    const auto m = view_model<scalar_t>(ints, reals);
    const scalar_t *F = fac.data_ptr<scalar_t>(), *X = x.data_ptr<scalar_t>();
    scalar_t* O = out.data_ptr<scalar_t>();
    const int64_t fs = fd::factor_size(nb, nv);
    at::parallel_for(0, N, kGrain, [&](int64_t begin, int64_t end) {
      std::vector<scalar_t> scratch(12 * nb + nv);
      for (int64_t n = begin; n < end; ++n) fd::aba_solve_sample(m, F + fs * n, X + nv * n, scratch.data(), O + nv * n);
    });
  });
  return out;
}

}  // namespace
}  // namespace tcm

TORCH_LIBRARY_FRAGMENT(torch_cmtm, m) {
  m.def("aba(Tensor ints, Tensor reals, Tensor q, Tensor qd, Tensor tau, Tensor base_acc, Tensor pivot_min, "
        "Tensor? f_ext=None, bool save_factors=False) -> (Tensor, Tensor, Tensor)");
  m.def("aba_solve(Tensor ints, Tensor reals, Tensor factors, Tensor x) -> Tensor");
}

TORCH_LIBRARY_IMPL(torch_cmtm, CPU, m) {
  m.impl("aba", &tcm::aba);
  m.impl("aba_solve", &tcm::aba_solve);
}
