// Full analytic Jacobians of the CMTM recursions: the C++ twins of derivatives.dynamics_jacobians
// (tau of Eq. 38 and F_ex of Eq. 41 w.r.t. (dq tangent, qd, qdd)) and derivatives.state_jacobians
// (J_(b,k) of Eq. 27 for every body). Structured 6-vector / 6x6 arithmetic only: the sparse X^ of Eq. (25)
// and J_(b,b) of Eq. (27) are applied in their written-out forms (derivatives.py docstring), never as
// dense 18x18 matrices.
//
// dynamics_jacobians, per sample, bodies from the leaves to the root:
//   Mh_b = M_b + sum_c B_c^T Mh_c B_c,  Dh_b = -D_b + sum_c B_c^T (Dh_c - Mh_c [vj_c .]) B_c   (Eq. 33)
//   rows:    row j of tau (j in the subtree of b) in b's coordinates, v and a blocks; b's own rows are
//            K_b^T Dh_b and K_b^T Mh_b; a child's rows are pushed up through X^_c:
//            r_v <- (r_v - r_a [vj_c .]) B_c,  r_a <- r_a B_c;
//            tau_j's column block of b is r_v J_v + r_a J_a with J_(b,b) of Eq. (27).
//   columns: Y_b = H^_b J_(b,b) - [f_b^{p(b)} ^.] K_b [E 0 0] (Eq. 32) for b's dofs, descendant columns
//            pushed up through B_c^T; tau of b from its descendants is K_b^T times them;
//   world:   F_ex = sum over roots B_b^T (columns of the root), Eq. (39, 41).
// Its world-frame form, one sample or one block of lanes, is der::dynamics_jacobians_sample (derivatives.h,
// shared with the forward-dynamics Jacobians of aba_derivatives.cpp); this file adds the batch loops.
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <torch/library.h>

#include <cstring>
#include <optional>
#include <tuple>
#include <vector>

#include "derivatives.h"
#include "lanes.h"
#include "recursion.h"

