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
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <cstring>
#include <tuple>
#include <vector>

#include "derivatives.h"
#include "recursion.h"

namespace tcm {
namespace {

// World-frame form of the same recursion. With the world poses A_b = A(p_b, R_b) and
// W_b = [[A_b^-1, 0], [-[v_b .] A_b^-1, A_b^-1]] (the (v, dv) part of X_b^-1 of Eq. 10), the sparse X^ of
// Eq. (25) factors as X^_{j<-k} = W_j W_k^-1 (since B [v_p .] = [vp .] B), and Eq. (33)'s
// H^_j X^_{j<-k} = A_j^T G_j W_k^-1 with G_j = sum over the subtree of j of A_c^-T H_c W_c = [Dg_j, Mg_j]:
//   Mg_j = sum_c M_c^W,   Dg_j = sum_c -( [h_c^W ^.] + [v_c^W .]^T M_c^W + M_c^W [v_c^W .] )
// (world inertia M^W = A^-T M A^-1, twist v^W = A v, momentum h^W = M^W v^W; cross products are
// equivariant). So the rows pushed up through X^ are the world rows S_j^T G_j (S_j = A_j K_j), the
// columns X^_{W<-k} J_(k,k) = (A_k J_v, A_k (J_a + [v_k .] J_v)), the descendant columns pushed up
// through B^T are A_k^-T Y_k = G_k cW - [S_k .]^T f_k^W, and the world's row of F_ex is the sum of
// those: every push of the level-by-level recursion collapses into one transform per dof.

// World inertia A^-T M A^-1 for A = A(p, R) from the structured M = [[m E, -[mc x]], [[mc x], I_O]].
template <typename T>
inline void world_inertia(const T* M, const T* R, const T* p, T* O) {
  const T mass = M[0];
  const T mc[3] = {-M[6 * 4 + 2], M[6 * 3 + 2], -M[6 * 3 + 1]};  // M21 = [mc x]
  T I[9], RI[9], Iw[9], y[3];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) I[3 * i + j] = M[6 * (3 + i) + 3 + j];
  sm::mm3(R, I, RI);
  for (int i = 0; i < 3; ++i)  // R I R^T
    for (int j = 0; j < 3; ++j) Iw[3 * i + j] = RI[3 * i] * R[3 * j] + RI[3 * i + 1] * R[3 * j + 1] + RI[3 * i + 2] * R[3 * j + 2];
  sm::mv3(R, mc, y);  // R mc
  // I_W = R I R^T - m [p x]^2 - [p x][y x] - [y x][p x];  [a x][b x] = b a^T - (a.b) E
  const T pp = sm::dot3(p, p), py = sm::dot3(p, y);
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      Iw[3 * i + j] += -mass * (p[j] * p[i] - (i == j ? pp : T(0))) - (y[i] * p[j] - (i == j ? py : T(0))) -
                       (p[i] * y[j] - (i == j ? py : T(0)));
  T c[3] = {y[0] + mass * p[0], y[1] + mass * p[1], y[2] + mass * p[2]};  // m c^W
  const T C[9] = {T(0), -c[2], c[1], c[2], T(0), -c[0], -c[1], c[0], T(0)};
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) {
      O[6 * i + j] = i == j ? mass : T(0);
      O[6 * i + 3 + j] = -C[3 * i + j];
      O[6 * (3 + i) + j] = C[3 * i + j];
      O[6 * (3 + i) + 3 + j] = Iw[3 * i + j];
    }
}

