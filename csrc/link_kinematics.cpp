// Link poses, body-frame twists and accelerations without gravity: the C++ twin of
// backend.link_kinematics = kinematics.link_states(body_states(..., base_acc = 0)). Each link is a fixed
// frame (link_R, link_p) of its body, so its twist is A(link_p, link_R)^-1 v_body (Eq. 10 with a constant A).
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>

#include <vector>

#include "ops.h"
#include "recursion.h"

namespace tcm {

namespace {

constexpr int kScratch = 24;  // per body: R 9, p 3, v 6, a 6 (world pose, body-frame motion)

template <typename T>
void link_kernel(const FlatModel<T>& m, int64_t N, const T* q, const T* qd, const T* qdd, T* R, T* p, T* v,
                 T* a) {
  const int64_t nb = m.nb, nv = m.nv, nl = m.nl;
  at::parallel_for(0, N, kGrain, [&](int64_t begin, int64_t end) {
    std::vector<T> scratch(kScratch * nb);
    T* s = scratch.data();
    const T zero[6] = {0, 0, 0, 0, 0, 0};
    for (int64_t n = begin; n < end; ++n) {
      const T *qn = q + n * nv, *qdn = qd + n * nv, *qddn = qdd + n * nv;
      for (int64_t b = 0; b < nb; ++b) {
        T* sb = s + kScratch * b;
        T Rr[9], pr[3], vp[6], ap[6];
        const int64_t st = m.q_start[b], par = m.parent[b];
        joint_transform(m, b, qn + st, Rr, pr);
        if (par < 0) {
          sm::copy9(Rr, sb);
          sm::copy3(pr, sb + 9);
          body_motion(m, b, Rr, pr, static_cast<const T*>(nullptr), zero, qdn + st, qddn + st, vp, ap, sb + 12,
                      sb + 18);
        } else {
          const T* sp = s + kScratch * par;
          T t[3];
          sm::mm3(sp, Rr, sb);
          sm::mv3(sp, pr, t);
          for (int i = 0; i < 3; ++i) sb[9 + i] = sp[9 + i] + t[i];
          body_motion(m, b, Rr, pr, sp + 12, sp + 18, qdn + st, qddn + st, vp, ap, sb + 12, sb + 18);
        }
      }
      for (int64_t l = 0; l < nl; ++l) {
        const T* sb = s + kScratch * m.link_body[l];
        const T *Rl = m.link_R(l), *pl = m.link_p(l);
        T *Ro = R + (n * nl + l) * 9, *po = p + (n * nl + l) * 3, *vo = v + (n * nl + l) * 6,
          *ao = a + (n * nl + l) * 6;
        T t[3];
        sm::mm3(sb, Rl, Ro);
        sm::mv3(sb, pl, t);
        for (int i = 0; i < 3; ++i) po[i] = sb[9 + i] + t[i];
        sm::inv_transform_motion(Rl, pl, sb + 12, vo);
        sm::inv_transform_motion(Rl, pl, sb + 18, ao);
      }
    }
  });
}

}  // namespace

std::vector<at::Tensor> link_kinematics(const at::Tensor& ints, const at::Tensor& reals, const at::Tensor& q_,
                                        const at::Tensor& qd_, const at::Tensor& qdd_) {
  const char* fn = "torch_cmtm._C.link_kinematics";
  const int64_t N = check_q(ints, reals, q_, fn);
  const int64_t nv = q_.size(1), nl = ints.data_ptr<int64_t>()[2];
  at::Tensor q = q_.contiguous();
  at::Tensor qd = check_joint_input(qd_, fn, "qd", N, nv, reals);
  at::Tensor qdd = check_joint_input(qdd_, fn, "qdd", N, nv, reals);
  auto opt = q.options();
  at::Tensor R = at::empty({N, nl, 3, 3}, opt), p = at::empty({N, nl, 3}, opt);
  at::Tensor v = at::empty({N, nl, 6}, opt), a = at::empty({N, nl, 6}, opt);
  AT_DISPATCH_FLOATING_TYPES(q.scalar_type(), "torch_cmtm_link_kinematics", [&] {
    const auto m = view_model<scalar_t>(ints, reals);
    link_kernel<scalar_t>(m, N, q.data_ptr<scalar_t>(), qd.data_ptr<scalar_t>(), qdd.data_ptr<scalar_t>(),
                          R.data_ptr<scalar_t>(), p.data_ptr<scalar_t>(), v.data_ptr<scalar_t>(),
                          a.data_ptr<scalar_t>());
  });
  return {R, p, v, a};
}

}  // namespace tcm
