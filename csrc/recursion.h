// Per-body steps of the CMTM recursions, shared by every algorithm file (forward.cpp, rnea.cpp,
// link_kinematics.cpp, crba.cpp and the later derivative passes). They mirror
// torch_cmtm/algorithms/kinematics.py and dynamics.py operation by operation.
#pragma once

#include "flat_model.h"
#include "small_matrix.h"

#include <cmath>
#include <limits>

namespace tcm {

// Relative pose A(p0, R0) exp(K_b q_b) of body b in its parent (kinematics.joint_transform).
template <typename T>
inline void joint_transform(const FlatModel<T>& m, int64_t b, const T* qb, T* Rr, T* pr) {
  const T *R0 = m.R0(b), *p0 = m.p0(b), *ax = m.axis(b);
  switch (m.jtype[b]) {
    case REVOLUTE: {
      T E[9];
      const T n2 = sm::dot3(ax, ax);
      if (std::abs(n2 - T(1)) <= T(8) * std::numeric_limits<T>::epsilon()) {  // unit axis (the builder's)
        sm::so3_exp_axis(ax, qb[0], E);
      } else {
        T r[3] = {qb[0] * ax[0], qb[0] * ax[1], qb[0] * ax[2]};
        sm::so3_exp(r, E);
      }
      sm::mm3(R0, E, Rr);
      sm::copy3(p0, pr);
      break;
    }
    case SPHERICAL: {
      T E[9];
      sm::so3_exp(qb, E);
      sm::mm3(R0, E, Rr);
      sm::copy3(p0, pr);
      break;
    }
    case PRISMATIC: {
      T Ra[3];
      sm::mv3(R0, ax, Ra);
      sm::copy9(R0, Rr);
      for (int i = 0; i < 3; ++i) pr[i] = p0[i] + qb[0] * Ra[i];
      break;
    }
    case FREE: {
      T E[9], Rp[3];
      sm::so3_exp(qb + 3, E);
      sm::mm3(R0, E, Rr);
      sm::mv3(R0, qb, Rp);
      for (int i = 0; i < 3; ++i) pr[i] = p0[i] + Rp[i];
      break;
    }
    default:
      sm::copy9(R0, Rr);
      sm::copy3(p0, pr);
  }
}

// o = K_b x for joint-space x (n_b) -> 6 (Eq. 22)
template <typename T>
inline void K_times(const FlatModel<T>& m, int64_t b, const T* x, T* o) {
  const T* ax = m.axis(b);
  switch (m.jtype[b]) {
    case REVOLUTE:
      o[0] = o[1] = o[2] = T(0);
      o[3] = x[0] * ax[0]; o[4] = x[0] * ax[1]; o[5] = x[0] * ax[2];
      break;
    case PRISMATIC:
      o[0] = x[0] * ax[0]; o[1] = x[0] * ax[1]; o[2] = x[0] * ax[2];
      o[3] = o[4] = o[5] = T(0);
      break;
    case SPHERICAL:
      o[0] = o[1] = o[2] = T(0);
      o[3] = x[0]; o[4] = x[1]; o[5] = x[2];
      break;
    case FREE:
      sm::copy6(x, o);
      break;
    default:
      sm::zero6(o);
  }
}

// o (n_b) = K_b^T h: the joint torque of Eq. (36)
template <typename T>
inline void KT_times(const FlatModel<T>& m, int64_t b, const T* h, T* o) {
  const T* ax = m.axis(b);
  switch (m.jtype[b]) {
    case REVOLUTE: o[0] = sm::dot3(h + 3, ax); break;
    case PRISMATIC: o[0] = sm::dot3(h, ax); break;
    case SPHERICAL: sm::copy3(h + 3, o); break;
    case FREE: sm::copy6(h, o); break;
    default: break;
  }
}

// Body twist and acceleration from the parent's (the CMTM product X_p X_b^p of Eq. 10, structured):
//   vp = A_rel^-1 v_par, ap = A_rel^-1 a_par (a_par = base_acc and v_par = 0 for a root),
//   v = vp + K qd,  a = ap + K qdd + [vp .] (K qd).
// qd / qdd point at the body's slice (unused when nqj = 0).
template <typename T>
inline void body_motion(const FlatModel<T>& m, int64_t b, const T* Rr, const T* pr, const T* vpar,
                        const T* apar, const T* qd, const T* qdd, T* vp, T* ap, T* v, T* a) {
  if (vpar == nullptr) sm::zero6(vp); else sm::inv_transform_motion(Rr, pr, vpar, vp);
  sm::inv_transform_motion(Rr, pr, apar, ap);
  if (m.nqj[b]) {
    T vj[6], aj[6], c[6];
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
template <typename T>
inline void body_force(const FlatModel<T>& m, int64_t b, const T* v, const T* a, T* f) {
  T Mv[6], Ma[6], c[6];
  const T* M = m.M(b);
  sm::mv_inertia(M, v, Mv);
  sm::mv_inertia(M, a, Ma);
  sm::cross_force_dual(v, Mv, c);
  for (int i = 0; i < 6; ++i) f[i] = Ma[i] - c[i];
}

// One sample of the forward pass (kinematics.body_states, then dynamics.body_forces when fj is not
// null): relative poses Rr/pr, twists v, accelerations a, the parent's motion vp/ap seen in each body,
// world poses when R/p are not null, vp/ap when not null, inertial forces when f is not null (fj needs them: f may be null
// only if the caller does not want them kept). Arrays are nb x {9, 3, 6} for this sample. fext (nb x 6,
// may be null): external body-frame wrenches subtracted from the inertial forces (f = M dv - [v .]^T M v - fext).
template <typename T>
inline void forward_sample(const FlatModel<T>& m, const T* q, const T* qd, const T* qdd, const T* ba, T* R, T* p,
                           T* Rr, T* pr, T* v, T* a, T* vp, T* ap, T* f, T* fj, const T* fext = nullptr) {
  const int64_t nb = m.nb;
  for (int64_t b = 0; b < nb; ++b) {
    const int64_t s = m.q_start[b], par = m.parent[b];
    T *Rrb = Rr + 9 * b, *prb = pr + 3 * b;
    joint_transform(m, b, q + s, Rrb, prb);
    if (R != nullptr) {
      if (par < 0) {
        sm::copy9(Rrb, R + 9 * b);
        sm::copy3(prb, p + 3 * b);
      } else {
        T t[3];
        sm::mm3(R + 9 * par, Rrb, R + 9 * b);
        sm::mv3(R + 9 * par, prb, t);
        for (int i = 0; i < 3; ++i) p[3 * b + i] = p[3 * par + i] + t[i];
      }
    }
    T vpl[6], apl[6];  // the parent's motion seen in b, kept only when the caller asks (vp, ap not null)
    body_motion(m, b, Rrb, prb, par < 0 ? static_cast<const T*>(nullptr) : v + 6 * par,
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