template <typename T>
void dynamics_jacobians_sample(const FlatModel<T>& m, const int64_t* vend, const T* Rw, const T* pw, const T* v,
                               const T* vp, const T* ap, const T* fj, const T* qd, T* Mg, T* Dg, T* Row, T* Sw,
                               T* Col, T* out, T* wr) {
  const int64_t nb = m.nb, nv = m.nv, nn = nv * nv;
  std::memset(out, 0, sizeof(T) * 3 * nn);
  for (int64_t b = 0; b < nb; ++b) {  // per-body world terms of G
    const T *R = Rw + 9 * b, *p = pw + 3 * b;
    T *Mgb = Mg + 36 * b, *Dgb = Dg + 36 * b, vw[6], h[6], e[6], c1[6], Mc[6], Cc[36];
    world_inertia(m.M(b), R, p, Mgb);
    sm::transform_motion(R, p, v + 6 * b, vw);
    sm::mv6(Mgb, vw, h);
    for (int i = 0; i < 6; ++i) {  // column i of [v .]^T M^W
      for (int r = 0; r < 6; ++r) Mc[r] = Mgb[6 * r + i];
      sm::cross_force_dual(vw, Mc, c1);
      for (int r = 0; r < 6; ++r) Cc[6 * r + i] = c1[r];
    }
    for (int i = 0; i < 6; ++i) {
      sm::zero6(e);
      e[i] = T(1);
      sm::cross_force_dual(e, h, c1);  // column i of [h ^.]
      for (int r = 0; r < 6; ++r) Dgb[6 * r + i] = -(c1[r] + Cc[6 * r + i] + Cc[6 * i + r]);
    }
  }
  for (int64_t b = nb - 1; b >= 0; --b) {
    const int64_t s = m.q_start[b], n = m.nqj[b], ve = vend[b], par = m.parent[b];
    T *Mgb = Mg + 36 * b, *Dgb = Dg + 36 * b;
    const T *R = Rw + 9 * b, *p = pw + 3 * b;
    if (n) {
      T vj[6], fw[6];
      der::joint_twist(m, b, qd, vj);
      sm::transform_force(R, p, fj + 6 * b, fw);
      for (int i = 0; i < n; ++i) {  // world axes and world rows S^T G
        T k[6];
        const int64_t col = s + i;
        der::K_col(m, b, i, k);
        sm::transform_motion(R, p, k, Sw + 6 * col);
        der::mtv6(Dgb, Sw + 6 * col, Row + 12 * col);
        der::mtv6(Mgb, Sw + 6 * col, Row + 12 * col + 6);
      }
      for (int i = 0; i < n; ++i) {
        const int64_t col = s + i;
        T k[6], vk[6], ak[6], t[6], ja[6], x[6];
        der::K_col(m, b, i, k);
        const T* S = Sw + 6 * col;
        sm::cross_motion(vp + 6 * b, k, vk);  // J_v of dq: [vp .] K
        sm::cross_motion(ap + 6 * b, k, ak);
        sm::cross_motion(vj, vk, t);
        sm::cross_motion(v + 6 * b, vk, x);
        for (int r = 0; r < 6; ++r) ja[r] = ak[r] - t[r] + x[r];  // J_a + [v .] J_v
        T cq_v[6], cq_a[6], cd_a[6];
        sm::transform_motion(R, p, vk, cq_v);   // also the dqd column's J_a
        sm::transform_motion(R, p, ja, cq_a);
        sm::cross_motion(v + 6 * b, k, x);
        for (int r = 0; r < 6; ++r) x[r] += vk[r];
        sm::transform_motion(R, p, x, cd_a);    // dqd: A (J_a + [v .] K), J_a = [vp .] K
        for (int64_t j = s; j < ve; ++j) {  // tau_j, j in the subtree: world row . world column
          const T *rv = Row + 12 * j, *ra = rv + 6;
          out[j * nv + col] = der::dot6(rv, cq_v) + der::dot6(ra, cq_a);
          out[nn + j * nv + col] = der::dot6(rv, S) + der::dot6(ra, cd_a);
          out[2 * nn + j * nv + col] = der::dot6(ra, S);
        }
        for (int64_t kk = s + n; kk < ve; ++kk) {  // tau of b from descendant columns
          out[col * nv + kk] = der::dot6(S, Col + 18 * kk);
          out[nn + col * nv + kk] = der::dot6(S, Col + 18 * kk + 6);
          out[2 * nn + col * nv + kk] = der::dot6(S, Col + 18 * kk + 12);
        }
        // A^-T Y = G cW - [S .]^T f^W (the [f ^.] term of Eq. 32)
        T d1[6], d2[6], cf[6];
        T* Y = Col + 18 * col;
        sm::mv6(Dgb, cq_v, d1);
        sm::mv6(Mgb, cq_a, d2);
        sm::cross_force_dual(S, fw, cf);
        for (int r = 0; r < 6; ++r) Y[r] = d1[r] + d2[r] - cf[r];
        sm::mv6(Dgb, S, d1);
        sm::mv6(Mgb, cd_a, d2);
        for (int r = 0; r < 6; ++r) Y[6 + r] = d1[r] + d2[r];
        sm::mv6(Mgb, S, Y + 12);
      }
    }
    if (par >= 0) {
      T *Mgp = Mg + 36 * par, *Dgp = Dg + 36 * par;
      for (int r = 0; r < 36; ++r) {
        Mgp[r] += Mgb[r];
        Dgp[r] += Dgb[r];
      }
    }
  }
  // the world's row of Eq. (39, 41): F_ex columns are the world-frame columns themselves
  for (int t = 0; t < 3; ++t)
    for (int r = 0; r < 6; ++r)
      for (int64_t kk = 0; kk < nv; ++kk) wr[t * 6 * nv + r * nv + kk] = Col[18 * kk + 6 * t + r];
}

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
      dynamics_jacobians_sample(m, vend.data(), Rw + 9 * nb * n, pw + 3 * nb * n, v + o6, vp + o6, ap + o6,
                                fj + o6, qd + nv * n, Mg, Dg, Row, Sw, Col, out + 3 * nv * nv * n,
                                wr + 18 * nv * n);
    }
  });
}

