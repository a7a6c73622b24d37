// Per-sample steps of the CMTM Jacobian recursions (seed section 2.3, Eqs. 24-35, and 3.2, Eqs. 36-42),
// the C++ twins of torch_cmtm/algorithms/derivatives.py (whose docstring has the derivation). Everything
// here is allocation-free fixed-size 3/6-vector arithmetic on one sample or one block of lanes (the value
// type V of lanes.h); vjp.cpp and jacobians.cpp add the batch loops and the tensor checks.
//
// Inputs per sample are the saved forward states (kinematics.BodyStates): Rr, pr (relative pose
// A_b^{p(b)}, so B_b = A^-1), vp = B_b v_p, ap = B_b dv_p, and v; and the joint forces fj = f_b^{p(b)}.
// Products with B_b use small_matrix.h: B x = inv_transform_motion(Rr, pr, x) and
// B^T h = transform_force(Rr, pr, h) (so a row vector r times B is transform_force applied to r^T).
#pragma once

#include <ATen/core/Tensor.h>
#include <c10/util/Exception.h>

#include <string>
#include <vector>

#include "flat_model.h"
#include "lanes.h"
#include "recursion.h"
#include "small_matrix.h"

namespace tcm {
namespace der {

// Joint twist vj_b = K_b qd_b (zero for a fixed joint); qd is the sample's (or block's) full nv vector.
template <typename S, typename V>
inline void joint_twist(const FlatModel<S>& m, int64_t b, const V* qd, V* vj) {
  if (m.nqj[b]) K_times(m, b, qd + m.q_start[b], vj); else sm::zero6(vj);
}

// Column i of K_b (a unit joint-space vector through Eq. 22's K_b): a model constant.
template <typename S>
inline void K_col(const FlatModel<S>& m, int64_t b, int i, S* k) {
  S e[6] = {S(0), S(0), S(0), S(0), S(0), S(0)};
  e[i] = S(1);
  K_times(m, b, e, k);
}

template <typename A, typename B> inline auto dot6(const A* a, const B* b) {
  return a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3] + a[4] * b[4] + a[5] * b[5];
}

// The backward sweep shared by every VJP (derivatives.state_sweep_vjp): on entry ua, uv, uacc (nb x 6)
// hold the cotangents r_b of (d alpha_b, d v_b, d dv_b); they are accumulated in place into
// U_b = r_b + sum_c U_c X^_c (Eq. 25 transposed), and U_b J_(b,b) (Eq. 27) is written to gq, gqd, gqdd
// (nv each). kAlpha = false treats ua as zero (dynamics: the alpha block of H of Eqs. 19-20 is zero).
// extra (nb x 6, may be null) adds K_b^T extra_b to gq (the [f ^.] term of Eq. 32).
template <typename V, bool kAlpha, typename S>
inline void state_sweep(const FlatModel<S>& m, const V* Rr, const V* pr, const V* vp, const V* ap, const V* qd,
                        V* ua, V* uv, V* uacc, const V* extra, V* gq, V* gqd, V* gqdd) {
  for (int64_t b = m.nb - 1; b >= 0; --b) {
    const V *vpb = vp + 6 * b, *apb = ap + 6 * b;
    V *uab = kAlpha ? ua + 6 * b : nullptr, *uvb = uv + 6 * b, *uaccb = uacc + 6 * b;
    V vj[6], c1[6], w[6];
    joint_twist(m, b, qd, vj);
    sm::cross_force_dual(vj, uaccb, c1);
    for (int i = 0; i < 6; ++i) w[i] = uvb[i] - c1[i];  // U_v - [vj .]^T U_a: the d v row of U X^
    if (m.nqj[b]) {
      const int64_t s = m.q_start[b];
      V tq[6], cu[6], c2[6], c3[6];
      sm::cross_force_dual(vpb, uaccb, cu);
      sm::cross_force_dual(vpb, w, c2);   // [vp .]^T (U_v - [vj .]^T U_a)
      sm::cross_force_dual(apb, uaccb, c3);
      for (int i = 0; i < 6; ++i) {
        tq[i] = c2[i] + c3[i];
        if (kAlpha) tq[i] += uab[i];
        if (extra != nullptr) tq[i] += extra[6 * b + i];
        cu[i] += uvb[i];
      }
      KT_times(m, b, tq, gq + s);
      KT_times(m, b, cu, gqd + s);
      KT_times(m, b, uaccb, gqdd + s);
    }
    const int64_t par = m.parent[b];
    if (par >= 0) {
      const V *R = Rr + 9 * b, *p = pr + 3 * b;
      if (kAlpha) sm::add_transform_force(R, p, uab, ua + 6 * par);
      sm::add_transform_force(R, p, w, uv + 6 * par);
      sm::add_transform_force(R, p, uaccb, uacc + 6 * par);
    }
  }
}

// ---- 6x6 helpers for the full Jacobians (row-major) ---------------------------------------------------

// O = B^T X B for B = A(pr, Rr)^-1: columns through transform_force, then rows.
template <typename V>
inline void congruence(const V* R, const V* p, const V* X, V* O) {
  V Y[36], col[6], t[6];
  for (int c = 0; c < 6; ++c) {
    for (int r = 0; r < 6; ++r) col[r] = X[6 * r + c];
    sm::transform_force(R, p, col, t);
    for (int r = 0; r < 6; ++r) Y[6 * r + c] = t[r];
  }
  for (int r = 0; r < 6; ++r) sm::transform_force(R, p, Y + 6 * r, O + 6 * r);
}

// o = X^T k (row vector k^T X)
template <typename A, typename B, typename O>
inline void mtv6(const A* X, const B* k, O* o) {
  for (int c = 0; c < 6; ++c)
    o[c] = X[c] * k[0] + X[6 + c] * k[1] + X[12 + c] * k[2] + X[18 + c] * k[3] + X[24 + c] * k[4] + X[30 + c] * k[5];
}

// Exclusive end of every body's subtree (depth-first order) and its end in dof order.
template <typename T>
inline void subtree_ends(const FlatModel<T>& m, std::vector<int64_t>& end, std::vector<int64_t>& vend) {
  const int64_t nb = m.nb;
  end.resize(nb);
  vend.resize(nb);
  for (int64_t b = 0; b < nb; ++b) end[b] = b + 1;
  for (int64_t b = nb - 1; b >= 0; --b)
    if (m.parent[b] >= 0 && end[b] > end[m.parent[b]]) end[m.parent[b]] = end[b];
  for (int64_t b = 0; b < nb; ++b) vend[b] = m.q_start[end[b] - 1] + m.nqj[end[b] - 1];
}

// ---- full Jacobians of tau and F_ex (jacobians.cpp, aba_derivatives.cpp) ------------------------------

// World-frame form of the recursion of tau's Jacobians (jacobians.cpp, Eq. 33). With the world poses A_b = A(p_b, R_b) and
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
template <typename S, typename V>
inline void world_inertia(const S* M, const V* R, const V* p, V* O) {
  const S mass = M[0];
  const S mc[3] = {-M[6 * 4 + 2], M[6 * 3 + 2], -M[6 * 3 + 1]};  // M21 = [mc x]
  S I[9];
  V RI[9], Iw[9], y[3];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) I[3 * i + j] = M[6 * (3 + i) + 3 + j];
  sm::mm3(R, I, RI);
  for (int i = 0; i < 3; ++i)  // R I R^T
    for (int j = 0; j < 3; ++j) Iw[3 * i + j] = RI[3 * i] * R[3 * j] + RI[3 * i + 1] * R[3 * j + 1] + RI[3 * i + 2] * R[3 * j + 2];
  sm::mv3(R, mc, y);  // R mc
  // I_W = R I R^T - m [p x]^2 - [p x][y x] - [y x][p x];  [a x][b x] = b a^T - (a.b) E
  const V pp = sm::dot3(p, p), py = sm::dot3(p, y);
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      Iw[3 * i + j] += -mass * (p[j] * p[i] - (i == j ? pp : V{})) - (y[i] * p[j] - (i == j ? py : V{})) -
                       (p[i] * y[j] - (i == j ? py : V{}));
  V c[3] = {y[0] + mass * p[0], y[1] + mass * p[1], y[2] + mass * p[2]};  // m c^W
  const V C[9] = {V{}, -c[2], c[1], c[2], V{}, -c[0], -c[1], c[0], V{}};
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) {
      O[6 * i + j] = sm::lift<V>(i == j ? mass : S(0));
      O[6 * i + 3 + j] = -C[3 * i + j];
      O[6 * (3 + i) + j] = C[3 * i + j];
      O[6 * (3 + i) + 3 + j] = Iw[3 * i + j];
    }
}

