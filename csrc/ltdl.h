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
// X_i /= d_i, X <- L^-1 X (rows i from the root: X_i -= L_ij X_j for the ancestors j of i).
//
// Every routine is a template on the lane type V (lanes.h): one sample (V = T) or one block of lanes, H
// and X holding one value of V per entry; pivots are tested lane by lane (pivot_inverse). Rows of X are
// contiguous, so the updates run on chunks of columns held in registers (a gather: one load per
// multiply-add, no store in the inner loop).
#pragma once

#include <cstdint>
#include <type_traits>
#include <vector>

#include "flat_model.h"
#include "lanes.h"
#include "small_matrix.h"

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

// 1 / d where the pivot d is above pivot_min (false for NaN), zero elsewhere, lane by lane; *bad is set
// when any lane was refused (a singular mass matrix).
template <typename S, typename V>
inline V pivot_inverse(V d, S pivot_min, uint8_t* bad) {
  const auto ok = d > pivot_min;
  if constexpr (lanes::is_pack<V>()) {
    *bad |= static_cast<uint8_t>(lanes::any(ok == 0));
    const V safe = ok ? d : V{} + S(1);  // keeps the unused quotient finite
    return ok ? S(1) / safe : V{};
  } else {
    *bad |= static_cast<uint8_t>(!ok);
    return ok ? S(1) / d : S(0);
  }
}

// In-place LTDL of one sample's (or block's) H (nv x nv, row-major, only entries (i, j) with j an
// ancestor-or-self of i are read and written); dinv receives 1 / d (0 where the pivot is not above
// pivot_min: flagged in bad, per dof).
template <typename S, typename V>
inline void ltdl_factor(int64_t nv, const int64_t* lam, V* H, const S* pivot_min, V* dinv, uint8_t* bad) {
  for (int64_t k = nv - 1; k >= 0; --k) {
    dinv[k] = pivot_inverse(H[k * nv + k], pivot_min[k], bad + k);
    for (int64_t i = lam[k]; i >= 0; i = lam[i]) {
      const V a = H[k * nv + i] * dinv[k];
      for (int64_t j = i; j >= 0; j = lam[j]) H[i * nv + j] -= a * H[k * nv + j];
      H[k * nv + i] = a;
    }
  }
}

namespace detail {

// Columns [c0, c0 + C) of X (rows of stride ld) <- alpha M^-1 X, the C values of a row in registers.
template <int C, typename V, typename S>
inline void solve_chunk(int64_t nv, int64_t ld, int64_t c0, const int64_t* lam, const int64_t* vend, const V* H,
                        const V* dinv, S alpha, V* X) {
  for (int64_t j = nv - 1; j >= 0; --j) {  // L^-T, gathering over the subtree of j
    V acc[C];
    V* xj = X + j * ld + c0;
    for (int c = 0; c < C; ++c) acc[c] = xj[c];
    for (int64_t i = j + 1; i < vend[j]; ++i) {
      const V l = H[i * nv + j];
      const V* xi = X + i * ld + c0;
      for (int c = 0; c < C; ++c) acc[c] -= l * xi[c];
    }
    for (int c = 0; c < C; ++c) xj[c] = acc[c];
  }
  for (int64_t i = 0; i < nv; ++i) {  // alpha D^-1, then L^-1, gathering over the ancestors of i
    V acc[C];
    V* xi = X + i * ld + c0;
    const V s = alpha * dinv[i];
    for (int c = 0; c < C; ++c) acc[c] = s * xi[c];
    for (int64_t j = lam[i]; j >= 0; j = lam[j]) {
      const V l = H[i * nv + j];
      const V* xj = X + j * ld + c0;
      for (int c = 0; c < C; ++c) acc[c] -= l * xj[c];
    }
    for (int c = 0; c < C; ++c) xi[c] = acc[c];
  }
}

// Chunks of C columns from c0 while they fit below w; returns where it stopped.
template <int C, typename V, typename S>
inline int64_t solve_chunks(int64_t nv, int64_t w, int64_t ld, int64_t c0, const int64_t* lam, const int64_t* vend,
                            const V* H, const V* dinv, S alpha, V* X) {
  for (; c0 + C <= w; c0 += C) solve_chunk<C>(nv, ld, c0, lam, vend, H, dinv, alpha, X);
  return c0;
}

}  // namespace detail

// The first w columns of X (nv rows of stride ld) <- alpha M^-1 X from the factors of ltdl_factor; vend
// from dof_subtree_ends. Chunks of 16 / 4 / 1 columns (one sample: 16 scalars fill two vector registers;
// a block of lanes: 4 packs).
template <typename S, typename V>
inline void ltdl_solve(int64_t nv, int64_t w, int64_t ld, const int64_t* lam, const int64_t* vend, const V* H,
                       const V* dinv, S alpha, V* X) {
  int64_t c0 = 0;
  if constexpr (!lanes::is_pack<V>()) c0 = detail::solve_chunks<16>(nv, w, ld, c0, lam, vend, H, dinv, alpha, X);
  c0 = detail::solve_chunks<4>(nv, w, ld, c0, lam, vend, H, dinv, alpha, X);
  detail::solve_chunks<1>(nv, w, ld, c0, lam, vend, H, dinv, alpha, X);
}

// E (nv x nv, row stride ld) <- M^-1. As ltdl_solve with X = identity, except that L^-T leaves row j
// nonzero only in the columns of its subtree [j, vend[j]), which that sweep exploits (a scatter over the
// few nonzeros).
template <typename S, typename V>
inline void ltdl_inverse(int64_t nv, int64_t ld, const int64_t* lam, const int64_t* vend, const V* H, const V* dinv,
                         V* E) {
  for (int64_t i = 0; i < nv; ++i)
    for (int64_t c = 0; c < nv; ++c) E[i * ld + c] = sm::lift<V>(S(i == c ? 1 : 0));
  for (int64_t i = nv - 1; i >= 0; --i)  // L^-T: row i is final here, nonzero in [i, vend[i])
    for (int64_t j = lam[i]; j >= 0; j = lam[j]) {
      const V l = H[i * nv + j];
      const V* ei = E + i * ld;
      V* ej = E + j * ld;
      for (int64_t c = i; c < vend[i]; ++c) ej[c] -= l * ei[c];
    }
  // D^-1, then L^-1: ltdl_solve's second sweep (the first is done)
  auto second = [&](auto chunk, int64_t c0) {
    constexpr int C = decltype(chunk)::value;
    for (; c0 + C <= nv; c0 += C)
      for (int64_t i = 0; i < nv; ++i) {
        V acc[C];
        V* ei = E + i * ld + c0;
        for (int c = 0; c < C; ++c) acc[c] = dinv[i] * ei[c];
        for (int64_t j = lam[i]; j >= 0; j = lam[j]) {
          const V l = H[i * nv + j];
          const V* ej = E + j * ld + c0;
          for (int c = 0; c < C; ++c) acc[c] -= l * ej[c];
        }
        for (int c = 0; c < C; ++c) ei[c] = acc[c];
      }
    return c0;
  };
  int64_t c0 = 0;
  if constexpr (!lanes::is_pack<V>()) c0 = second(std::integral_constant<int, 16>{}, c0);
  c0 = second(std::integral_constant<int, 4>{}, c0);
  second(std::integral_constant<int, 1>{}, c0);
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
