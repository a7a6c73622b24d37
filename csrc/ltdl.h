// Sparse LTDL factorisation of the joint-space inertia matrix and solves with it (Featherstone, RBDA 6.5):
// the C++ twin of torch_cmtm/algorithms/forward_dynamics.py::ltdl_factor / ltdl_solve.
//
// With lambda(i) the parent dof of dof i (the previous dof of the same joint, else the last dof of the
// nearest ancestor body that has dofs; -1 at a root), M_ij != 0 only when i, j lie on one path to the
// root, and the factorisation M = L^T D L (L unit lower triangular, L_ij != 0 only for j an ancestor of i)
// has no fill-in:
//   for k = n-1 .. 0:  d_k = H_kk;  for i = lambda(k), lambda(lambda(k)), ...:
//                        a = H_ki / d_k;  H_ij -= a H_kj for j = i, lambda(i), ...;  H_ki = a
// Solving M X = B: X <- L^-T X (rows j from the leaves: X_j -= L_ij X_i for the descendants i of j),
// X_i /= d_i, X <- L^-1 X (rows i from the root: X_i -= L_ij X_j for the ancestors j of i). Rows of X
// are contiguous, so the updates vectorise over the right-hand sides.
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

// Solves work on column chunks of kChunk right-hand sides held in registers, each sweep a gather (one
// load per multiply-add, no store in the inner loop): L^-T as y_j = b_j - sum over the subtree of j of
// L_ij y_i (j from the leaves), L^-1 as x_i = x_i - sum over the ancestors j of i of L_ij x_j. Row
// widths must be multiples of kChunk (callers pad their scratch).
constexpr int64_t kChunk = 16;
inline int64_t padded(int64_t w) { return (w + kChunk - 1) / kChunk * kChunk; }

// X (nv x w, row-major, w a multiple of kChunk) <- alpha M^-1 X from the factors of ltdl_factor; vend from
// dof_subtree_ends.
template <typename T>
inline void ltdl_solve(int64_t nv, int64_t w, const int64_t* lam, const int64_t* vend, const T* H, const T* dinv,
                       T alpha, T* X) {
  for (int64_t c0 = 0; c0 < w; c0 += kChunk) {
    for (int64_t j = nv - 1; j >= 0; --j) {  // L^-T
      T acc[kChunk];
      T* xj = X + j * w + c0;
      for (int c = 0; c < kChunk; ++c) acc[c] = xj[c];
      for (int64_t i = j + 1; i < vend[j]; ++i) {
        const T l = H[i * nv + j];
        const T* xi = X + i * w + c0;
        for (int c = 0; c < kChunk; ++c) acc[c] -= l * xi[c];
      }
      for (int c = 0; c < kChunk; ++c) xj[c] = acc[c];
    }
    for (int64_t i = 0; i < nv; ++i) {  // alpha D^-1, then L^-1
      T acc[kChunk];
      T* xi = X + i * w + c0;
      const T s = alpha * dinv[i];
      for (int c = 0; c < kChunk; ++c) acc[c] = s * xi[c];
      for (int64_t j = lam[i]; j >= 0; j = lam[j]) {
        const T l = H[i * nv + j];
        const T* xj = X + j * w + c0;
        for (int c = 0; c < kChunk; ++c) acc[c] -= l * xj[c];
      }
      for (int c = 0; c < kChunk; ++c) xi[c] = acc[c];
    }
  }
}

// X (nv x ld, row-major, ld >= nv a multiple of kChunk; the first nv columns) <- M^-1. As ltdl_solve with
// X = E, except that L^-T leaves row j nonzero only in the columns of its subtree [j, vend[j]), which
// that sweep exploits (a scatter over the few nonzeros).
template <typename T>
inline void ltdl_inverse(int64_t nv, int64_t ld, const int64_t* lam, const int64_t* vend, const T* H, const T* dinv,
                         T* X) {
  for (int64_t i = 0; i < nv * ld; ++i) X[i] = T(0);
  for (int64_t i = 0; i < nv; ++i) X[i * ld + i] = T(1);
  for (int64_t i = nv - 1; i >= 0; --i)  // L^-T: row i is final here, nonzero in [i, vend[i])
    for (int64_t j = lam[i]; j >= 0; j = lam[j]) {
      const T l = H[i * nv + j];
      const T* xi = X + i * ld;
      T* xj = X + j * ld;
      for (int64_t c = i; c < vend[i]; ++c) xj[c] -= l * xi[c];
    }
  for (int64_t c0 = 0; c0 < ld; c0 += kChunk)
    for (int64_t i = 0; i < nv; ++i) {  // D^-1, then L^-1
      T acc[kChunk];
      T* xi = X + i * ld + c0;
      for (int c = 0; c < kChunk; ++c) acc[c] = dinv[i] * xi[c];
      for (int64_t j = lam[i]; j >= 0; j = lam[j]) {
        const T l = H[i * nv + j];
        const T* xj = X + j * ld + c0;
        for (int c = 0; c < kChunk; ++c) acc[c] -= l * xj[c];
      }
      for (int c = 0; c < kChunk; ++c) xi[c] = acc[c];
    }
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
