// Forward dynamics qdd = FD(q, qd, tau; base acceleration, f_ext) by the articulated-body algorithm
// (aba.h, the twin of torch_cmtm/algorithms/forward_dynamics.py::aba), W samples per step (lanes.h).
//
// Registered as torch.ops.torch_cmtm.aba (qdd, the singular-body flags and, with save_factors, the
// factorisation of M) and torch.ops.torch_cmtm.aba_solve (M^-1 x from that factorisation, O(n): the
// backward of torch_cmtm.autograd.ForwardDynamicsFn). q, qd, tau may also be one state (nv,) (then qdd is
// (nv,) and f_ext (nb, 6)); nb, the model's body count, sizes the outputs for the fake implementation
// (torch_cmtm/_cpp_fake.py). The Python wrappers (torch_cmtm/_cpp_derivatives.py) flatten the batch and
// pass the model's one packing; Python raises on the flags.
#include <ATen/Dispatch.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/zeros.h>
#include <torch/library.h>

#include <atomic>
#include <optional>
#include <tuple>
#include <vector>

#include "aba.h"
#include "flat_model.h"
#include "lanes.h"

namespace tcm {
namespace {

// Per-body singular flags, merged from every thread (rare: only a singular mass matrix sets one).
struct BodyFlags {
  std::vector<std::atomic<bool>> f;
  explicit BodyFlags(int64_t nb) : f(nb) {
    for (auto& x : f) x.store(false, std::memory_order_relaxed);
  }
  void merge(const uint8_t* bad, int64_t nb) {
    for (int64_t b = 0; b < nb; ++b)
      if (bad[b]) f[b].store(true, std::memory_order_relaxed);
  }
};

template <typename T>
void aba_kernel(const FlatModel<T>& m, int64_t N, const T* q, const T* qd, const T* tau, const T* ba,
                int64_t ba_stride, const T* fext, const T* pivot_min, T* qdd, BodyFlags& singular, T* fac,
                lanes::Flag& nonfinite) {
  const int64_t nb = m.nb, nv = m.nv, fs = fd::factor_size(nb, nv);
  lanes::batch_for<T>(N, [&](auto tag, int64_t n0) {
    using V = typename decltype(tag)::type;
    V* buf = lanes::scratch<V>(fd::kAbaBody * nb + fd::kAbaDof * nv + 4 * nv + 6 + (fext ? 6 * nb : 0) +
                               (fac ? fs : 0));
    V *body = buf, *dof = body + fd::kAbaBody * nb, *qv = dof + fd::kAbaDof * nv, *qdv = qv + nv, *tv = qdv + nv,
      *ov = tv + nv, *bav = ov + nv, *fv = bav + 6, *facv = fv + (fext ? 6 * nb : 0);
    nonfinite |= lanes::load(q, nv, n0, nv, qv) | lanes::load(qd, nv, n0, nv, qdv) | lanes::load(tau, nv, n0, nv, tv);
    if (fext) nonfinite |= lanes::load(fext, 6 * nb, n0, 6 * nb, fv);
    if (ba_stride) lanes::load(ba, ba_stride, n0, 6, bav); else sm::copy6(ba, bav);
    uint8_t* bad = lanes::scratch<uint8_t>(nb);
    for (int64_t b = 0; b < nb; ++b) bad[b] = 0;
    fd::aba_sample(m, qv, qdv, tv, bav, fext ? static_cast<const V*>(fv) : nullptr, pivot_min, body, dof, ov, bad,
                   fac ? facv : static_cast<V*>(nullptr));
    lanes::store(ov, nv, qdd, nv, n0);
    if (fac) lanes::store(facv, fs, fac, fs, n0);
    singular.merge(bad, nb);
  });
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> aba(const at::Tensor& ints, const at::Tensor& reals,
                                                   const at::Tensor& q_, const at::Tensor& qd_, const at::Tensor& tau_,
                                                   const at::Tensor& base_acc_, const at::Tensor& pivot_min_,
                                                   int64_t nb_, const std::optional<at::Tensor>& f_ext_,
                                                   bool save_factors) {
  const char* fn = "torch_cmtm.aba";
  // tau takes the place of qdd in the shared state checks
  const StateInputs in = check_state_inputs(fn, ints, reals, q_, qd_, tau_, base_acc_, /*one_state=*/true);
  const int64_t N = in.N, nv = in.nv, bas = in.ba_stride, nb = ints.data_ptr<int64_t>()[0];
  TORCH_CHECK(nb_ == nb, fn, ": nb = ", nb_, " but the model has ", nb, " bodies");
  const at::Tensor fext = check_f_ext(f_ext_, fn, N, ints, reals, in.single);
  TORCH_CHECK(pivot_min_.device().is_cpu() && pivot_min_.scalar_type() == reals.scalar_type() &&
                  pivot_min_.dim() == 1 && pivot_min_.size(0) == nv,
              fn, ": pivot_min must be a CPU tensor (nv,) of the model's dtype, got ", pivot_min_.sizes());
  const at::Tensor pivot_min = pivot_min_.contiguous();
  at::Tensor qdd = in.single ? at::empty({nv}, in.q.options()) : at::empty({N, nv}, in.q.options());
  at::Tensor fac = save_factors ? at::empty({N, fd::factor_size(nb, nv)}, in.q.options()) : at::empty({0}, in.q.options());
  BodyFlags flags(nb);
  lanes::Flag bad;
  AT_DISPATCH_FLOATING_TYPES(in.q.scalar_type(), "torch_cmtm_aba", [&] {
    const auto m = view_model<scalar_t>(ints, reals);
    auto P = [](const at::Tensor& t) { return t.data_ptr<scalar_t>(); };
    aba_kernel<scalar_t>(m, N, P(in.q), P(in.qd), P(in.qdd), P(in.ba), bas, fext.defined() ? P(fext) : nullptr,
                         P(pivot_min), P(qdd), flags, save_factors ? P(fac) : nullptr, bad);
  });
  TORCH_CHECK_VALUE(!bad, fn, ": q, qd, tau or f_ext contains non-finite values (NaN or inf)");
  at::Tensor singular = at::zeros({nb}, in.q.options().dtype(at::kBool));
  bool* S = singular.data_ptr<bool>();
  for (int64_t b = 0; b < nb; ++b) S[b] = flags.f[b].load();
  return {qdd, singular, fac};
}

// M^-1 x (N, nv) from the factorisations (N, factor_size) that aba returns with save_factors.
at::Tensor aba_solve(const at::Tensor& ints, const at::Tensor& reals, const at::Tensor& fac_, const at::Tensor& x_) {
  const char* fn = "torch_cmtm.aba_solve";
  check_flat_model(ints, reals);
  const int64_t nb = ints.data_ptr<int64_t>()[0], nv = ints.data_ptr<int64_t>()[1];
  TORCH_CHECK(x_.dim() == 2 && x_.size(1) == nv, fn, ": x must be (N, ", nv, "), got ", x_.sizes());
  const int64_t N = x_.size(0), fs = fd::factor_size(nb, nv);
  const at::Tensor x = check_joint_input(x_, fn, "x", N, nv, reals);
  TORCH_CHECK(fac_.device().is_cpu() && fac_.scalar_type() == reals.scalar_type() && fac_.dim() == 2 &&
                  fac_.size(0) == N && fac_.size(1) == fs,
              fn, ": factors must be (", N, ", ", fs, ") of the model's dtype, got ", fac_.sizes());
  const at::Tensor fac = fac_.contiguous();
  at::Tensor out = at::empty({N, nv}, x.options());
  lanes::Flag bad;
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "torch_cmtm_aba_solve", [&] {
    const auto m = view_model<scalar_t>(ints, reals);
    const scalar_t *F = fac.data_ptr<scalar_t>(), *X = x.data_ptr<scalar_t>();
    scalar_t* O = out.data_ptr<scalar_t>();
    lanes::batch_for<scalar_t>(N, [&](auto tag, int64_t n0) {
      using V = typename decltype(tag)::type;
      V* buf = lanes::scratch<V>(fs + 12 * nb + 3 * nv);
      V *facv = buf, *sc = facv + fs, *xv = sc + 12 * nb + nv, *ov = xv + nv;
      lanes::load(F, fs, n0, fs, facv);
      bad |= lanes::load(X, nv, n0, nv, xv);
      fd::aba_solve_sample(m, facv, xv, sc, ov);
      lanes::store(ov, nv, O, nv, n0);
    });
  });
  TORCH_CHECK_VALUE(!bad, fn, ": x contains non-finite values (NaN or inf)");
  return out;
}

}  // namespace
}  // namespace tcm

TORCH_LIBRARY_FRAGMENT(torch_cmtm, m) {
  m.def("aba(Tensor ints, Tensor reals, Tensor q, Tensor qd, Tensor tau, Tensor base_acc, Tensor pivot_min, "
        "int nb, Tensor? f_ext=None, bool save_factors=False) -> (Tensor, Tensor, Tensor)");
  m.def("aba_solve(Tensor ints, Tensor reals, Tensor factors, Tensor x) -> Tensor");
}

TORCH_LIBRARY_IMPL(torch_cmtm, CPU, m) {
  m.impl("aba", &tcm::aba);
  m.impl("aba_solve", &tcm::aba_solve);
}
