// Per-body steps of the CMTM recursions, shared by every algorithm file (forward.cpp, rnea.cpp,
// link_kinematics.cpp, crba.cpp and the derivative passes). They mirror torch_cmtm/algorithms/kinematics.py
// and dynamics.py operation by operation.
//
// Every step is a template on the lane type V (lanes.h): V = T runs one sample (the reference path), V a
// pack runs W samples at once; the model (FlatModel<S>) stays scalar. Joint-type dispatch lives here, one
// switch per helper (joint_transform, K_times, KT_times, coordinate_map): a new joint type adds one case
// to each.
#pragma once

#include "flat_model.h"
#include "lanes.h"
#include "small_matrix.h"

#include <cmath>
#include <limits>

namespace tcm {

// Rodrigues coefficients a = sin t / t, b = (1 - cos t) / t^2 of t2 = t^2 and, when c is given, the right
// Jacobian's c = (t - sin t) / t^3 (so3._angle_coeffs: Taylor series below small_angle_t2, lane-wise for
// packs).
template <typename V>
inline void rodrigues_coeffs(V t2, V& a, V& b, V* c) {
  using S = lanes::scalar_t<V>;
  const S small = sm::small_angle_t2<S>();
  auto series_c = [&] { return S(1) / S(6) - t2 / S(120) + t2 * t2 / S(5040); };
  if constexpr (!lanes::is_pack<V>()) {
    if (t2 < small) {
      a = S(1) - t2 / S(6) + t2 * t2 / S(120);
      b = S(0.5) - t2 / S(24) + t2 * t2 / S(720);
      if (c) *c = series_c();
    } else {
      const S t = std::sqrt(t2);
      S s, co;
      sm::sin_cos(t, &s, &co);
      a = s / t;
      b = (S(1) - co) / (t * t);
      if (c) *c = (t - s) / (t2 * t);
    }
  } else {
    const auto tiny = t2 < small;
    const V tt = tiny ? V{} + S(1) : t2;  // keeps the unused branch finite
    const V t = lanes::vsqrt(tt);
    V s, co;
    lanes::sin_cos(t, &s, &co);
    const V a_big = s / t, b_big = (S(1) - co) / (t * t);
    const V a_small = S(1) - t2 / S(6) + t2 * t2 / S(120), b_small = S(0.5) - t2 / S(24) + t2 * t2 / S(720);
    a = tiny ? a_small : a_big;
    b = tiny ? b_small : b_big;
    if (c) *c = tiny ? V{} + series_c() : (t - s) / (tt * t);
  }
}

template <typename V>
inline void rodrigues_ab(V t2, V& a, V& b) {
  rodrigues_coeffs(t2, a, b, static_cast<V*>(nullptr));
}

// Rodrigues R = E + a [r x] + b [r x]^2 (so3.exp, same branches); [r x]^2 = r r^T - t2 E.
template <typename V>
inline void so3_exp(const V* r, V* R) {
  using S = lanes::scalar_t<V>;
  const V t2 = r[0] * r[0] + r[1] * r[1] + r[2] * r[2];
  V a, b;
  rodrigues_ab(t2, a, b);
  const V x = r[0], y = r[1], z = r[2];
  R[0] = S(1) + b * (x * x - t2);
  R[1] = -a * z + b * (x * y);
  R[2] = a * y + b * (x * z);
  R[3] = a * z + b * (x * y);
  R[4] = S(1) + b * (y * y - t2);
  R[5] = -a * x + b * (y * z);
  R[6] = -a * y + b * (x * z);
  R[7] = a * x + b * (y * z);
  R[8] = S(1) + b * (z * z - t2);
}

// exp(q [u x]) for a unit axis u: E + sin q [u x] + (1 - cos q) [u x]^2 with [u x]^2 = u u^T - E.
// Equal to so3_exp(q u) (which it replaces for revolute joints) up to rounding.
template <typename S, typename V>
inline void so3_exp_axis(const S* u, V q, V* R) {
  V s, c;
  lanes::sin_cos(q, &s, &c);
  const V b = S(1) - c;
  const S x = u[0], y = u[1], z = u[2];
  const V bx = b * x, by = b * y, bz = b * z;
  R[0] = c + bx * x;
  R[1] = bx * y - s * z;
  R[2] = bx * z + s * y;
  R[3] = bx * y + s * z;
  R[4] = c + by * y;
  R[5] = by * z - s * x;
  R[6] = bx * z - s * y;
  R[7] = by * z + s * x;
  R[8] = c + bz * z;
}

// In-plane axes (u1, u2) of a planar joint with unit normal n (torch_cmtm.model.planar_basis):
// u1 = e_y x n normalised, or n x e_z when n is within ~25 degrees of +-e_y; u2 = n x u1. Model constants
// (scalars).
template <typename S>
inline void planar_basis(const S* n, S* u1, S* u2) {
  S a[3] = {n[2], S(0), -n[0]};
  S a2 = a[0] * a[0] + a[2] * a[2];
  if (a2 < S(0.19)) {
    a[0] = n[1]; a[1] = -n[0]; a[2] = S(0);
    a2 = a[0] * a[0] + a[1] * a[1];
  }
  const S inv = S(1) / std::sqrt(a2);
  for (int i = 0; i < 3; ++i) u1[i] = a[i] * inv;
  sm::cross(n, u1, u2);
}

// E = exp(q [axis x]) for a model axis: the closed form for a unit axis (the builder's), general
// Rodrigues otherwise.
template <typename S, typename V>
inline void exp_about_axis(const S* ax, V q, V* E) {
  const S n2 = sm::dot3(ax, ax);
  if (std::abs(n2 - S(1)) <= S(8) * std::numeric_limits<S>::epsilon()) {
    so3_exp_axis(ax, q, E);
  } else {
    V r[3] = {q * ax[0], q * ax[1], q * ax[2]};
    so3_exp(r, E);
  }
}

// Relative pose A(p0, R0) exp(K_b q_b) of body b in its parent (kinematics.joint_transform).
template <typename S, typename V>
inline void joint_transform(const FlatModel<S>& m, int64_t b, const V* qb, V* Rr, V* pr) {
  const S *R0 = m.R0(b), *p0 = m.p0(b), *ax = m.axis(b);
  switch (m.jtype[b]) {
    case REVOLUTE: {
      V E[9];
      exp_about_axis(ax, qb[0], E);
      sm::mm3(R0, E, Rr);
      sm::copy3(p0, pr);
      break;
    }
    case SPHERICAL: {
      V E[9];
      so3_exp(qb, E);
      sm::mm3(R0, E, Rr);
      sm::copy3(p0, pr);
      break;
    }
    case PRISMATIC: {
      S Ra[3];
      sm::mv3(R0, ax, Ra);
      sm::copy9(R0, Rr);
      for (int i = 0; i < 3; ++i) pr[i] = p0[i] + qb[0] * Ra[i];
      break;
    }
    case FREE: {
      V E[9], Rp[3];
      so3_exp(qb + 3, E);
      sm::mm3(R0, E, Rr);
      sm::mv3(R0, qb, Rp);
      for (int i = 0; i < 3; ++i) pr[i] = p0[i] + Rp[i];
      break;
    }
    case PLANAR: {  // p = x u1 + y u2, R = exp(theta n) in the joint frame
      S u1[3], u2[3];
      planar_basis(ax, u1, u2);
      V E[9], d[3], Rd[3];
      exp_about_axis(ax, qb[2], E);
      sm::mm3(R0, E, Rr);
      for (int i = 0; i < 3; ++i) d[i] = qb[0] * u1[i] + qb[1] * u2[i];
      sm::mv3(R0, d, Rd);
      for (int i = 0; i < 3; ++i) pr[i] = p0[i] + Rd[i];
      break;
    }
    default:
      sm::copy9(R0, Rr);
      sm::copy3(p0, pr);
  }
}

// o = K_b x for joint-space x (n_b) -> 6 (Eq. 22)
template <typename S, typename X, typename O>
inline void K_times(const FlatModel<S>& m, int64_t b, const X* x, O* o) {
  const S* ax = m.axis(b);
  switch (m.jtype[b]) {
    case REVOLUTE:
      o[0] = o[1] = o[2] = O{};
      o[3] = x[0] * ax[0]; o[4] = x[0] * ax[1]; o[5] = x[0] * ax[2];
      break;
    case PRISMATIC:
      o[0] = x[0] * ax[0]; o[1] = x[0] * ax[1]; o[2] = x[0] * ax[2];
      o[3] = o[4] = o[5] = O{};
      break;
    case SPHERICAL:
      o[0] = o[1] = o[2] = O{};
      o[3] = sm::lift<O>(x[0]); o[4] = sm::lift<O>(x[1]); o[5] = sm::lift<O>(x[2]);
      break;
    case FREE:
      sm::copy6(x, o);
      break;
    case PLANAR: {  // K = [u1 u2 0; 0 0 n]
      S u1[3], u2[3];
      planar_basis(ax, u1, u2);
      for (int i = 0; i < 3; ++i) {
        o[i] = sm::lift<O>(x[0] * u1[i] + x[1] * u2[i]);
        o[3 + i] = sm::lift<O>(x[2] * ax[i]);
      }
      break;
    }
    default:
      sm::zero6(o);
  }
}

// o (n_b) = K_b^T h: the joint torque of Eq. (36)
template <typename S, typename X, typename O>
inline void KT_times(const FlatModel<S>& m, int64_t b, const X* h, O* o) {
  const S* ax = m.axis(b);
  switch (m.jtype[b]) {
    case REVOLUTE: o[0] = sm::dot3(h + 3, ax); break;
    case PRISMATIC: o[0] = sm::dot3(h, ax); break;
    case SPHERICAL: sm::copy3(h + 3, o); break;
    case FREE: sm::copy6(h, o); break;
    case PLANAR: {
      S u1[3], u2[3];
      planar_basis(ax, u1, u2);
      o[0] = sm::dot3(h, u1);
      o[1] = sm::dot3(h, u2);
      o[2] = sm::dot3(h + 3, ax);
      break;
    }
    default: break;
  }
}

// The cotangent g (nv) of the local tangent dq -> the cotangent of the coordinates q, in place
// (autograd.tangent_to_coordinate_grad; nq = nv, rotation vectors). Spherical r: g_r = Jr(r)^T g =
// g + b r x g + c r x (r x g); free [p, r]: g_p = exp(r) g_lin = g + a r x g + b r x (r x g), g_r as
// spherical; planar [x, y, theta]: g_xy = R2(theta) g_lin.
template <typename S, typename V>
inline void coordinate_map(const FlatModel<S>& m, const V* q, V* g) {
  auto rot = [](const V* r, V k1, V k2, V* x) {  // x + k1 r x x + k2 r x (r x x), in place
    V u[3], w[3];
    sm::cross(r, x, u);
    sm::cross(r, u, w);
    for (int i = 0; i < 3; ++i) x[i] = x[i] + k1 * u[i] + k2 * w[i];
  };
  for (int64_t b = 0; b < m.nb; ++b) {
    const int64_t s = m.q_start[b];
    const int jt = int(m.jtype[b]);
    if (jt == SPHERICAL || jt == FREE) {
      const V* r = q + s + (jt == FREE ? 3 : 0);
      const V t2 = r[0] * r[0] + r[1] * r[1] + r[2] * r[2];
      V a, bb, c;
      rodrigues_coeffs(t2, a, bb, &c);
      if (jt == FREE) {
        rot(r, a, bb, g + s);
        rot(r, bb, c, g + s + 3);
      } else {
        rot(r, bb, c, g + s);
      }
    } else if (jt == PLANAR) {
      V sn, co;
      lanes::sin_cos(q[s + 2], &sn, &co);
      const V g0 = g[s], g1 = g[s + 1];
      g[s] = co * g0 - sn * g1;
      g[s + 1] = sn * g0 + co * g1;
    }
  }
}

// Body twist and acceleration from the parent's (the CMTM product X_p X_b^p of Eq. 10, structured):
//   vp = A_rel^-1 v_par, ap = A_rel^-1 a_par (a_par = base_acc and v_par = 0 for a root),
//   v = vp + K qd,  a = ap + K qdd + [vp .] (K qd).
// qd / qdd point at the body's slice (unused when nqj = 0).
template <typename S, typename V>
inline void body_motion(const FlatModel<S>& m, int64_t b, const V* Rr, const V* pr, const V* vpar,
                        const V* apar, const V* qd, const V* qdd, V* vp, V* ap, V* v, V* a) {
  if (vpar == nullptr) sm::zero6(vp); else sm::inv_transform_motion(Rr, pr, vpar, vp);
  sm::inv_transform_motion(Rr, pr, apar, ap);
  if (m.nqj[b]) {
    V vj[6], aj[6], c[6];
    K_times(m, b, qd, vj);
    K_times(m, b, qdd, aj);
    sm::cross_motion(vp, vj, c);
    for (int i = 0; i < 6; ++i) {
      v[i] = vp[i] + vj[i];
      a[i] = (ap[i] + aj[i]) + c[i];
    }
  } else {
    sm::copy6(vp, v);
    sm::copy6(ap, a);
  }
}

// Inertial force f = M dv - [v .]^T M v (Eq. 18)
template <typename S, typename V>
inline void body_force(const FlatModel<S>& m, int64_t b, const V* v, const V* a, V* f) {
  V Mv[6], Ma[6], c[6];
  const S* M = m.M(b);
  sm::mv_inertia(M, v, Mv);
  sm::mv_inertia(M, a, Ma);
  sm::cross_force_dual(v, Mv, c);
  for (int i = 0; i < 6; ++i) f[i] = Ma[i] - c[i];
}

// One sample (or one block of lanes) of the forward pass (kinematics.body_states, then
// dynamics.body_forces when fj is not null): relative poses Rr/pr, twists v, accelerations a, world poses
// when R/p are not null, the parent's motion seen in each body vp/ap when not null, inertial forces when f
// is not null (fj needs them: f may be null only if the caller does not want them kept). Arrays are
// nb x {9, 3, 6}. fext (nb x 6, may be null): external body-frame wrenches subtracted from the inertial
// forces, f = M dv - [v .]^T M v - fext (dynamics.inertial_forces).
template <typename S, typename V>
inline void forward_sample(const FlatModel<S>& m, const V* q, const V* qd, const V* qdd, const V* ba, V* R, V* p,
                           V* Rr, V* pr, V* v, V* a, V* vp, V* ap, V* f, V* fj, const V* fext = nullptr) {
  const int64_t nb = m.nb;
  for (int64_t b = 0; b < nb; ++b) {
    const int64_t s = m.q_start[b], par = m.parent[b];
    V *Rrb = Rr + 9 * b, *prb = pr + 3 * b;
    joint_transform(m, b, q + s, Rrb, prb);
    if (R != nullptr) {
      if (par < 0) {
        sm::copy9(Rrb, R + 9 * b);
        sm::copy3(prb, p + 3 * b);
      } else {
        V t[3];
        sm::mm3(R + 9 * par, Rrb, R + 9 * b);
        sm::mv3(R + 9 * par, prb, t);
        for (int i = 0; i < 3; ++i) p[3 * b + i] = p[3 * par + i] + t[i];
      }
    }
    V vpl[6], apl[6];  // the parent's motion seen in b, kept only when the caller asks (vp, ap not null)
    body_motion(m, b, Rrb, prb, par < 0 ? static_cast<const V*>(nullptr) : v + 6 * par,
                par < 0 ? ba : a + 6 * par, qd + s, qdd + s, vp ? vp + 6 * b : vpl, ap ? ap + 6 * b : apl,
                v + 6 * b, a + 6 * b);
    if (fj != nullptr) {  // Eq. (18) while the body's motion is in registers
      body_force(m, b, v + 6 * b, a + 6 * b, fj + 6 * b);
      if (fext != nullptr)
        for (int i = 0; i < 6; ++i) fj[6 * b + i] -= fext[6 * b + i];
      if (f != nullptr) sm::copy6(fj + 6 * b, f + 6 * b);
    }
  }
  if (fj == nullptr) return;
  for (int64_t b = nb - 1; b > 0; --b) {  // children before parents (dynamics.body_forces)
    const int64_t par = m.parent[b];
    if (par >= 0) sm::add_transform_force(Rr + 9 * b, pr + 3 * b, fj + 6 * b, fj + 6 * par);
  }
}

}  // namespace tcm
