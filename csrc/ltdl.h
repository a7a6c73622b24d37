// Sparse LTDL factorisation of the joint-space inertia matrix and solves with it (Featherstone, RBDA 6.5):
// the C++ twin of torch_cmtm/algorithms/forward_dynamics.py::ltdl_factor / ltdl_solve.
//
// With lambda(i) the parent dof of dof i (the previous dof of the same joint, else the last dof of the
// nearest ancestor body that has dofs; -1 at a root), M_ij != 0 only when i, j lie on one path to the
// root, and the factorisation M = L^T D L (L unit lower triangular, L_ij != 0 only for j an ancestor of i)
// has no fill-in:
//   for k = n-1 .. 0:  d_k = H_kk;  for i = lambda(k), lambda(lambda(k)), ...:
//                        a = H_ki / d_k;  H_ij -= a H_kj for j = i, lambda(i), ...;  H_ki = a
// Solving M X = B: X <- L^-T X (rows i from the leaves: X_j -= L_ij X_i for the ancestors j of i),
// X_i /= d_i, X <- L^-1 X (rows i from the root: X_i -= L_ij X_j). Rows of X are contiguous, so the row
// updates vectorise over the right-hand sides.
#pragma once

#include <cstdint>
#include <vector>

#include "flat_model.h"

namespace tcm {
namespace ltdl {

// lambda(i) for every dof (see the file comment).
template <typename T>
inline std::vector<int64_t> dof_parents(const FlatModel<T>& m) {
  std::vector<int64_t> lam(m.nv), last(m.nb, -1);
  for (int64_t b = 0; b < m.nb; ++b) {
    const int64_t par = m.parent[b], s = m.q_start[b], n = m.nqj[b];
    const int64_t up = par < 0 ? -1 : last[par];
    for (int64_t i = 0; i < n; ++i) lam[s + i] = i == 0 ? up : s + i - 1;
    last[b] = n ? s + n - 1 : up;
  }
  return lam;
}

// In-place LTDL of one sample's H (nv x nv, row-major, only entries (i, j) with j an ancestor-or-self of
// i are read and written); dinv receives 1 / d (0 where the pivot is not above pivot_min: flagged in bad).
template <typename T>
inline void ltdl_factor(int64_t nv, const int64_t* lam, T* H, const T* pivot_min, T* dinv, uint8_t* bad) {
  for (int64_t k = nv - 1; k >= 0; --k) {
    const T dk = H[k * nv + k];
    const bool ok = dk > pivot_min[k];  // false for NaN
    bad[k] |= static_cast<uint8_t>(!ok);
    dinv[k] = ok ? T(1) / dk : T(0);
    for (int64_t i = lam[k]; i >= 0; i = lam[i]) {
      const T a = H[k * nv + i] * dinv[k];
      for (int64_t j = i; j >= 0; j = lam[j]) H[i * nv + j] -= a * H[k * nv + j];
      H[k * nv + i] = a;
    }
  }
}

// y -= a x over one row (distinct rows never alias: lets the compiler vectorise)
template <typename T>
inline void row_axpy(int64_t w, T a, const T* __restrict__ x, T* __restrict__ y) {
  for (int64_t c = 0; c < w; ++c) y[c] -= a * x[c];
}

// X (nv x w, row-major) <- alpha M^-1 X from the factors of ltdl_factor.
template <typename T>
inline void ltdl_solve(int64_t nv, int64_t w, const int64_t* lam, const T* H, const T* dinv, T alpha, T* X) {
  for (int64_t i = nv - 1; i >= 0; --i)  // L^-T
    for (int64_t j = lam[i]; j >= 0; j = lam[j]) row_axpy(w, H[i * nv + j], X + i * w, X + j * w);
  for (int64_t i = 0; i < nv; ++i) {  // alpha D^-1
    const T s = alpha * dinv[i];
    T* xi = X + i * w;
    for (int64_t c = 0; c < w; ++c) xi[c] *= s;
  }
  for (int64_t i = 0; i < nv; ++i)  // L^-1
    for (int64_t j = lam[i]; j >= 0; j = lam[j]) row_axpy(w, H[i * nv + j], X + j * w, X + i * w);
}

// X (nv x nv, row-major) <- M^-1 from the factors of ltdl_factor. As ltdl_solve with X = E, except that
// during L^-T row i is nonzero only in the columns of its subtree, [i, vend[i]) (vend: the end of the
// subtree of the dof's body in dof order), which the first sweep and the scaling exploit.
template <typename T>
inline void ltdl_inverse(int64_t nv, const int64_t* lam, const int64_t* vend, const T* H, const T* dinv, T* X) {
  for (int64_t i = 0; i < nv * nv; ++i) X[i] = T(0);
  for (int64_t i = 0; i < nv; ++i) X[i * nv + i] = T(1);
  for (int64_t i = nv - 1; i >= 0; --i)  // L^-T
    for (int64_t j = lam[i]; j >= 0; j = lam[j])
      row_axpy(vend[i] - i, H[i * nv + j], X + i * nv + i, X + j * nv + i);
  for (int64_t i = 0; i < nv; ++i) {  // D^-1
    T* xi = X + i * nv;
    for (int64_t c = i; c < vend[i]; ++c) xi[c] *= dinv[i];
  }
  for (int64_t i = 0; i < nv; ++i)  // L^-1
    for (int64_t j = lam[i]; j >= 0; j = lam[j]) row_axpy(nv, H[i * nv + j], X + j * nv, X + i * nv);
}

// vend of ltdl_inverse: for every dof, the end (exclusive, in dof order) of the subtree of its body.
template <typename T>
inline std::vector<int64_t> dof_subtree_ends(const FlatModel<T>& m) {
  std::vector<int64_t> end(m.nb), out(m.nv);
  for (int64_t b = 0; b < m.nb; ++b) end[b] = b + 1;
  for (int64_t b = m.nb - 1; b >= 0; --b)
    if (m.parent[b] >= 0 && end[b] > end[m.parent[b]]) end[m.parent[b]] = end[b];
  for (int64_t b = 0; b < m.nb; ++b) {
    const int64_t e = end[b] - 1, ve = m.q_start[e] + m.nqj[e];
    for (int64_t i = 0; i < m.nqj[b]; ++i) out[m.q_start[b] + i] = ve;
  }
  return out;
}

}  // namespace ltdl
}  // namespace tcm
