// Forward dynamics by the articulated-body algorithm: the C++ twin of
// torch_cmtm/algorithms/forward_dynamics.py::aba (whose docstring has the three sweeps). Like the other
// recursions (recursion.h), every step is a template on the lane type V (lanes.h): V = T runs one sample
// (the reference path, also a batch's tail), V a pack runs W samples at once; the model stays scalar (S).
// Every joint type goes through joint_transform, K_times and KT_times of recursion.h; the joint's D pivot
// solve (1, 2, 3 or 6 dofs) is lane-wise, and a pivot that is not above its threshold is inverted as zero
// in that lane only (ltdl::pivot_inverse, a lane-wise select), the body flagged when any lane had one.
//
// Per-block scratch: per body (kAbaBody values) Rr 9 | pr 3 | v 6 | a 6 (a0, then da) | IA 36 | pA 6;
// per dof (kAbaDof values) the row of Y = D^-1 U^T (6) and uh = D^-1 u (1).
//
// The factorisation of M(q) that sweeps 2-3 leave (kept when the caller passes `fac`, kFactor values):
// per body Rr 9 | pr 3, then per dof the row of Y (6), the row of the joint's L (6, entries k < i) and
// 1 / d (1). aba_solve_sample applies M^-1 with it in O(n): sweeps 2-3 without the inertias, since
// U D^-1 u = Y^T u (D symmetric) and qdd = D^-1 u - Y da'.
#pragma once

#include <cstdint>

#include "lanes.h"
#include "ltdl.h"
#include "recursion.h"
#include "small_matrix.h"

namespace tcm {
namespace fd {

constexpr int kAbaBody = 66;
constexpr int kAbaDof = 7;
constexpr int kRr = 0, kPr = 9, kV = 12, kA = 18, kIA = 24, kPA = 60;
constexpr int kFacBody = 12, kFacDof = 13;
inline int64_t factor_size(int64_t nb, int64_t nv) { return kFacBody * nb + kFacDof * nv; }

// O += A(p, R)^-T X A(p, R)^-1 for a symmetric 6x6 X (its upper triangle is read), i.e. B^T X B with
// B = A^-1: the parent-frame articulated inertia of a child. With Z = diag(R, R) X diag(R, R)^T and
// P = [p x]: Y11 = Z11, Y12 = Z12 + Z11 P^T, Y22 = Z22 + P Z12 + (P Z12)^T + P Z11 P^T.
template <typename V>
inline void add_congruence_sym(const V* R, const V* p, const V* X, V* O) {
  V A[9], C[9], Bm[9];  // blocks of X: A = X11, C = X22 (symmetrised from the upper triangle), Bm = X12
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) {
      const int lo = i < j ? i : j, hi = i < j ? j : i;
      A[3 * i + j] = X[6 * lo + hi];
      C[3 * i + j] = X[6 * (3 + lo) + 3 + hi];
      Bm[3 * i + j] = X[6 * i + 3 + j];
    }
  V RA[9], RC[9], RB[9], Z11[9], Z22[9], Z12[9];
  sm::mm3(R, A, RA);
  sm::mm3(R, C, RC);
  sm::mm3(R, Bm, RB);
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)  // (R X) R^T; Z11, Z22 symmetric (upper triangle computed)
      Z12[3 * i + j] = RB[3 * i] * R[3 * j] + RB[3 * i + 1] * R[3 * j + 1] + RB[3 * i + 2] * R[3 * j + 2];
  for (int i = 0; i < 3; ++i)
    for (int j = i; j < 3; ++j) {
      Z11[3 * i + j] = Z11[3 * j + i] = RA[3 * i] * R[3 * j] + RA[3 * i + 1] * R[3 * j + 1] + RA[3 * i + 2] * R[3 * j + 2];
      Z22[3 * i + j] = Z22[3 * j + i] = RC[3 * i] * R[3 * j] + RC[3 * i + 1] * R[3 * j + 1] + RC[3 * i + 2] * R[3 * j + 2];
    }
  // P = [p x] = [[0, -p2, p1], [p2, 0, -p0], [-p1, p0, 0]]; G = Z11 P^T, W = P Z12, two nonzeros per row of P
  const V x = p[0], y = p[1], z = p[2];
  V G[9], W[9];
  for (int i = 0; i < 3; ++i) {
    const V* Zi = Z11 + 3 * i;
    G[3 * i + 0] = -Zi[1] * z + Zi[2] * y;
    G[3 * i + 1] = Zi[0] * z - Zi[2] * x;
    G[3 * i + 2] = -Zi[0] * y + Zi[1] * x;
  }
  for (int j = 0; j < 3; ++j) {
    W[0 + j] = -z * Z12[3 + j] + y * Z12[6 + j];
    W[3 + j] = z * Z12[j] - x * Z12[6 + j];
    W[6 + j] = -y * Z12[j] + x * Z12[3 + j];
  }
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) {
      const V y12 = Z12[3 * i + j] + G[3 * i + j];
      O[6 * i + j] += Z11[3 * i + j];
      O[6 * i + 3 + j] += y12;
      O[6 * (3 + j) + i] += y12;  // Y21 = Y12^T
    }
  for (int j = 0; j < 3; ++j) {  // Y22 = Z22 + W + W^T + P G (P G = P Z11 P^T symmetric)
    const V pg[3] = {-z * G[3 + j] + y * G[6 + j], z * G[j] - x * G[6 + j], -y * G[j] + x * G[3 + j]};
    for (int i = 0; i <= j; ++i) {
      const V v = Z22[3 * i + j] + W[3 * i + j] + W[3 * j + i] + pg[i];
      O[6 * (3 + i) + 3 + j] += v;
      if (i != j) O[6 * (3 + j) + 3 + i] += v;
    }
  }
}