// rnea_jacobians: the same from the inputs (q, qd, qdd, base_acc): each sample's forward states
// (world poses, twists, parent motion, joint forces) are computed into a per-chunk scratch first
// (forward_sample of recursion.h), so no per-body state tensor is materialised.
template <typename T>
void rnea_jacobians_kernel(const FlatModel<T>& m, int64_t N, const T* q, const T* qd, const T* qdd, const T* ba,
                           int64_t ba_stride, const T* fext, T* out, T* wr) {
  const int64_t nb = m.nb, nv = m.nv;
  std::vector<int64_t> end, vend;
  der::subtree_ends(m, end, vend);
  at::parallel_for(0, N, 1, [&](int64_t begin, int64_t stop) {
    std::vector<T> scratch(72 * nb + 36 * nv + 54 * nb);
    T *Mg = scratch.data(), *Dg = Mg + 36 * nb, *Row = Dg + 36 * nb, *Sw = Row + 12 * nv, *Col = Sw + 6 * nv;
    T *R = Col + 18 * nv, *p = R + 9 * nb, *Rr = p + 3 * nb, *pr = Rr + 9 * nb, *v = pr + 3 * nb, *a = v + 6 * nb,
      *vp = a + 6 * nb, *ap = vp + 6 * nb, *fj = ap + 6 * nb;
    for (int64_t n = begin; n < stop; ++n) {
      forward_sample<T>(m, q + nv * n, qd + nv * n, qdd + nv * n, ba + ba_stride * n, R, p, Rr, pr, v, a, vp, ap,
                        nullptr, fj, fext ? fext + 6 * nb * n : nullptr);
      dynamics_jacobians_sample(m, vend.data(), R, p, v, vp, ap, fj, qd + nv * n, Mg, Dg, Row, Sw, Col,
                                out + 3 * nv * nv * n, wr + 18 * nv * n);
    }
  });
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
  AT_DISPATCH_FLOATING_TYPES(qd.scalar_type(), "torch_cmtm_rnea_jacobians", [&] {
    const auto m = view_model<scalar_t>(ints, reals);
    auto P = [](const at::Tensor& t) { return t.data_ptr<scalar_t>(); };
    rnea_jacobians_kernel<scalar_t>(m, N, P(q), P(qd), P(qdd), P(ba), bas, fext.defined() ? P(fext) : nullptr,
                                    P(out), P(wr));
  });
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

// Per-sample entry point of rnea_jacobians for other kernels (aba_derivatives.cpp), declared in
// derivatives.h: the forward states of one sample into `scratch` (der::rnea_jacobians_scratch reals),
// then tau's Jacobians (3 x nv x nv) into `out` and F_ex's (3 x 6 x nv) into `wr`.
namespace der {
template <typename T>
void rnea_jacobians_sample(const FlatModel<T>& m, const int64_t* vend, const T* q, const T* qd, const T* qdd,
                           const T* ba, const T* fext, T* scratch, T* out, T* wr) {
  const int64_t nb = m.nb, nv = m.nv;
  T *Mg = scratch, *Dg = Mg + 36 * nb, *Row = Dg + 36 * nb, *Sw = Row + 12 * nv, *Col = Sw + 6 * nv;
  T *R = Col + 18 * nv, *p = R + 9 * nb, *Rr = p + 3 * nb, *pr = Rr + 9 * nb, *v = pr + 3 * nb, *a = v + 6 * nb,
    *vp = a + 6 * nb, *ap = vp + 6 * nb, *fj = ap + 6 * nb;
  forward_sample<T>(m, q, qd, qdd, ba, R, p, Rr, pr, v, a, vp, ap, nullptr, fj, fext);
  dynamics_jacobians_sample(m, vend, R, p, v, vp, ap, fj, qd, Mg, Dg, Row, Sw, Col, out, wr);
}
template void rnea_jacobians_sample<float>(const FlatModel<float>&, const int64_t*, const float*, const float*,
                                           const float*, const float*, const float*, float*, float*, float*);
template void rnea_jacobians_sample<double>(const FlatModel<double>&, const int64_t*, const double*,
                                            const double*, const double*, const double*, const double*, double*,
                                            double*, double*);
}  // namespace der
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
