// Per-sample steps of the CMTM Jacobian recursions (seed section 2.3, Eqs. 24-35, and 3.2, Eqs. 36-42),
// the C++ twins of torch_cmtm/algorithms/derivatives.py (whose docstring has the derivation). Everything
// here is allocation-free fixed-size 3/6-vector arithmetic on one sample; vjp.cpp and jacobians.cpp add
// the batch loops and the tensor checks.
//
// Inputs per sample are the saved forward states (kinematics.BodyStates): Rr, pr (relative pose
// A_b^{p(b)}, so B_b = A^-1), vp = B_b v_p, ap = B_b dv_p, and v; and the joint forces fj = f_b^{p(b)}.
// Products with B_b use small_matrix.h: B x = inv_transform_motion(Rr, pr, x) and
// B^T h = transform_force(Rr, pr, h) (so a row vector r times B is transform_force applied to r^T).
#pragma once

#include <torch/extension.h>

#include <string>
#include <vector>

#include "flat_model.h"
#include "recursion.h"
#include "small_matrix.h"

namespace tcm {
namespace der {

// Joint twist vj_b = K_b qd_b (zero for a fixed joint).
template <typename T>
inline void joint_twist(const FlatModel<T>& m, int64_t b, const T* qd, T* vj) {
  if (m.nqj[b]) K_times(m, b, qd + m.q_start[b], vj); else sm::zero6(vj);
}

// Column i of K_b (a unit joint-space vector through Eq. 22's K_b).
template <typename T>
inline void K_col(const FlatModel<T>& m, int64_t b, int i, T* k) {
  T e[6] = {T(0), T(0), T(0), T(0), T(0), T(0)};
  e[i] = T(1);
  K_times(m, b, e, k);
}

template <typename T> inline T dot6(const T* a, const T* b) {
  return a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3] + a[4] * b[4] + a[5] * b[5];
}

// The backward sweep shared by every VJP (derivatives.state_sweep_vjp): on entry ua, uv, uacc (nb x 6)
// hold the cotangents r_b of (d alpha_b, d v_b, d dv_b); they are accumulated in place into
// U_b = r_b + sum_c U_c X^_c (Eq. 25 transposed), and U_b J_(b,b) (Eq. 27) is written to gq, gqd, gqdd
// (nv each). kAlpha = false treats ua as zero (dynamics: the alpha block of H of Eqs. 19-20 is zero).
// extra (nb x 6, may be null) adds K_b^T extra_b to gq (the [f ^.] term of Eq. 32).
template <typename T, bool kAlpha>
inline void state_sweep(const FlatModel<T>& m, const T* Rr, const T* pr, const T* vp, const T* ap, const T* qd,
                        T* ua, T* uv, T* uacc, const T* extra, T* gq, T* gqd, T* gqdd) {
  for (int64_t b = m.nb - 1; b >= 0; --b) {
    const T *vpb = vp + 6 * b, *apb = ap + 6 * b;
    T *uab = kAlpha ? ua + 6 * b : nullptr, *uvb = uv + 6 * b, *uaccb = uacc + 6 * b;
    T vj[6], c1[6], w[6];
    joint_twist(m, b, qd, vj);
    sm::cross_force_dual(vj, uaccb, c1);
    for (int i = 0; i < 6; ++i) w[i] = uvb[i] - c1[i];  // U_v - [vj .]^T U_a: the d v row of U X^
    if (m.nqj[b]) {
      const int64_t s = m.q_start[b];
      T tq[6], cu[6], c2[6], c3[6];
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
      const T *R = Rr + 9 * b, *p = pr + 3 * b;
      if (kAlpha) sm::add_transform_force(R, p, uab, ua + 6 * par);
      sm::add_transform_force(R, p, w, uv + 6 * par);
      sm::add_transform_force(R, p, uaccb, uacc + 6 * par);
    }
  }
}

// ---- 6x6 helpers for the full Jacobians (row-major) ---------------------------------------------------

// O = B^T X B for B = A(pr, Rr)^-1: columns through transform_force, then rows.
template <typename T>
inline void congruence(const T* R, const T* p, const T* X, T* O) {
  T Y[36], col[6], t[6];
  for (int c = 0; c < 6; ++c) {
    for (int r = 0; r < 6; ++r) col[r] = X[6 * r + c];
    sm::transform_force(R, p, col, t);
    for (int r = 0; r < 6; ++r) Y[6 * r + c] = t[r];
  }
  for (int r = 0; r < 6; ++r) sm::transform_force(R, p, Y + 6 * r, O + 6 * r);
}

// o = X^T k (row vector k^T X)
template <typename T>
inline void mtv6(const T* X, const T* k, T* o) {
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

// rnea_jacobians for one sample (defined in jacobians.cpp): the forward pass (recursion.h forward_sample,
// with the optional body-frame wrenches fext) and the full Jacobians of tau (out: 3 x nv x nv) and F_ex
// (wr: 3 x 6 x nv) w.r.t. (dq tangent, qd, qdd); vend from subtree_ends, scratch of
// rnea_jacobians_scratch(nb, nv) reals.
inline int64_t rnea_jacobians_scratch(int64_t nb, int64_t nv) { return 72 * nb + 36 * nv + 54 * nb; }
template <typename T>
void rnea_jacobians_sample(const FlatModel<T>& m, const int64_t* vend, const T* q, const T* qd, const T* qdd,
                           const T* ba, const T* fext, T* scratch, T* out, T* wr);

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