// One sample (or block of lanes). q (nq), qd, tau (nv), ba (6): the world's acceleration [-g; 0], fext
// (nb x 6) or null, pivot_min (nv, scalars): the smallest accepted pivot per dof
// (forward_dynamics.pivot_thresholds). Writes qdd (nv) and sets bad[b] = 1 for every body whose pivot is
// not above its threshold in some lane (inverted as zero there); fac (factor_size values) receives the
// factorisation when not null.
template <typename S, typename V>
inline void aba_sample(const FlatModel<S>& m, const V* q, const V* qd, const V* tau, const V* ba, const V* fext,
                       const S* pivot_min, V* body, V* dof, V* qdd, uint8_t* bad, V* fac = nullptr) {
  const int64_t nb = m.nb;
  const V zero6[6] = {V{}, V{}, V{}, V{}, V{}, V{}};
  // sweep 1, root to leaves: twists, accelerations at qdd = 0, bias forces p = M a0 - [v .]^T M v - fext
  for (int64_t b = 0; b < nb; ++b) {
    V* sb = body + kAbaBody * b;
    const int64_t s = m.q_start[b], par = m.parent[b];
    V vp[6], ap[6];
    joint_transform(m, b, q + s, sb + kRr, sb + kPr);
    const V* spar = body + kAbaBody * par;
    body_motion(m, b, sb + kRr, sb + kPr, par < 0 ? static_cast<const V*>(nullptr) : spar + kV,
                par < 0 ? ba : spar + kA, qd + s, zero6, vp, ap, sb + kV, sb + kA);
    body_force(m, b, sb + kV, sb + kA, sb + kPA);
    if (fext != nullptr)
      for (int i = 0; i < 6; ++i) sb[kPA + i] -= fext[6 * b + i];
    const S* M = m.M(b);
    for (int i = 0; i < 36; ++i) sb[kIA + i] = sm::lift<V>(M[i]);
  }
  // sweep 2, leaves to root: articulated inertias IA and bias forces pA
  for (int64_t b = nb - 1; b >= 0; --b) {
    V* sb = body + kAbaBody * b;
    V *IA = sb + kIA, *pA = sb + kPA;
    const int64_t n = m.nqj[b], s = m.q_start[b];
    if (n == 1) {  // revolute / prismatic: D, u scalars per lane
      V U[6], k[6];
      for (int r = 0; r < 6; ++r) {
        KT_times(m, b, IA + 6 * r, k);
        U[r] = k[0];
      }
      KT_times(m, b, U, k);
      const V di = ltdl::pivot_inverse(k[0], pivot_min[s], bad + b);
      KT_times(m, b, pA, k);
      const V uh = (tau[s] - k[0]) * di;
      V* o = dof + kAbaDof * s;
      for (int c = 0; c < 6; ++c) o[c] = U[c] * di;  // Y
      o[6] = uh;
      if (fac != nullptr) {
        V* r = fac + kFacBody * nb + kFacDof * s;
        for (int c = 0; c < 6; ++c) r[c] = o[c];
        for (int c = 6; c < 12; ++c) r[c] = V{};
        r[12] = di;
      }
      for (int r = 0; r < 6; ++r) {
        pA[r] += U[r] * uh;
        for (int c = r; c < 6; ++c) IA[6 * r + c] -= U[r] * o[c];
      }
    } else if (n) {  // spherical, planar, free: D = L diag(d) L^T (n x n)
      V U[6][6], D[6][6], X[6][7], L[6][6], dinv[6], d[6];
      for (int r = 0; r < 6; ++r) {  // U = IA K, row r of U is K^T (row r of IA) (IA symmetric)
        V k[6];
        KT_times(m, b, IA + 6 * r, k);
        for (int64_t j = 0; j < n; ++j) U[j][r] = k[j];
      }
      for (int64_t j = 0; j < n; ++j) {
        V k[6];
        KT_times(m, b, U[j], k);  // column j of D = K^T U
        for (int64_t i = 0; i < n; ++i) D[i][j] = k[i];
      }
      V kp[6];
      KT_times(m, b, pA, kp);
      for (int64_t i = 0; i < n; ++i) {  // right-hand sides [U^T | u], u = tau - K^T pA
        for (int c = 0; c < 6; ++c) X[i][c] = U[i][c];
        X[i][6] = tau[s + i] - kp[i];
      }
      for (int64_t j = 0; j < n; ++j) {
        V dj = D[j][j];
        for (int64_t k = 0; k < j; ++k) dj -= L[j][k] * L[j][k] * d[k];
        d[j] = dj;
        dinv[j] = ltdl::pivot_inverse(dj, pivot_min[s + j], bad + b);
        for (int64_t i = j + 1; i < n; ++i) {
          V l = D[i][j];
          for (int64_t k = 0; k < j; ++k) l -= L[i][k] * L[j][k] * d[k];
          L[i][j] = l * dinv[j];
        }
      }
      for (int64_t i = 0; i < n; ++i)  // X = D^-1 [U^T | u]
        for (int64_t k = 0; k < i; ++k)
          for (int c = 0; c < 7; ++c) X[i][c] -= L[i][k] * X[k][c];
      for (int64_t i = 0; i < n; ++i)
        for (int c = 0; c < 7; ++c) X[i][c] *= dinv[i];
      for (int64_t i = n - 1; i >= 0; --i)
        for (int64_t k = i + 1; k < n; ++k)
          for (int c = 0; c < 7; ++c) X[i][c] -= L[k][i] * X[k][c];
      for (int64_t i = 0; i < n; ++i) {  // keep Y = D^-1 U^T and uh = D^-1 u for sweep 3
        V* o = dof + kAbaDof * (s + i);
        for (int c = 0; c < 7; ++c) o[c] = X[i][c];
      }
      if (fac != nullptr) {
        for (int64_t i = 0; i < n; ++i) {
          V* o = fac + kFacBody * nb + kFacDof * (s + i);
          for (int c = 0; c < 6; ++c) o[c] = X[i][c];
          for (int64_t k = 0; k < 6; ++k) o[6 + k] = k < i ? L[i][k] : V{};
          o[12] = dinv[i];
        }
      }
      for (int r = 0; r < 6; ++r) {  // Ia = IA - U Y, pa = pA + U uh (in place)
        V acc = V{};
        for (int64_t k = 0; k < n; ++k) acc += U[k][r] * X[k][6];
        pA[r] += acc;
        for (int c = r; c < 6; ++c) {  // upper triangle: all add_congruence_sym reads
          V t = V{};
          for (int64_t k = 0; k < n; ++k) t += U[k][r] * X[k][c];
          IA[6 * r + c] -= t;
        }
      }
    }
    const int64_t par = m.parent[b];
    if (par >= 0) {
      V* sp = body + kAbaBody * par;
      add_congruence_sym(sb + kRr, sb + kPr, IA, sp + kIA);
      sm::add_transform_force(sb + kRr, sb + kPr, pA, sp + kPA);
    }
  }
  // sweep 3, root to leaves: da' = B da_p, qdd = uh - Y da', da = da' + K qdd
  for (int64_t b = 0; b < nb; ++b) {
    V* sb = body + kAbaBody * b;
    const int64_t par = m.parent[b], n = m.nqj[b], s = m.q_start[b];
    V dap[6];
    if (par < 0) sm::zero6(dap);
    else sm::inv_transform_motion(sb + kRr, sb + kPr, body + kAbaBody * par + kA, dap);
    if (fac != nullptr)
      for (int i = 0; i < 12; ++i) fac[kFacBody * b + i] = sb[i];  // Rr | pr
    if (n) {
      for (int64_t i = 0; i < n; ++i) {
        const V* y = dof + kAbaDof * (s + i);
        qdd[s + i] = y[6] - (y[0] * dap[0] + y[1] * dap[1] + y[2] * dap[2] + y[3] * dap[3] + y[4] * dap[4] +
                             y[5] * dap[5]);
      }
      V kq[6];
      K_times(m, b, qdd + s, kq);
      for (int i = 0; i < 6; ++i) sb[kA + i] = dap[i] + kq[i];
    } else {
      sm::copy6(dap, sb + kA);
    }
  }
}

