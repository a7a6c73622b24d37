// Forward pass with every per-body output materialised: the C++ twin of
// kinematics.body_states (the CMTM chain product, Eq. 10) and dynamics.body_forces (Eq. 18 and the
// force balance behind Eq. 31). Outputs are written in place, one sample per task of the batch loop.
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>

#include "ops.h"
#include "recursion.h"

namespace tcm {

namespace {

template <typename T>
void forward_kernel(const FlatModel<T>& m, int64_t N, const T* q, const T* qd, const T* qdd, const T* ba,
                    int64_t ba_stride, T* R, T* p, T* Rr, T* pr, T* v, T* a, T* vp, T* ap, T* f, T* fj) {
  const int64_t nb = m.nb, nv = m.nv;
  at::parallel_for(0, N, kGrain, [&](int64_t begin, int64_t end) {
    for (int64_t n = begin; n < end; ++n) {
      const int64_t o9 = n * nb * 9, o3 = n * nb * 3, o6 = n * nb * 6;
      forward_sample(m, q + n * nv, qd + n * nv, qdd + n * nv, ba + n * ba_stride, R + o9, p + o3, Rr + o9, pr + o3,
                     v + o6, a + o6, vp + o6, ap + o6, f ? f + o6 : nullptr, f ? fj + o6 : nullptr);
    }
  });
}

}  // namespace

std::vector<at::Tensor> forward(const at::Tensor& ints, const at::Tensor& reals, const at::Tensor& q_,
                                const at::Tensor& qd_, const at::Tensor& qdd_, const at::Tensor& base_acc_,
                                bool with_forces) {
  const char* fn = "torch_cmtm._C.forward";
  const StateInputs in = check_state_inputs(fn, ints, reals, q_, qd_, qdd_, base_acc_);
  const int64_t N = in.N, nv = in.nv, bas = in.ba_stride, nb = ints.data_ptr<int64_t>()[0];
  const at::Tensor &q = in.q, &qd = in.qd, &qdd = in.qdd, &ba = in.ba;
  auto opt = q.options();
  at::Tensor R = at::empty({N, nb, 3, 3}, opt), p = at::empty({N, nb, 3}, opt);
  at::Tensor Rr = at::empty({N, nb, 3, 3}, opt), pr = at::empty({N, nb, 3}, opt);
  at::Tensor v = at::empty({N, nb, 6}, opt), a = at::empty({N, nb, 6}, opt);
  at::Tensor vp = at::empty({N, nb, 6}, opt), ap = at::empty({N, nb, 6}, opt);
  at::Tensor f, fj;
  if (with_forces) {
    f = at::empty({N, nb, 6}, opt);
    fj = at::empty({N, nb, 6}, opt);
  }
  AT_DISPATCH_FLOATING_TYPES(q.scalar_type(), "torch_cmtm_forward", [&] {
    const auto m = view_model<scalar_t>(ints, reals);
    forward_kernel<scalar_t>(m, N, q.data_ptr<scalar_t>(), qd.data_ptr<scalar_t>(), qdd.data_ptr<scalar_t>(),
                             ba.data_ptr<scalar_t>(), bas, R.data_ptr<scalar_t>(), p.data_ptr<scalar_t>(),
                             Rr.data_ptr<scalar_t>(), pr.data_ptr<scalar_t>(), v.data_ptr<scalar_t>(),
                             a.data_ptr<scalar_t>(), vp.data_ptr<scalar_t>(), ap.data_ptr<scalar_t>(),
                             with_forces ? f.data_ptr<scalar_t>() : nullptr,
                             with_forces ? fj.data_ptr<scalar_t>() : nullptr);
  });
  std::vector<at::Tensor> out{R, p, Rr, pr, v, a, vp, ap};
  if (with_forces) {
    out.push_back(f);
    out.push_back(fj);
  }
  return out;
}

}  // namespace tcm
