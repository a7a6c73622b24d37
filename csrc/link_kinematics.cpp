// Link poses, body-frame twists and accelerations without gravity: the C++ twin of
// backend.link_kinematics = kinematics.link_states(body_states(..., base_acc = 0)). Each link is a fixed
// frame (link_R, link_p) of its body, so its twist is A(link_p, link_R)^-1 v_body (Eq. 10 with a constant A).
// W samples per step (lanes.h).
//
// Registered as torch.ops.torch_cmtm.link_kinematics (schema at the end).
#include <ATen/Dispatch.h>
#include <ATen/ops/empty.h>
#include <torch/library.h>

#include <tuple>

#include "lanes.h"
#include "recursion.h"

namespace tcm {

namespace {

constexpr int kScratch = 24;  // per body: R 9, p 3, v 6, a 6 (world pose, body-frame motion)

template <typename T>
void link_kernel(const FlatModel<T>& m, int64_t N, const T* q, const T* qd, const T* qdd, T* R, T* p, T* v,
                 T* a, lanes::Flag& bad) {
  const int64_t nb = m.nb, nv = m.nv, nl = m.nl;
  lanes::batch_for<T>(N, [&](auto tag, int64_t n0) {
    using V = typename decltype(tag)::type;
    V* s = lanes::scratch<V>(kScratch * nb + 3 * nv + 24 * nl);
    V *qv = s + kScratch * nb, *qdv = qv + nv, *qddv = qdv + nv, *Ro = qddv + nv, *po = Ro + 9 * nl,
      *vo = po + 3 * nl, *ao = vo + 6 * nl;
    bad |= lanes::load(q, nv, n0, nv, qv) | lanes::load(qd, nv, n0, nv, qdv) | lanes::load(qdd, nv, n0, nv, qddv);
    const V zero[6] = {V{}, V{}, V{}, V{}, V{}, V{}};
    for (int64_t b = 0; b < nb; ++b) {
      V* sb = s + kScratch * b;
      V Rr[9], pr[3], vp[6], ap[6];
      const int64_t st = m.q_start[b], par = m.parent[b];
      joint_transform(m, b, qv + st, Rr, pr);
      if (par < 0) {
        sm::copy9(Rr, sb);
        sm::copy3(pr, sb + 9);
        body_motion(m, b, Rr, pr, static_cast<const V*>(nullptr), zero, qdv + st, qddv + st, vp, ap, sb + 12,
                    sb + 18);
      } else {
        const V* sp = s + kScratch * par;
        V t[3];
        sm::mm3(sp, Rr, sb);
        sm::mv3(sp, pr, t);
        for (int i = 0; i < 3; ++i) sb[9 + i] = sp[9 + i] + t[i];
        body_motion(m, b, Rr, pr, sp + 12, sp + 18, qdv + st, qddv + st, vp, ap, sb + 12, sb + 18);
      }
    }
    for (int64_t l = 0; l < nl; ++l) {
      const V* sb = s + kScratch * m.link_body[l];
      const T *Rl = m.link_R(l), *pl = m.link_p(l);
      V t[3];
      sm::mm3(sb, Rl, Ro + 9 * l);
      sm::mv3(sb, pl, t);
      for (int i = 0; i < 3; ++i) po[3 * l + i] = sb[9 + i] + t[i];
      sm::inv_transform_motion(Rl, pl, sb + 12, vo + 6 * l);
      sm::inv_transform_motion(Rl, pl, sb + 18, ao + 6 * l);
    }
    lanes::store(Ro, 9 * nl, R, 9 * nl, n0);
    lanes::store(po, 3 * nl, p, 3 * nl, n0);
    lanes::store(vo, 6 * nl, v, 6 * nl, n0);
    lanes::store(ao, 6 * nl, a, 6 * nl, n0);
  });
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> link_kinematics(
    const at::Tensor& ints, const at::Tensor& reals, const at::Tensor& q_, const at::Tensor& qd_,
    const at::Tensor& qdd_, int64_t nl_) {
  const char* fn = "torch_cmtm.link_kinematics";
  const int64_t N = check_q(ints, reals, q_, fn);
  const int64_t nv = q_.size(1), nl = ints.data_ptr<int64_t>()[2];
  TORCH_CHECK(nl_ == nl, fn, ": nl=", nl_, " but the model has ", nl, " links");
  at::Tensor q = q_.contiguous();
  at::Tensor qd = check_joint_input(qd_, fn, "qd", N, nv, reals);
  at::Tensor qdd = check_joint_input(qdd_, fn, "qdd", N, nv, reals);
  auto opt = q.options();
  at::Tensor R = at::empty({N, nl, 3, 3}, opt), p = at::empty({N, nl, 3}, opt);
  at::Tensor v = at::empty({N, nl, 6}, opt), a = at::empty({N, nl, 6}, opt);
  lanes::Flag bad;
  AT_DISPATCH_FLOATING_TYPES(q.scalar_type(), "torch_cmtm_link_kinematics", [&] {
    const auto m = view_model<scalar_t>(ints, reals);
    link_kernel<scalar_t>(m, N, q.data_ptr<scalar_t>(), qd.data_ptr<scalar_t>(), qdd.data_ptr<scalar_t>(),
                          R.data_ptr<scalar_t>(), p.data_ptr<scalar_t>(), v.data_ptr<scalar_t>(),
                          a.data_ptr<scalar_t>(), bad);
  });
  TORCH_CHECK_VALUE(!bad, fn, ": q, qd or qdd contains non-finite values (NaN or inf)");
  return {R, p, v, a};
}

}  // namespace
}  // namespace tcm

TORCH_LIBRARY_FRAGMENT(torch_cmtm, m) {
  m.def("link_kinematics(Tensor ints, Tensor reals, Tensor q, Tensor qd, Tensor qdd, int nl) "
        "-> (Tensor, Tensor, Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(torch_cmtm, CPU, m) { m.impl("link_kinematics", &tcm::link_kinematics); }
