// Forward dynamics qdd = FD(q, qd, tau; base acceleration, f_ext) by the articulated-body algorithm
// (aba.h, the twin of torch_cmtm/algorithms/forward_dynamics.py::aba), batched over samples.
//
// Registered as torch.ops.torch_cmtm.aba; the Python wrapper (torch_cmtm/_cpp_derivatives.py::aba) flattens
// the batch, packs the model and raises on the singular-body flags this kernel returns.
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
                int64_t ba_stride, const T* fext, const T* pivot_min, T* qdd, bool* singular) {
  const int64_t nb = m.nb, nv = m.nv;
  std::mutex mu;
  at::parallel_for(0, N, kGrain, [&](int64_t begin, int64_t end) {
    std::vector<T> scratch(fd::kAbaBody * nb + fd::kAbaDof * nv);
    std::vector<uint8_t> bad(nb, 0);
    T *body = scratch.data(), *dof = body + fd::kAbaBody * nb;
    for (int64_t n = begin; n < end; ++n)
      fd::aba_sample(m, q + n * nv, qd + n * nv, tau + n * nv, ba + n * ba_stride,
                      fext ? fext + 6 * nb * n : nullptr, pivot_min, body, dof, qdd + n * nv, bad.data());
    bool any = false;
    for (int64_t b = 0; b < nb; ++b) any = any || bad[b];
    if (any) {  // rare: merge this chunk's flags
      std::lock_guard<std::mutex> lock(mu);
      for (int64_t b = 0; b < nb; ++b) singular[b] = singular[b] || bad[b];
    }
  });
}

std::tuple<at::Tensor, at::Tensor> aba(const at::Tensor& ints, const at::Tensor& reals, const at::Tensor& q_,
                                       const at::Tensor& qd_, const at::Tensor& tau_, const at::Tensor& base_acc_,
                                       const at::Tensor& pivot_min_, const std::optional<at::Tensor>& f_ext_) {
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
  AT_DISPATCH_FLOATING_TYPES(in.q.scalar_type(), "torch_cmtm_aba", [&] {
    const auto m = view_model<scalar_t>(ints, reals);
    auto P = [](const at::Tensor& t) { return t.data_ptr<scalar_t>(); };
    aba_kernel<scalar_t>(m, N, P(in.q), P(in.qd), P(in.qdd), P(in.ba), bas, fext.defined() ? P(fext) : nullptr,
                         P(pivot_min), P(qdd), singular.data_ptr<bool>());
  });
  return {qdd, singular};
}

}  // namespace
}  // namespace tcm

TORCH_LIBRARY_FRAGMENT(torch_cmtm, m) {
  m.def("aba(Tensor ints, Tensor reals, Tensor q, Tensor qd, Tensor tau, Tensor base_acc, Tensor pivot_min, "
        "Tensor? f_ext=None) -> (Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(torch_cmtm, CPU, m) { m.impl("aba", &tcm::aba); }