// x (nv) -> M(q)^-1 x from the factorisation `fac` of aba_sample (O(n)); scratch of 12 nb + nv values.
template <typename S, typename V>
inline void aba_solve_sample(const FlatModel<S>& m, const V* fac, const V* x, V* scratch, V* out) {
  const int64_t nb = m.nb;
  V *pA = scratch, *da = pA + 6 * nb, *uh = da + 6 * nb;
  for (int64_t i = 0; i < 6 * nb; ++i) pA[i] = V{};
  const V* dofs = fac + kFacBody * nb;
  for (int64_t b = nb - 1; b >= 0; --b) {  // sweep 2: bias forces only (u = x - K^T pA, pa = pA + Y^T u)
    const int64_t n = m.nqj[b], s = m.q_start[b];
    V* pAb = pA + 6 * b;
    if (n) {
      V kp[6], u[6];
      KT_times(m, b, pAb, kp);
      for (int64_t i = 0; i < n; ++i) u[i] = x[s + i] - kp[i];
      V* w = uh + s;  // uh = D^-1 u = L^-T diag(dinv) L^-1 u
      for (int64_t i = 0; i < n; ++i) {
        const V* rec = dofs + kFacDof * (s + i);
        V t = u[i];
        for (int64_t k = 0; k < i; ++k) t -= rec[6 + k] * w[k];
        w[i] = t;
      }
      for (int64_t i = 0; i < n; ++i) w[i] *= dofs[kFacDof * (s + i) + 12];
      for (int64_t i = n - 1; i >= 0; --i)
        for (int64_t k = i + 1; k < n; ++k) w[i] -= dofs[kFacDof * (s + k) + 6 + i] * w[k];
      for (int64_t i = 0; i < n; ++i) {
        const V* y = dofs + kFacDof * (s + i);
        for (int c = 0; c < 6; ++c) pAb[c] += y[c] * u[i];
      }
    }
    const int64_t par = m.parent[b];
    if (par >= 0) sm::add_transform_force(fac + kFacBody * b, fac + kFacBody * b + 9, pAb, pA + 6 * par);
  }
  for (int64_t b = 0; b < nb; ++b) {  // sweep 3: qdd = uh - Y da', da = da' + K qdd
    const int64_t par = m.parent[b], n = m.nqj[b], s = m.q_start[b];
    V dap[6];
    if (par < 0) sm::zero6(dap);
    else sm::inv_transform_motion(fac + kFacBody * b, fac + kFacBody * b + 9, da + 6 * par, dap);
    if (n) {
      for (int64_t i = 0; i < n; ++i) {
        const V* y = dofs + kFacDof * (s + i);
        out[s + i] = uh[s + i] - (y[0] * dap[0] + y[1] * dap[1] + y[2] * dap[2] + y[3] * dap[3] + y[4] * dap[4] +
                                  y[5] * dap[5]);
      }
      V kq[6];
      K_times(m, b, out + s, kq);
      for (int i = 0; i < 6; ++i) da[6 * b + i] = dap[i] + kq[i];
    } else {
      sm::copy6(dap, da + 6 * b);
    }
  }
}

}  // namespace fd
}  // namespace tcm
