// Forward pass with every per-body output materialised: the C++ twin of kinematics.body_states (the CMTM
// chain product, Eq. 10) and dynamics.body_forces (Eq. 18 and the force balance behind Eq. 31). W samples
// per step (lanes.h), outputs stored back to the row-major batch.
//
// Registered as torch.ops.torch_cmtm.forward (schema at the end): returns kinematics.BodyStates
// (R, p, Rr, pr, v, a, vp, ap) and Forces (f, fj); f and fj are empty unless with_forces.
#include <ATen/Dispatch.h>
#include <ATen/ops/empty.h>
#include <torch/library.h>

#include <tuple>

#include "lanes.h"
#include "recursion.h"

namespace tcm {

namespace {

template <typename T>
void forward_kernel(const FlatModel<T>& m, int64_t N, const T* q, const T* qd, const T* qdd, const T* ba,
                    int64_t bas, T* R, T* p, T* Rr, T* pr, T* v, T* a, T* vp, T* ap, T* f, T* fj, lanes::Flag& bad) {
  const int64_t nb = m.nb, nv = m.nv;
  lanes::batch_for<T>(N, [&](auto tag, int64_t n0) {
    using V = typename decltype(tag)::type;
    V* s = lanes::scratch<V>(nb * 66 + 3 * nv + 6);
    V *Rv = s, *pv = Rv + 9 * nb, *Rrv = pv + 3 * nb, *prv = Rrv + 9 * nb, *vv = prv + 3 * nb, *av = vv + 6 * nb,
      *vpv = av + 6 * nb, *apv = vpv + 6 * nb, *fv = apv + 6 * nb, *fjv = fv + 6 * nb, *qv = fjv + 6 * nb,
      *qdv = qv + nv, *qddv = qdv + nv, *bav = qddv + nv;
    bad |= lanes::load(q, nv, n0, nv, qv) | lanes::load(qd, nv, n0, nv, qdv) | lanes::load(qdd, nv, n0, nv, qddv);
    if (bas) lanes::load(ba, bas, n0, 6, bav); else sm::copy6(ba, bav);
    forward_sample(m, qv, qdv, qddv, bav, Rv, pv, Rrv, prv, vv, av, vpv, apv, f ? fv : nullptr, f ? fjv : nullptr);
    const int64_t n9 = 9 * nb, n3 = 3 * nb, n6 = 6 * nb;
    lanes::store(Rv, n9, R, n9, n0);
    lanes::store(pv, n3, p, n3, n0);
    lanes::store(Rrv, n9, Rr, n9, n0);
    lanes::store(prv, n3, pr, n3, n0);
    lanes::store(vv, n6, v, n6, n0);
    lanes::store(av, n6, a, n6, n0);
    lanes::store(vpv, n6, vp, n6, n0);
    lanes::store(apv, n6, ap, n6, n0);
    if (f) {
      lanes::store(fv, n6, f, n6, n0);
      lanes::store(fjv, n6, fj, n6, n0);
    }
  });
}

using Out10 = std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor,
                         at::Tensor, at::Tensor, at::Tensor>;

Out10 forward(const at::Tensor& ints, const at::Tensor& reals, const at::Tensor& q_, const at::Tensor& qd_,
              const at::Tensor& qdd_, const at::Tensor& base_acc_, bool with_forces, int64_t nb_) {
  const char* fn = "torch_cmtm.forward";
  const StateInputs in = check_state_inputs(fn, ints, reals, q_, qd_, qdd_, base_acc_);
  const int64_t N = in.N, bas = in.ba_stride, nb = ints.data_ptr<int64_t>()[0];
  TORCH_CHECK(nb_ == nb, fn, ": nb=", nb_, " but the model has ", nb, " bodies");
  const at::Tensor &q = in.q, &qd = in.qd, &qdd = in.qdd, &ba = in.ba;
  auto opt = q.options();
  at::Tensor R = at::empty({N, nb, 3, 3}, opt), p = at::empty({N, nb, 3}, opt);
  at::Tensor Rr = at::empty({N, nb, 3, 3}, opt), pr = at::empty({N, nb, 3}, opt);
  at::Tensor v = at::empty({N, nb, 6}, opt), a = at::empty({N, nb, 6}, opt);
  at::Tensor vp = at::empty({N, nb, 6}, opt), ap = at::empty({N, nb, 6}, opt);
  at::Tensor f = at::empty(with_forces ? at::IntArrayRef{N, nb, 6} : at::IntArrayRef{0}, opt);
  at::Tensor fj = at::empty(with_forces ? at::IntArrayRef{N, nb, 6} : at::IntArrayRef{0}, opt);
  lanes::Flag bad;
  AT_DISPATCH_FLOATING_TYPES(q.scalar_type(), "torch_cmtm_forward", [&] {
    const auto m = view_model<scalar_t>(ints, reals);
    auto P = [](const at::Tensor& t) { return t.data_ptr<scalar_t>(); };
    forward_kernel<scalar_t>(m, N, P(q), P(qd), P(qdd), P(ba), bas, P(R), P(p), P(Rr), P(pr), P(v), P(a), P(vp),
                             P(ap), with_forces ? P(f) : nullptr, with_forces ? P(fj) : nullptr, bad);
  });
  TORCH_CHECK_VALUE(!bad, fn, ": q, qd or qdd contains non-finite values (NaN or inf)");
  return {R, p, Rr, pr, v, a, vp, ap, f, fj};
}

}  // namespace
}  // namespace tcm

TORCH_LIBRARY_FRAGMENT(torch_cmtm, m) {
  m.def("forward(Tensor ints, Tensor reals, Tensor q, Tensor qd, Tensor qdd, Tensor base_acc, bool with_forces, "
        "int nb) -> (Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(torch_cmtm, CPU, m) { m.impl("forward", &tcm::forward); }
