// Fused recursive Newton-Euler inverse dynamics (the hot path): the forward CMTM recursion (Eq. 10),
// inertial forces (Eq. 18), the backward force balance f_b^{p(b)} = f_b + sum_c A_c^{-T} f_c^{b} (Eq. 31)
// and tau_b = K_b^T f_b^{p(b)} (Eq. 36), or the external wrench F_ex (Eq. 39). Nothing per body is
// written to memory outside a per-task scratch buffer allocated once per parallel chunk. An optional
// external wrench per body (N, nb, 6), body frame, [force; moment] about the body origin, is subtracted
// from each body's inertial force: f_b = M dv - [v .]^T M v - fext_b.
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>

#include <vector>

#include "ops.h"
#include "recursion.h"

namespace tcm {

namespace {

constexpr int kScratch = 30;  // per body: Rr 9, pr 3, v 6, a 6, fj 6

// One sample: fills the scratch with Rr, pr, v, a and the joint forces fj of every body. The same
// recursion as recursion.h's forward_sample, kept in this interleaved one-record-per-body layout for the
// hot path: measured 2.49 vs 2.90 us/state (Talos, batch 512) against forward_sample's separate arrays.
template <typename T>
inline void rnea_sample(const FlatModel<T>& m, const T* q, const T* qd, const T* qdd, const T* ba, const T* fext,
                        T* s) {
  const int64_t nb = m.nb;
  for (int64_t b = 0; b < nb; ++b) {
    T* sb = s + kScratch * b;
    T *Rr = sb, *pr = sb + 9, *v = sb + 12, *a = sb + 18, *fj = sb + 24;
    const int64_t st = m.q_start[b], par = m.parent[b];
    T vp[6], ap[6];
    joint_transform(m, b, q + st, Rr, pr);
    if (par < 0)
      body_motion(m, b, Rr, pr, static_cast<const T*>(nullptr), ba, qd + st, qdd + st, vp, ap, v, a);
    else
      body_motion(m, b, Rr, pr, s + kScratch * par + 12, s + kScratch * par + 18, qd + st, qdd + st, vp, ap, v, a);
    body_force(m, b, v, a, fj);
    if (fext != nullptr)
      for (int i = 0; i < 6; ++i) fj[i] -= fext[6 * b + i];
  }
  for (int64_t b = nb - 1; b > 0; --b) {
    const int64_t par = m.parent[b];
    if (par >= 0) {
      const T* sb = s + kScratch * b;
      sm::add_transform_force(sb, sb + 9, sb + 24, s + kScratch * par + 24);
    }
  }
}

// tau (Eq. 36) or, with kWrench, F_ex (Eq. 39) of every sample; out is (N, nv) or (N, 6).
template <typename T, bool kWrench>
void rnea_kernel(const FlatModel<T>& m, int64_t N, const T* q, const T* qd, const T* qdd, const T* ba,
                 int64_t bas, const T* fext, T* out) {
  const int64_t nb = m.nb, nv = m.nv;
  at::parallel_for(0, N, kGrain, [&](int64_t begin, int64_t end) {
    std::vector<T> scratch(kScratch * nb);
    T* s = scratch.data();
    for (int64_t n = begin; n < end; ++n) {
      rnea_sample(m, q + n * nv, qd + n * nv, qdd + n * nv, ba + n * bas, fext ? fext + 6 * nb * n : nullptr, s);
      if (kWrench) {
        T* o = out + 6 * n;
        sm::zero6(o);
        for (int64_t b = 0; b < nb; ++b)  // a root's world pose is its relative pose
          if (m.parent[b] < 0) sm::add_transform_force(s + kScratch * b, s + kScratch * b + 9, s + kScratch * b + 24, o);
      } else {
        T* tn = out + n * nv;
        for (int64_t b = 0; b < nb; ++b)
          if (m.nqj[b]) KT_times(m, b, s + kScratch * b + 24, tn + m.q_start[b]);
      }
    }
  });
}

template <bool kWrench>
at::Tensor run(const char* fn, const at::Tensor& ints, const at::Tensor& reals, const at::Tensor& q_,
               const at::Tensor& qd_, const at::Tensor& qdd_, const at::Tensor& base_acc_,
               const std::optional<at::Tensor>& f_ext_) {
  const StateInputs in = check_state_inputs(fn, ints, reals, q_, qd_, qdd_, base_acc_);
  const int64_t N = in.N, nv = in.nv, bas = in.ba_stride;
  const at::Tensor &q = in.q, &qd = in.qd, &qdd = in.qdd, &ba = in.ba;
  const at::Tensor fext = check_f_ext(f_ext_, fn, N, ints, reals);
  at::Tensor out = at::empty({N, kWrench ? int64_t(6) : nv}, q.options());
  AT_DISPATCH_FLOATING_TYPES(q.scalar_type(), "torch_cmtm_rnea", [&] {
    const auto m = view_model<scalar_t>(ints, reals);
    rnea_kernel<scalar_t, kWrench>(m, N, q.data_ptr<scalar_t>(), qd.data_ptr<scalar_t>(), qdd.data_ptr<scalar_t>(), ba.data_ptr<scalar_t>(),
      bas, fext.defined() ? fext.data_ptr<scalar_t>() : nullptr, out.data_ptr<scalar_t>());
  });
  return out;
}

}  // namespace

at::Tensor rnea(const at::Tensor& ints, const at::Tensor& reals, const at::Tensor& q, const at::Tensor& qd,
                const at::Tensor& qdd, const at::Tensor& base_acc, const std::optional<at::Tensor>& f_ext) {
  return run<false>("torch_cmtm._C.rnea", ints, reals, q, qd, qdd, base_acc, f_ext);
}

at::Tensor external_wrench(const at::Tensor& ints, const at::Tensor& reals, const at::Tensor& q,
                           const at::Tensor& qd, const at::Tensor& qdd, const at::Tensor& base_acc,
                           const std::optional<at::Tensor>& f_ext) {
  return run<true>("torch_cmtm._C.external_wrench", ints, reals, q, qd, qdd, base_acc, f_ext);
}

}  // namespace tcm
