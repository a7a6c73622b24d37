// Fused recursive Newton-Euler inverse dynamics (the hot path): the forward CMTM recursion (Eq. 10),
// inertial forces (Eq. 18), the backward force balance f_b^{p(b)} = f_b + sum_c A_c^{-T} f_c^{b} (Eq. 31)
// and tau_b = K_b^T f_b^{p(b)} (Eq. 36), or the external wrench F_ex (Eq. 39). Nothing per body is
// written to memory outside a per-task scratch buffer allocated once per parallel chunk.
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>

#include <vector>

#include "ops.h"
#include "recursion.h"

namespace tcm {

namespace {

// Per parallel chunk, one scratch of the forward states of a sample (recursion.h's forward_sample):
// Rr 9, pr 3, then v, a, vp, ap, fj 6 each, per body.
template <typename T>
struct Scratch {
  std::vector<T> buf;
  T *Rr, *pr, *v, *a, *vp, *ap, *fj;
  explicit Scratch(int64_t nb) : buf(42 * nb) {
    Rr = buf.data(); pr = Rr + 9 * nb; v = pr + 3 * nb; a = v + 6 * nb; vp = a + 6 * nb; ap = vp + 6 * nb;
    fj = ap + 6 * nb;
  }
  void run(const FlatModel<T>& m, const T* q, const T* qd, const T* qdd, const T* ba) {
    forward_sample<T>(m, q, qd, qdd, ba, nullptr, nullptr, Rr, pr, v, a, vp, ap, nullptr, fj);
  }
};

template <typename T>
void rnea_kernel(const FlatModel<T>& m, int64_t N, const T* q, const T* qd, const T* qdd, const T* ba,
                 int64_t bas, T* tau) {
  const int64_t nb = m.nb, nv = m.nv;
  at::parallel_for(0, N, kGrain, [&](int64_t begin, int64_t end) {
    Scratch<T> s(nb);
    for (int64_t n = begin; n < end; ++n) {
      s.run(m, q + n * nv, qd + n * nv, qdd + n * nv, ba + n * bas);
      T* tn = tau + n * nv;
      for (int64_t b = 0; b < nb; ++b)
        if (m.nqj[b]) KT_times(m, b, s.fj + 6 * b, tn + m.q_start[b]);
    }
  });
}

template <typename T>
void wrench_kernel(const FlatModel<T>& m, int64_t N, const T* q, const T* qd, const T* qdd, const T* ba,
                   int64_t bas, T* out) {
  const int64_t nb = m.nb, nv = m.nv;
  at::parallel_for(0, N, kGrain, [&](int64_t begin, int64_t end) {
    Scratch<T> s(nb);
    for (int64_t n = begin; n < end; ++n) {
      s.run(m, q + n * nv, qd + n * nv, qdd + n * nv, ba + n * bas);
      T* o = out + 6 * n;
      sm::zero6(o);
      for (int64_t b = 0; b < nb; ++b)  // a root's world pose is its relative pose
        if (m.parent[b] < 0) sm::add_transform_force(s.Rr + 9 * b, s.pr + 3 * b, s.fj + 6 * b, o);
    }
  });
}

template <bool kWrench>
at::Tensor run(const char* fn, const at::Tensor& ints, const at::Tensor& reals, const at::Tensor& q_,
               const at::Tensor& qd_, const at::Tensor& qdd_, const at::Tensor& base_acc_) {
  const StateInputs in = check_state_inputs(fn, ints, reals, q_, qd_, qdd_, base_acc_);
  const int64_t N = in.N, nv = in.nv, bas = in.ba_stride;
  const at::Tensor &q = in.q, &qd = in.qd, &qdd = in.qdd, &ba = in.ba;
  at::Tensor out = at::empty({N, kWrench ? int64_t(6) : nv}, q.options());
  AT_DISPATCH_FLOATING_TYPES(q.scalar_type(), "torch_cmtm_rnea", [&] {
    const auto m = view_model<scalar_t>(ints, reals);
    auto k = kWrench ? wrench_kernel<scalar_t> : rnea_kernel<scalar_t>;
    k(m, N, q.data_ptr<scalar_t>(), qd.data_ptr<scalar_t>(), qdd.data_ptr<scalar_t>(), ba.data_ptr<scalar_t>(),
      bas, out.data_ptr<scalar_t>());
  });
  return out;
}

}  // namespace

at::Tensor rnea(const at::Tensor& ints, const at::Tensor& reals, const at::Tensor& q, const at::Tensor& qd,
                const at::Tensor& qdd, const at::Tensor& base_acc) {
  return run<false>("torch_cmtm._C.rnea", ints, reals, q, qd, qdd, base_acc);
}

at::Tensor external_wrench(const at::Tensor& ints, const at::Tensor& reals, const at::Tensor& q,
                           const at::Tensor& qd, const at::Tensor& qdd, const at::Tensor& base_acc) {
  return run<true>("torch_cmtm._C.external_wrench", ints, reals, q, qd, qdd, base_acc);
}

}  // namespace tcm
