// Fused recursive Newton-Euler inverse dynamics (the hot path): the forward CMTM recursion (Eq. 10),
// inertial forces (Eq. 18), the backward force balance f_b^{p(b)} = f_b + sum_c A_c^{-T} f_c^{b} (Eq. 31)
// and tau_b = K_b^T f_b^{p(b)} (Eq. 36), or the external wrench F_ex (Eq. 39). W samples per step
// (lanes.h); nothing per body is written to memory outside a per-thread scratch buffer. Optional external
// wrenches f_ext (N, nb, 6), body frame, [force; moment] about the body origin, are subtracted from each
// body's inertial force: f_b = M dv - [v .]^T M v - fext_b (dynamics.inertial_forces).
//
// Registered as torch.ops.torch_cmtm.rnea / external_wrench (schemas at the end): q, qd, qdd (N, nv), or
// one state (nv,) (then tau is (nv,), F_ex (6,), f_ext (nb, 6): no reshapes in Python for single-state
// calls).
#include <ATen/Dispatch.h>
#include <ATen/ops/empty.h>
#include <torch/library.h>

#include <optional>

#include "lanes.h"
#include "recursion.h"

namespace tcm {

namespace {

constexpr int kScratch = 30;  // per body: Rr 9, pr 3, v 6, a 6, fj 6

// One sample (or block of lanes): fills the scratch with Rr, pr, v, a and the joint forces fj of every
// body (fext: nb x 6 or null). The same recursion as recursion.h's forward_sample, kept in this interleaved one-record-per-body
// layout for the hot path: measured 2.49 vs 2.90 us/state (Talos, batch 512, scalar) against
// forward_sample's separate arrays (the records of a body and of its parent stay close in cache).
template <typename S, typename V>
inline void rnea_sample(const FlatModel<S>& m, const V* q, const V* qd, const V* qdd, const V* ba, const V* fext,
                        V* s) {
  const int64_t nb = m.nb;
  for (int64_t b = 0; b < nb; ++b) {
    V* sb = s + kScratch * b;
    V *Rr = sb, *pr = sb + 9, *v = sb + 12, *a = sb + 18, *fj = sb + 24;
    const int64_t st = m.q_start[b], par = m.parent[b];
    V vp[6], ap[6];
    joint_transform(m, b, q + st, Rr, pr);
    if (par < 0)
      body_motion(m, b, Rr, pr, static_cast<const V*>(nullptr), ba, qd + st, qdd + st, vp, ap, v, a);
    else
      body_motion(m, b, Rr, pr, s + kScratch * par + 12, s + kScratch * par + 18, qd + st, qdd + st, vp, ap, v, a);
    body_force(m, b, v, a, fj);
    if (fext != nullptr)
      for (int i = 0; i < 6; ++i) fj[i] -= fext[6 * b + i];
  }
  for (int64_t b = nb - 1; b > 0; --b) {
    const int64_t par = m.parent[b];
    if (par >= 0) {
      const V* sb = s + kScratch * b;
      sm::add_transform_force(sb, sb + 9, sb + 24, s + kScratch * par + 24);
    }
  }
}

// tau (Eq. 36) or, with kWrench, F_ex (Eq. 39) of every sample; out is (N, nv) or (N, 6).
template <typename T, bool kWrench>
void rnea_kernel(const FlatModel<T>& m, int64_t N, const T* q, const T* qd, const T* qdd, const T* ba,
                 int64_t bas, const T* fext, T* out, lanes::Flag& bad) {
  const int64_t nb = m.nb, nv = m.nv, no = kWrench ? 6 : nv;
  lanes::batch_for<T>(N, [&](auto tag, int64_t n0) {
    using V = typename decltype(tag)::type;
    V* s = lanes::scratch<V>(kScratch * nb + 3 * nv + 6 + no + (fext ? 6 * nb : 0));
    V *qv = s + kScratch * nb, *qdv = qv + nv, *qddv = qdv + nv, *bav = qddv + nv, *o = bav + 6, *fv = o + no;
    bad |= lanes::load(q, nv, n0, nv, qv) | lanes::load(qd, nv, n0, nv, qdv) | lanes::load(qdd, nv, n0, nv, qddv);
    if (fext) bad |= lanes::load(fext, 6 * nb, n0, 6 * nb, fv);
    if (bas) lanes::load(ba, bas, n0, 6, bav); else sm::copy6(ba, bav);
    rnea_sample(m, qv, qdv, qddv, bav, fext ? static_cast<const V*>(fv) : nullptr, s);
    if (kWrench) {
      sm::zero6(o);
      for (int64_t b = 0; b < nb; ++b)  // a root's world pose is its relative pose
        if (m.parent[b] < 0) sm::add_transform_force(s + kScratch * b, s + kScratch * b + 9, s + kScratch * b + 24, o);
    } else {
      for (int64_t b = 0; b < nb; ++b)
        if (m.nqj[b]) KT_times(m, b, s + kScratch * b + 24, o + m.q_start[b]);
    }
    lanes::store(o, no, out, no, n0);
  });
}

template <bool kWrench>
at::Tensor run(const char* fn, const at::Tensor& ints, const at::Tensor& reals, const at::Tensor& q_,
               const at::Tensor& qd_, const at::Tensor& qdd_, const at::Tensor& base_acc_,
               const std::optional<at::Tensor>& f_ext_) {
  const StateInputs in = check_state_inputs(fn, ints, reals, q_, qd_, qdd_, base_acc_, /*one_state=*/true);
  const at::Tensor fext = check_f_ext(f_ext_, fn, in.N, ints, reals, in.single);
  const int64_t N = in.N, nv = in.nv, bas = in.ba_stride;
  const at::Tensor &q = in.q, &qd = in.qd, &qdd = in.qdd, &ba = in.ba;
  const int64_t no = kWrench ? int64_t(6) : nv;
  at::Tensor out = in.single ? at::empty({no}, q.options()) : at::empty({N, no}, q.options());
  lanes::Flag bad;
  AT_DISPATCH_FLOATING_TYPES(q.scalar_type(), "torch_cmtm_rnea", [&] {
    const auto m = view_model<scalar_t>(ints, reals);
    rnea_kernel<scalar_t, kWrench>(m, N, q.data_ptr<scalar_t>(), qd.data_ptr<scalar_t>(), qdd.data_ptr<scalar_t>(),
                                   ba.data_ptr<scalar_t>(), bas, fext.defined() ? fext.data_ptr<scalar_t>() : nullptr,
                                   out.data_ptr<scalar_t>(), bad);
  });
  TORCH_CHECK_VALUE(!bad, fn, ": q, qd, qdd or f_ext contains non-finite values (NaN or inf)");
  return out;
}

at::Tensor rnea(const at::Tensor& ints, const at::Tensor& reals, const at::Tensor& q, const at::Tensor& qd,
                const at::Tensor& qdd, const at::Tensor& base_acc, const std::optional<at::Tensor>& f_ext) {
  return run<false>("torch_cmtm.rnea", ints, reals, q, qd, qdd, base_acc, f_ext);
}

at::Tensor external_wrench(const at::Tensor& ints, const at::Tensor& reals, const at::Tensor& q,
                           const at::Tensor& qd, const at::Tensor& qdd, const at::Tensor& base_acc,
                           const std::optional<at::Tensor>& f_ext) {
  return run<true>("torch_cmtm.external_wrench", ints, reals, q, qd, qdd, base_acc, f_ext);
}

}  // namespace
}  // namespace tcm

TORCH_LIBRARY_FRAGMENT(torch_cmtm, m) {
  m.def("rnea(Tensor ints, Tensor reals, Tensor q, Tensor qd, Tensor qdd, Tensor base_acc, Tensor? f_ext=None) "
        "-> Tensor");
  m.def("external_wrench(Tensor ints, Tensor reals, Tensor q, Tensor qd, Tensor qdd, Tensor base_acc, "
        "Tensor? f_ext=None) -> Tensor");
}

TORCH_LIBRARY_IMPL(torch_cmtm, CPU, m) {
  m.impl("rnea", &tcm::rnea);
  m.impl("external_wrench", &tcm::external_wrench);
}