namespace tcm {
namespace {

template <typename T>
void dynamics_jacobians_kernel(const FlatModel<T>& m, int64_t N, const T* Rw, const T* pw, const T* v,
                               const T* vp, const T* ap, const T* fj, const T* qd, T* out, T* wr) {
  const int64_t nb = m.nb, nv = m.nv;
  std::vector<int64_t> end, vend;
  der::subtree_ends(m, end, vend);
  at::parallel_for(0, N, 1, [&](int64_t begin, int64_t stop) {
    std::vector<T> scratch(72 * nb + 36 * nv);
    T *Mg = scratch.data(), *Dg = Mg + 36 * nb, *Row = Dg + 36 * nb, *Sw = Row + 12 * nv, *Col = Sw + 6 * nv;
    for (int64_t n = begin; n < stop; ++n) {
      const int64_t o6 = 6 * nb * n;
      der::dynamics_jacobians_sample(m, vend.data(), Rw + 9 * nb * n, pw + 3 * nb * n, v + o6, vp + o6, ap + o6,
                                     fj + o6, qd + nv * n, Mg, Dg, Row, Sw, Col, out + 3 * nv * nv * n,
                                     wr + 18 * nv * n);
    }
  });
}

// rnea_jacobians: the same from the inputs (q, qd, qdd, base_acc, optional f_ext): each block's forward
// states (world poses, twists, parent motion, joint forces) are computed into a per-thread scratch first
// (der::rnea_jacobians_block), W samples per step (lanes.h), so no per-body state tensor is materialised.
template <typename T>
void rnea_jacobians_kernel(const FlatModel<T>& m, int64_t N, const T* q, const T* qd, const T* qdd, const T* ba,
                           int64_t ba_stride, const T* fext, T* out, T* wr, lanes::Flag& bad) {
  const int64_t nb = m.nb, nv = m.nv;
  std::vector<int64_t> end, vend;
  der::subtree_ends(m, end, vend);
  auto body = [&](auto tag, int64_t n0) {
    using V = typename decltype(tag)::type;
    const int64_t no = 3 * nv * nv, nw = 18 * nv;
    V* buf = lanes::scratch<V>(der::rnea_jacobians_scratch(nb, nv) + 3 * nv + 6 + no + nw + (fext ? 6 * nb : 0));
    V *qv = buf + der::rnea_jacobians_scratch(nb, nv), *qdv = qv + nv, *qddv = qdv + nv, *bav = qddv + nv,
      *o = bav + 6, *w = o + no, *fv = w + nw;
    if constexpr (!lanes::is_pack<V>()) {  // one sample: write straight into its output rows
      o = out + n0 * no;
      w = wr + n0 * nw;
    }
    bad |= lanes::load(q, nv, n0, nv, qv) | lanes::load(qd, nv, n0, nv, qdv) | lanes::load(qdd, nv, n0, nv, qddv);
    if (fext) bad |= lanes::load(fext, 6 * nb, n0, 6 * nb, fv);
    if (ba_stride) lanes::load(ba, ba_stride, n0, 6, bav); else sm::copy6(ba, bav);
    der::rnea_jacobians_block(m, vend.data(), qv, qdv, qddv, bav, fext ? static_cast<const V*>(fv) : nullptr, buf,
                              o, w);
    if constexpr (lanes::is_pack<V>()) {
      lanes::store_lines(o, no, out, no, n0);
      lanes::store(w, nw, wr, nw, n0);
    }
  };
  // A block's output (3 nv^2 values per lane) must stay in the core's L2 cache: for large trees (nv ~ 100)
  // the lanes would thrash it, and the scalar path is faster. The choice depends on the model only.
  if (der::lanes_fit_l2<T>(3 * nv * nv)) {
    lanes::batch_for<T>(N, body);
  } else {
    at::parallel_for(0, N, 1, [&](int64_t b, int64_t e) {
      for (int64_t n = b; n < e; ++n) body(lanes::Tag<T>{}, n);
    });
  }
}

// state_jacobians: J_(b,k) = X^_b J_(p,k) for ancestors' dofs k (Eq. 25), J_(b,b) for b's own (Eq. 27).
// out (nb, 3, 18, nv) per sample; rows (d alpha, d v, d dv), index 1 over (dq, dqd, dqdd).
template <typename T>
void state_jacobians_kernel(const FlatModel<T>& m, int64_t N, const T* Rr, const T* pr, const T* vp,
                            const T* ap, const T* qd, T* out) {
  const int64_t nb = m.nb, nv = m.nv, bstride = 3 * 18 * nv;
  std::vector<int64_t> end, vend;
  der::subtree_ends(m, end, vend);
  std::vector<int64_t> dof_body(nv);
  for (int64_t b = 0; b < nb; ++b)
    for (int64_t i = 0; i < m.nqj[b]; ++i) dof_body[m.q_start[b] + i] = b;
  at::parallel_for(0, N, 1, [&](int64_t begin, int64_t stop) {
    for (int64_t n = begin; n < stop; ++n) {
      const T *Rrn = Rr + 9 * nb * n, *prn = pr + 3 * nb * n, *vpn = vp + 6 * nb * n, *apn = ap + 6 * nb * n;
      const T* qdn = qd + nv * n;
      T* on = out + nb * bstride * n;
      std::memset(on, 0, sizeof(T) * nb * bstride);
      for (int64_t b = 0; b < nb; ++b) {
        T* ob = on + b * bstride;
        const int64_t par = m.parent[b];
        if (par >= 0) {
          const T *R = Rrn + 9 * b, *p = prn + 3 * b, *op = on + par * bstride;
          T vj[6];
          der::joint_twist(m, b, qdn, vj);
          for (int64_t k = 0; k < m.q_start[b]; ++k) {
            const int64_t a = dof_body[k];
            if (!(a <= par && par < end[a])) continue;  // dof k not on the path to the root
            for (int t = 0; t < 3; ++t) {
              const T* P = op + t * 18 * nv + k;
              T* O = ob + t * 18 * nv + k;
              T x[6], y[6], c[6];
              for (int blk = 0; blk < 3; ++blk) {
                for (int r = 0; r < 6; ++r) x[r] = P[(6 * blk + r) * nv];
                sm::inv_transform_motion(R, p, x, y);
                if (blk == 1) sm::copy6(y, c);
                if (blk == 2) {
                  T d[6];
                  sm::cross_motion(vj, c, d);
                  for (int r = 0; r < 6; ++r) y[r] -= d[r];
                }
                for (int r = 0; r < 6; ++r) O[(6 * blk + r) * nv] = y[r];
              }
            }
          }
        }
        const int64_t nq = m.nqj[b], s = m.q_start[b];
        if (nq) {
          T vj[6];
          der::joint_twist(m, b, qdn, vj);
          for (int i = 0; i < nq; ++i) {
            T k[6], vk[6], ak[6], t[6];
            der::K_col(m, b, i, k);
            sm::cross_motion(vpn + 6 * b, k, vk);
            sm::cross_motion(apn + 6 * b, k, ak);
            sm::cross_motion(vj, vk, t);
            T* O0 = ob + (s + i);
            T* O1 = ob + 18 * nv + (s + i);
            T* O2 = ob + 36 * nv + (s + i);
            for (int r = 0; r < 6; ++r) {
              O0[r * nv] = k[r];
              O0[(6 + r) * nv] = vk[r];
              O0[(12 + r) * nv] = ak[r] - t[r];
              O1[r * nv] = T(0);
              O1[(6 + r) * nv] = k[r];
              O1[(12 + r) * nv] = vk[r];
              O2[r * nv] = T(0);
              O2[(6 + r) * nv] = T(0);
              O2[(12 + r) * nv] = k[r];
            }
          }
        }
      }
    }
  });
}

struct Common {
  int64_t N, nb, nv;
  at::Tensor qd, Rr, pr, vp, ap;
};

// qd and the per-body (R, p, vp, ap); R, p are the relative pose (state_jacobians) or the world pose
// (dynamics_jacobians), named in errors as given.
Common check_common(const char* fn, const at::Tensor& ints, const at::Tensor& reals, const at::Tensor& Rr,
                    const at::Tensor& pr, const at::Tensor& vp, const at::Tensor& ap, const at::Tensor& qd,
                    const char* Rname = "Rr", const char* pname = "pr") {
  Common c;
  c.N = der::check_qd(ints, reals, qd, fn);
  c.nb = ints.data_ptr<int64_t>()[0];
  c.nv = ints.data_ptr<int64_t>()[1];
  c.qd = check_joint_input(qd, fn, "qd", c.N, c.nv, reals);
  c.Rr = der::check_state(Rr, fn, Rname, c.N, c.nb, {3, 3}, reals);
  c.pr = der::check_state(pr, fn, pname, c.N, c.nb, {3}, reals);
  c.vp = der::check_state(vp, fn, "vp", c.N, c.nb, {6}, reals);
  c.ap = der::check_state(ap, fn, "ap", c.N, c.nb, {6}, reals);
  return c;
}

std::tuple<at::Tensor, at::Tensor> dynamics_jacobians(const at::Tensor& ints, const at::Tensor& reals,
                                                      const at::Tensor& R, const at::Tensor& p,
                                                      const at::Tensor& v, const at::Tensor& vp,
                                                      const at::Tensor& ap, const at::Tensor& fj,
                                                      const at::Tensor& qd) {
  const char* fn = "torch_cmtm.dynamics_jacobians";
  // the world poses take the place of the relative ones (see the world-frame form above)
  Common c = check_common(fn, ints, reals, R, p, vp, ap, qd, "R", "p");
  at::Tensor v_ = der::check_state(v, fn, "v", c.N, c.nb, {6}, reals);
  at::Tensor fj_ = der::check_state(fj, fn, "fj", c.N, c.nb, {6}, reals);
  at::Tensor out = at::empty({c.N, 3, c.nv, c.nv}, c.qd.options());
  at::Tensor wr = at::empty({c.N, 3, 6, c.nv}, c.qd.options());
  AT_DISPATCH_FLOATING_TYPES(c.qd.scalar_type(), "torch_cmtm_dynamics_jacobians", [&] {
    const auto m = view_model<scalar_t>(ints, reals);
    auto P = [](const at::Tensor& t) { return t.data_ptr<scalar_t>(); };
    dynamics_jacobians_kernel<scalar_t>(m, c.N, P(c.Rr), P(c.pr), P(v_), P(c.vp), P(c.ap), P(fj_), P(c.qd),
                                        P(out), P(wr));
  });
  return {out, wr};
}

std::tuple<at::Tensor, at::Tensor> rnea_jacobians(const at::Tensor& ints, const at::Tensor& reals,
                                                  const at::Tensor& q_, const at::Tensor& qd_,
                                                  const at::Tensor& qdd_, const at::Tensor& base_acc_,
                                                  const std::optional<at::Tensor>& f_ext_) {
  const char* fn = "torch_cmtm.rnea_jacobians";
  const StateInputs in = check_state_inputs(fn, ints, reals, q_, qd_, qdd_, base_acc_);
  const at::Tensor fext = check_f_ext(f_ext_, fn, in.N, ints, reals);
  const int64_t N = in.N, nv = in.nv, bas = in.ba_stride;
  const at::Tensor &q = in.q, &qd = in.qd, &qdd = in.qdd, &ba = in.ba;
  at::Tensor out = at::empty({N, 3, nv, nv}, qd.options());
  at::Tensor wr = at::empty({N, 3, 6, nv}, qd.options());
  lanes::Flag bad;
  AT_DISPATCH_FLOATING_TYPES(qd.scalar_type(), "torch_cmtm_rnea_jacobians", [&] {
    const auto m = view_model<scalar_t>(ints, reals);
    auto P = [](const at::Tensor& t) { return t.data_ptr<scalar_t>(); };
    rnea_jacobians_kernel<scalar_t>(m, N, P(q), P(qd), P(qdd), P(ba), bas, fext.defined() ? P(fext) : nullptr,
                                    P(out), P(wr), bad);
  });
  TORCH_CHECK_VALUE(!bad, fn, ": q, qd, qdd or f_ext contains non-finite values (NaN or inf)");
  return {out, wr};
}

at::Tensor state_jacobians(const at::Tensor& ints, const at::Tensor& reals, const at::Tensor& Rr,
                           const at::Tensor& pr, const at::Tensor& vp, const at::Tensor& ap, const at::Tensor& qd) {
  const char* fn = "torch_cmtm.state_jacobians";
  Common c = check_common(fn, ints, reals, Rr, pr, vp, ap, qd);
  at::Tensor out = at::empty({c.N, c.nb, 3, 18, c.nv}, c.qd.options());
  AT_DISPATCH_FLOATING_TYPES(c.qd.scalar_type(), "torch_cmtm_state_jacobians", [&] {
    const auto m = view_model<scalar_t>(ints, reals);
    auto P = [](const at::Tensor& t) { return t.data_ptr<scalar_t>(); };
    state_jacobians_kernel<scalar_t>(m, c.N, P(c.Rr), P(c.pr), P(c.vp), P(c.ap), P(c.qd), P(out));
  });
  return out;
}

}  // namespace
}  // namespace tcm

TORCH_LIBRARY_FRAGMENT(torch_cmtm, m) {
  m.def("dynamics_jacobians(Tensor ints, Tensor reals, Tensor R, Tensor p, Tensor v, Tensor vp, Tensor ap, "
        "Tensor fj, Tensor qd) -> (Tensor, Tensor)");
  m.def("rnea_jacobians(Tensor ints, Tensor reals, Tensor q, Tensor qd, Tensor qdd, Tensor base_acc, "
        "Tensor? f_ext=None) -> (Tensor, Tensor)");
  m.def("state_jacobians(Tensor ints, Tensor reals, Tensor Rr, Tensor pr, Tensor vp, Tensor ap, Tensor qd) "
        "-> Tensor");
}

TORCH_LIBRARY_IMPL(torch_cmtm, CPU, m) {
  m.impl("dynamics_jacobians", &tcm::dynamics_jacobians);
  m.impl("rnea_jacobians", &tcm::rnea_jacobians);
  m.impl("state_jacobians", &tcm::state_jacobians);
}