// One sample (or block of lanes): out (3, nv, nv) and wr (3, 6, nv) from the world poses Rw, pw, twists v,
// parent motion vp, ap and joint forces fj; Mg, Dg (36 nb), Row (12 nv), Sw (6 nv), Col (18 nv) are scratch.
template <typename S, typename V>
inline void dynamics_jacobians_sample(const FlatModel<S>& m, const int64_t* vend, const V* Rw, const V* pw,
                                      const V* v, const V* vp, const V* ap, const V* fj, const V* qd, V* Mg, V* Dg,
                                      V* Row, V* Sw, V* Col, V* out, V* wr) {
  const int64_t nb = m.nb, nv = m.nv, nn = nv * nv;
  for (int64_t i = 0; i < 3 * nn; ++i) out[i] = V{};
  for (int64_t b = 0; b < nb; ++b) {  // per-body world terms of G
    const V *R = Rw + 9 * b, *p = pw + 3 * b;
    V *Mgb = Mg + 36 * b, *Dgb = Dg + 36 * b, vw[6], h[6], c1[6], Mc[6], Cc[36];
    world_inertia(m.M(b), R, p, Mgb);
    sm::transform_motion(R, p, v + 6 * b, vw);
    sm::mv6(Mgb, vw, h);
    for (int i = 0; i < 6; ++i) {  // column i of [v .]^T M^W
      for (int r = 0; r < 6; ++r) Mc[r] = Mgb[6 * r + i];
      sm::cross_force_dual(vw, Mc, c1);
      for (int r = 0; r < 6; ++r) Cc[6 * r + i] = c1[r];
    }
    for (int i = 0; i < 6; ++i) {
      S e[6] = {S(0), S(0), S(0), S(0), S(0), S(0)};
      e[i] = S(1);
      sm::cross_force_dual(e, h, c1);  // column i of [h ^.]
      for (int r = 0; r < 6; ++r) Dgb[6 * r + i] = -(c1[r] + Cc[6 * r + i] + Cc[6 * i + r]);
    }
  }
  for (int64_t b = nb - 1; b >= 0; --b) {
    const int64_t s = m.q_start[b], n = m.nqj[b], ve = vend[b], par = m.parent[b];
    V *Mgb = Mg + 36 * b, *Dgb = Dg + 36 * b;
    const V *R = Rw + 9 * b, *p = pw + 3 * b;
    if (n) {
      V vj[6], fw[6];
      der::joint_twist(m, b, qd, vj);
      sm::transform_force(R, p, fj + 6 * b, fw);
      for (int i = 0; i < n; ++i) {  // world axes and world rows S^T G
        S k[6];
        const int64_t col = s + i;
        der::K_col(m, b, i, k);
        sm::transform_motion(R, p, k, Sw + 6 * col);
        der::mtv6(Dgb, Sw + 6 * col, Row + 12 * col);
        der::mtv6(Mgb, Sw + 6 * col, Row + 12 * col + 6);
      }
      for (int i = 0; i < n; ++i) {
        const int64_t col = s + i;
        S k[6];
        V vk[6], ak[6], t[6], ja[6], x[6];
        der::K_col(m, b, i, k);
        const V* Sc = Sw + 6 * col;
        sm::cross_motion(vp + 6 * b, k, vk);  // J_v of dq: [vp .] K
        sm::cross_motion(ap + 6 * b, k, ak);
        sm::cross_motion(vj, vk, t);
        sm::cross_motion(v + 6 * b, vk, x);
        for (int r = 0; r < 6; ++r) ja[r] = ak[r] - t[r] + x[r];  // J_a + [v .] J_v
        V cq_v[6], cq_a[6], cd_a[6];
        sm::transform_motion(R, p, vk, cq_v);   // also the dqd column's J_a
        sm::transform_motion(R, p, ja, cq_a);
        sm::cross_motion(v + 6 * b, k, x);
        for (int r = 0; r < 6; ++r) x[r] += vk[r];
        sm::transform_motion(R, p, x, cd_a);    // dqd: A (J_a + [v .] K), J_a = [vp .] K
        for (int64_t j = s; j < ve; ++j) {  // tau_j, j in the subtree: world row . world column
          const V *rv = Row + 12 * j, *ra = rv + 6;
          out[j * nv + col] = der::dot6(rv, cq_v) + der::dot6(ra, cq_a);
          out[nn + j * nv + col] = der::dot6(rv, Sc) + der::dot6(ra, cd_a);
          out[2 * nn + j * nv + col] = der::dot6(ra, Sc);
        }
        for (int64_t kk = s + n; kk < ve; ++kk) {  // tau of b from descendant columns
          out[col * nv + kk] = der::dot6(Sc, Col + 18 * kk);
          out[nn + col * nv + kk] = der::dot6(Sc, Col + 18 * kk + 6);
          out[2 * nn + col * nv + kk] = der::dot6(Sc, Col + 18 * kk + 12);
        }
        // A^-T Y = G cW - [S .]^T f^W (the [f ^.] term of Eq. 32)
        V d1[6], d2[6], cf[6];
        V* Y = Col + 18 * col;
        sm::mv6(Dgb, cq_v, d1);
        sm::mv6(Mgb, cq_a, d2);
        sm::cross_force_dual(Sc, fw, cf);
        for (int r = 0; r < 6; ++r) Y[r] = d1[r] + d2[r] - cf[r];
        sm::mv6(Dgb, Sc, d1);
        sm::mv6(Mgb, cd_a, d2);
        for (int r = 0; r < 6; ++r) Y[6 + r] = d1[r] + d2[r];
        sm::mv6(Mgb, Sc, Y + 12);
      }
    }
    if (par >= 0) {
      V *Mgp = Mg + 36 * par, *Dgp = Dg + 36 * par;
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

// Per-block scratch of rnea_jacobians_block (values of the lane type).
inline int64_t rnea_jacobians_scratch(int64_t nb, int64_t nv) { return 72 * nb + 36 * nv + 54 * nb; }

// One sample (or block of lanes) of rnea_jacobians from its inputs: the forward pass (recursion.h
// forward_sample, with the optional body-frame wrenches fext, nb x 6) into `scratch`
// (rnea_jacobians_scratch values), then tau's Jacobians (3 x nv x nv) into `out` and F_ex's (3 x 6 x nv)
// into `wr`; vend from subtree_ends.
template <typename S, typename V>
inline void rnea_jacobians_block(const FlatModel<S>& m, const int64_t* vend, const V* q, const V* qd, const V* qdd,
                                 const V* ba, const V* fext, V* scratch, V* out, V* wr) {
  const int64_t nb = m.nb, nv = m.nv;
  V *Mg = scratch, *Dg = Mg + 36 * nb, *Row = Dg + 36 * nb, *Sw = Row + 12 * nv, *Col = Sw + 6 * nv;
  V *R = Col + 18 * nv, *p = R + 9 * nb, *Rr = p + 3 * nb, *pr = Rr + 9 * nb, *v = pr + 3 * nb, *a = v + 6 * nb,
    *vp = a + 6 * nb, *ap = vp + 6 * nb, *fj = ap + 6 * nb;
  forward_sample(m, q, qd, qdd, ba, R, p, Rr, pr, v, a, vp, ap, static_cast<V*>(nullptr), fj, fext);
  dynamics_jacobians_sample(m, vend, R, p, v, vp, ap, fj, qd, Mg, Dg, Row, Sw, Col, out, wr);
}

// Whether a block of W lanes of n values per lane stays in a core's L2 cache (1 MiB budget): above it
// (trees of nv ~ 100) the lanes thrash the cache and the one-sample path is faster. Depends on the model
// only, so the choice never depends on the batch.
template <typename T>
inline bool lanes_fit_l2(int64_t n) {
  return n * lanes::width<T>() * int64_t(sizeof(T)) <= (int64_t(1) << 20);
}

// ---- tensor checks ------------------------------------------------------------------------------------

// A per-body state (N, nb, *inner) of the model's dtype, returned contiguous.
inline at::Tensor check_state(const at::Tensor& x, const char* fn, const char* name, int64_t N, int64_t nb,
                              std::initializer_list<int64_t> inner, const at::Tensor& reals) {
  std::vector<int64_t> want{N, nb};
  want.insert(want.end(), inner.begin(), inner.end());
  TORCH_CHECK(x.device().is_cpu(), fn, ": ", name, " must be a CPU tensor, got device ", x.device());
  TORCH_CHECK(x.scalar_type() == reals.scalar_type(), fn, ": ", name, " has dtype ", x.scalar_type(),
              " but the model is ", reals.scalar_type());
  TORCH_CHECK(x.sizes().vec() == want, fn, ": ", name, " has shape ", x.sizes(), ", expected ",
              at::IntArrayRef(want));
  return x.contiguous();
}

// The batch size from qd (N, nv) after validating the model and qd.
inline int64_t check_qd(const at::Tensor& ints, const at::Tensor& reals, const at::Tensor& qd, const char* fn) {
  check_flat_model(ints, reals);
  TORCH_CHECK(qd.dim() == 2, fn, ": qd must be 2-D (N, nv) (the Python wrapper flattens batch dims), got shape ",
              qd.sizes());
  return qd.size(0);
}

}  // namespace der
}  // namespace tcm
