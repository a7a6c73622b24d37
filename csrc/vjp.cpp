// O(n) vector-Jacobian products of the CMTM recursions (seed Eqs. 25-27, 32, 38, 41): the C++ twins of
// derivatives.fk_vjp and derivatives.dynamics_vjp. The kernels that recompute the forward pass (rnea_vjp,
// link_vjp) run W samples per step (lanes.h); those that take saved states, one sample per step.
//
// Registered as torch.ops.torch_cmtm.fk_vjp / torch.ops.torch_cmtm.dynamics_vjp (schemas below); the
// Python wrappers (torch_cmtm/_cpp_derivatives.py) flatten the batch and pass the flattened model.
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <torch/library.h>

#include <cmath>
#include <optional>
#include <tuple>
#include <vector>

#include "derivatives.h"
#include "lanes.h"
#include "recursion.h"

namespace tcm {
namespace {

// fk_vjp: the pose cotangent becomes one of the local tangent d alpha = [R^T dp; vex(R^T dR)]:
// u_alpha = [R^T g_p; 2 vex(R^T g_R)]; u_v = g_v, u_a = g_a; then the shared sweep.
template <typename T>
void fk_vjp_kernel(const FlatModel<T>& m, int64_t N, const T* R, const T* Rr, const T* pr, const T* vp,
                   const T* ap, const T* qd, const T* gR, const T* gp, const T* gv, const T* ga, T* gq, T* gqd,
                   T* gqdd) {
  const int64_t nb = m.nb, nv = m.nv;
  at::parallel_for(0, N, kGrain, [&](int64_t begin, int64_t end) {
    std::vector<T> scratch(18 * nb);
    T *ua = scratch.data(), *uv = ua + 6 * nb, *uacc = uv + 6 * nb;
    for (int64_t n = begin; n < end; ++n) {
      const T *Rn = R + 9 * nb * n, *gRn = gR + 9 * nb * n, *gpn = gp + 3 * nb * n;
      const T *gvn = gv + 6 * nb * n, *gan = ga + 6 * nb * n;
      for (int64_t b = 0; b < nb; ++b) {
        const T *Rb = Rn + 9 * b, *G = gRn + 9 * b;
        T X[9];  // R^T g_R
        for (int i = 0; i < 3; ++i)
          for (int j = 0; j < 3; ++j) X[3 * i + j] = Rb[i] * G[j] + Rb[3 + i] * G[3 + j] + Rb[6 + i] * G[6 + j];
        sm::mtv3(Rb, gpn + 3 * b, ua + 6 * b);
        ua[6 * b + 3] = X[7] - X[5];
        ua[6 * b + 4] = X[2] - X[6];
        ua[6 * b + 5] = X[3] - X[1];
        sm::copy6(gvn + 6 * b, uv + 6 * b);
        sm::copy6(gan + 6 * b, uacc + 6 * b);
      }
      const int64_t o6 = 6 * nb * n, o9 = 9 * nb * n, o3 = 3 * nb * n;
      der::state_sweep<T, true>(m, Rr + o9, pr + o3, vp + o6, ap + o6, qd + nv * n, ua, uv, uacc, nullptr,
                                gq + nv * n, gqd + nv * n, gqdd + nv * n);
    }
  });
}

// dynamics_vjp (derivatives.dynamics_vjp): the forward sweep of force cotangents
// lambda_b = K_b g_tau_b + B_b lambda_p (world: lambda = g_F), rows r_b = [0, -lambda^T D_b, lambda^T M_b]
// with D^T lambda = -[lambda ^.] (M v) + M [v .] lambda, the [f ^.] term K^T [B lambda_p .]^T f_b^{p(b)},
// then the shared sweep. One sample or one block of lanes (V); scratch holds 24 nb values.
template <typename S, typename V>
inline void dynamics_vjp_sample(const FlatModel<S>& m, const V* Rrn, const V* prn, const V* vn, const V* vpn,
                                const V* apn, const V* fjn, const V* qdn, const V* gtn, const V* gFn, V* scratch,
                                V* gq, V* gqd, V* gqdd) {
  const int64_t nb = m.nb;
  V *lam = scratch, *uv = lam + 6 * nb, *uacc = uv + 6 * nb, *extra = uacc + 6 * nb;
  for (int64_t b = 0; b < nb; ++b) {
    const int64_t par = m.parent[b];
    V lp[6], kg[6];
    sm::inv_transform_motion(Rrn + 9 * b, prn + 3 * b, par < 0 ? gFn : lam + 6 * par, lp);
    V* lb = lam + 6 * b;
    if (m.nqj[b] && gtn != nullptr) {
      K_times(m, b, gtn + m.q_start[b], kg);
      for (int i = 0; i < 6; ++i) lb[i] = lp[i] + kg[i];
    } else {
      sm::copy6(lp, lb);
    }
    // rows of H_b contracted with lambda_b (Eqs. 19-20), and the [f ^.] term of Eq. (32)
    const S* M = m.M(b);
    V Mv[6], vl[6], MvL[6], c[6];
    sm::mv6(M, vn + 6 * b, Mv);
    sm::mv6(M, lb, uacc + 6 * b);  // M symmetric: lambda^T M = (M lambda)^T
    sm::cross_motion(vn + 6 * b, lb, vl);
    sm::mv6(M, vl, MvL);
    sm::cross_force_dual(lb, Mv, c);
    for (int i = 0; i < 6; ++i) uv[6 * b + i] = c[i] - MvL[i];  // -D^T lambda
    sm::cross_force_dual(lp, fjn + 6 * b, extra + 6 * b);
  }
  der::state_sweep<V, false>(m, Rrn, prn, vpn, apn, qdn, static_cast<V*>(nullptr), uv, uacc, extra, gq, gqd, gqdd);
}

template <typename T>
void dynamics_vjp_kernel(const FlatModel<T>& m, int64_t N, const T* Rr, const T* pr, const T* v, const T* vp,
                         const T* ap, const T* fj, const T* qd, const T* gtau, const T* gF, int64_t gF_stride,
                         T* gq, T* gqd, T* gqdd) {
  const int64_t nb = m.nb, nv = m.nv;
  at::parallel_for(0, N, kGrain, [&](int64_t begin, int64_t end) {
    std::vector<T> scratch(24 * nb);
    const T zero6[6] = {T(0), T(0), T(0), T(0), T(0), T(0)};
    for (int64_t n = begin; n < end; ++n) {
      const int64_t o6 = 6 * nb * n, o9 = 9 * nb * n, o3 = 3 * nb * n;
      dynamics_vjp_sample(m, Rr + o9, pr + o3, v + o6, vp + o6, ap + o6, fj + o6, qd + nv * n,
                          gtau ? gtau + nv * n : nullptr, gF ? gF + gF_stride * n : zero6, scratch.data(),
                          gq + nv * n, gqd + nv * n, gqdd + nv * n);
    }
  });
}

// rnea_vjp: the same VJP, recomputing the forward states of each sample (W samples per step, lanes.h)
// into a per-thread scratch (checkpointing): the autograd Function then saves only (q, qd, qdd) and the
// forward is the fused rnea. With external wrenches fext (N, nb, 6) the joint forces include them (that
// is all the q-derivative needs), and glam (N, nb, 6), when not null, receives the force cotangents
// lambda (the cotangent of fext_b is -lambda_b: the caller negates). With coordinates, gq is the cotangent
// of the coordinates q (coordinate_map applied in the lanes) instead of the local tangent.
template <typename T>
void rnea_vjp_kernel(const FlatModel<T>& m, int64_t N, const T* q, const T* qd, const T* qdd, const T* ba,
                     int64_t ba_stride, const T* gtau, const T* gF, const T* fext, T* gq, T* gqd, T* gqdd, T* glam,
                     bool coordinates, lanes::Flag& bad) {
  const int64_t nb = m.nb, nv = m.nv;
  lanes::batch_for<T>(N, [&](auto tag, int64_t n0) {
    using V = typename decltype(tag)::type;
    V* buf = lanes::scratch<V>(66 * nb + 7 * nv + 12 + (fext ? 6 * nb : 0));
    V *Rr = buf, *pr = Rr + 9 * nb, *v = pr + 3 * nb, *a = v + 6 * nb, *vp = a + 6 * nb, *ap = vp + 6 * nb,
      *fj = ap + 6 * nb, *sc = fj + 6 * nb, *qv = sc + 24 * nb, *qdv = qv + nv, *qddv = qdv + nv, *gtv = qddv + nv,
      *oq = gtv + nv, *oqd = oq + nv, *oqdd = oqd + nv, *bav = oqdd + nv, *gFv = bav + 6, *fv = gFv + 6;
    bad |= lanes::load(q, nv, n0, nv, qv) | lanes::load(qd, nv, n0, nv, qdv) | lanes::load(qdd, nv, n0, nv, qddv);
    if (fext) bad |= lanes::load(fext, 6 * nb, n0, 6 * nb, fv);
    if (ba_stride) lanes::load(ba, ba_stride, n0, 6, bav); else sm::copy6(ba, bav);
    if (gtau) lanes::load(gtau, nv, n0, nv, gtv);
    if (gF) lanes::load(gF, 6, n0, 6, gFv); else sm::zero6(gFv);
    forward_sample(m, qv, qdv, qddv, bav, static_cast<V*>(nullptr), static_cast<V*>(nullptr), Rr, pr, v, a, vp, ap,
                   static_cast<V*>(nullptr), fj, fext ? static_cast<const V*>(fv) : nullptr);
    dynamics_vjp_sample(m, Rr, pr, v, vp, ap, fj, qdv, gtau ? gtv : static_cast<V*>(nullptr), gFv, sc, oq, oqd, oqdd);
    if (coordinates) coordinate_map(m, qv, oq);
    lanes::store(oq, nv, gq, nv, n0);
    lanes::store(oqd, nv, gqd, nv, n0);
    lanes::store(oqdd, nv, gqdd, nv, n0);
    if (glam != nullptr) lanes::store(sc, 6 * nb, glam, 6 * nb, n0);  // the scratch starts with lambda
  });
}

// link_vjp: VJP of link_kinematics (world poses R, p and link-frame v, a of every link; zero base
// acceleration) w.r.t. (dq tangent, qd, qdd), recomputing the forward pass per sample. Link l is the frame
// (R_l, p_l) of body b: R = R_b R_l, p = p_b + R_b p_l, v = B_l v_b, a = B_l a_b, so the body cotangents
// are g_Rb += g_R R_l^T + g_p p_l^T, g_pb += g_p, g_vb += B_l^T g_v, g_ab += B_l^T g_a; then fk_vjp's
// pose cotangent [R^T g_p; 2 vex(R^T g_R)] and the shared sweep.
template <typename T>
void link_vjp_kernel(const FlatModel<T>& m, int64_t N, const T* q, const T* qd, const T* qdd, const T* gR,
                     const T* gp, const T* gv, const T* ga, T* gq, T* gqd, T* gqdd, lanes::Flag& bad) {
  const int64_t nb = m.nb, nv = m.nv, nl = m.nl;
  lanes::batch_for<T>(N, [&](auto tag, int64_t n0) {
    using V = typename decltype(tag)::type;
    V* buf = lanes::scratch<V>(72 * nb + 6 * nv + 6 + 24 * nl);
    V *R = buf, *p = R + 9 * nb, *Rr = p + 3 * nb, *pr = Rr + 9 * nb, *v = pr + 3 * nb, *a = v + 6 * nb,
      *vp = a + 6 * nb, *ap = vp + 6 * nb, *ua = ap + 6 * nb, *uv = ua + 6 * nb, *uacc = uv + 6 * nb, *qv = uacc + 6 * nb,
      *qdv = qv + nv, *qddv = qdv + nv, *oq = qddv + nv, *oqd = oq + nv, *oqdd = oqd + nv, *ba = oqdd + nv,
      *gRv = ba + 6, *gpv = gRv + 9 * nl, *gvv = gpv + 3 * nl, *gav = gvv + 6 * nl;
    bad |= lanes::load(q, nv, n0, nv, qv) | lanes::load(qd, nv, n0, nv, qdv) | lanes::load(qdd, nv, n0, nv, qddv);
    lanes::load(gR, 9 * nl, n0, 9 * nl, gRv);
    lanes::load(gp, 3 * nl, n0, 3 * nl, gpv);
    lanes::load(gv, 6 * nl, n0, 6 * nl, gvv);
    lanes::load(ga, 6 * nl, n0, 6 * nl, gav);
    sm::zero6(ba);
    forward_sample(m, qv, qdv, qddv, ba, R, p, Rr, pr, v, a, vp, ap, static_cast<V*>(nullptr),
                   static_cast<V*>(nullptr));
    V Gb[9];  // body cotangents gathered from the links of each body: g_Rb here, g_pb, g_vb, g_ab below
    for (int64_t b = 0; b < nb; ++b) {
      sm::zero6(uv + 6 * b);
      sm::zero6(uacc + 6 * b);
      for (int i = 0; i < 9; ++i) Gb[i] = V{};
      V gpb[3] = {V{}, V{}, V{}};
      for (int64_t l = 0; l < nl; ++l) {
        if (m.link_body[l] != b) continue;
        const T *Rl = m.link_R(l), *pl = m.link_p(l);
        const V *gRl = gRv + 9 * l, *gpl = gpv + 3 * l;
        for (int i = 0; i < 3; ++i) {
          for (int j = 0; j < 3; ++j)  // g_R R_l^T + g_p p_l^T
            Gb[3 * i + j] += gRl[3 * i] * Rl[3 * j] + gRl[3 * i + 1] * Rl[3 * j + 1] + gRl[3 * i + 2] * Rl[3 * j + 2] +
                             gpl[i] * pl[j];
          gpb[i] += gpl[i];
        }
        V t[6];
        sm::transform_force(Rl, pl, gvv + 6 * l, t);
        for (int i = 0; i < 6; ++i) uv[6 * b + i] += t[i];
        sm::transform_force(Rl, pl, gav + 6 * l, t);
        for (int i = 0; i < 6; ++i) uacc[6 * b + i] += t[i];
      }
      const V* Rb = R + 9 * b;
      V X[9];  // R^T g_R
      for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) X[3 * i + j] = Rb[i] * Gb[j] + Rb[3 + i] * Gb[3 + j] + Rb[6 + i] * Gb[6 + j];
      sm::mtv3(Rb, gpb, ua + 6 * b);
      ua[6 * b + 3] = X[7] - X[5];
      ua[6 * b + 4] = X[2] - X[6];
      ua[6 * b + 5] = X[3] - X[1];
    }
    der::state_sweep<V, true>(m, Rr, pr, vp, ap, qdv, ua, uv, uacc, static_cast<V*>(nullptr), oq, oqd, oqdd);
    lanes::store(oq, nv, gq, nv, n0);
    lanes::store(oqd, nv, gqd, nv, n0);
    lanes::store(oqdd, nv, gqdd, nv, n0);
  });
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> link_vjp(const at::Tensor& ints, const at::Tensor& reals,
                                                        const at::Tensor& q_, const at::Tensor& qd_,
                                                        const at::Tensor& qdd_, const at::Tensor& gR,
                                                        const at::Tensor& gp, const at::Tensor& gv,
                                                        const at::Tensor& ga) {
  const char* fn = "torch_cmtm.link_vjp";
  const int64_t N = check_q(ints, reals, q_, fn);
  const int64_t nv = ints.data_ptr<int64_t>()[1], nl = ints.data_ptr<int64_t>()[2];
  at::Tensor q = q_.contiguous();
  at::Tensor qd = check_joint_input(qd_, fn, "qd", N, nv, reals);
  at::Tensor qdd = check_joint_input(qdd_, fn, "qdd", N, nv, reals);
  at::Tensor gR_ = der::check_state(gR, fn, "gR", N, nl, {3, 3}, reals);
  at::Tensor gp_ = der::check_state(gp, fn, "gp", N, nl, {3}, reals);
  at::Tensor gv_ = der::check_state(gv, fn, "gv", N, nl, {6}, reals);
  at::Tensor ga_ = der::check_state(ga, fn, "ga", N, nl, {6}, reals);
  at::Tensor gq = at::empty({N, nv}, qd.options()), gqd = at::empty({N, nv}, qd.options()),
             gqdd = at::empty({N, nv}, qd.options());
  lanes::Flag bad;
  AT_DISPATCH_FLOATING_TYPES(qd.scalar_type(), "torch_cmtm_link_vjp", [&] {
    const auto m = view_model<scalar_t>(ints, reals);
    auto P = [](const at::Tensor& t) { return t.data_ptr<scalar_t>(); };
    link_vjp_kernel<scalar_t>(m, N, P(q), P(qd), P(qdd), P(gR_), P(gp_), P(gv_), P(ga_), P(gq), P(gqd), P(gqdd), bad);
  });
  TORCH_CHECK_VALUE(!bad, fn, ": q, qd or qdd contains non-finite values (NaN or inf)");
  return {gq, gqd, gqdd};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> rnea_vjp(
    const at::Tensor& ints, const at::Tensor& reals, const at::Tensor& q_, const at::Tensor& qd_,
    const at::Tensor& qdd_, const at::Tensor& base_acc_, const std::optional<at::Tensor>& g_tau,
    const std::optional<at::Tensor>& g_F, const std::optional<at::Tensor>& f_ext_, bool coordinates) {
  const char* fn = "torch_cmtm.rnea_vjp";
  const StateInputs in = check_state_inputs(fn, ints, reals, q_, qd_, qdd_, base_acc_);
  const int64_t N = in.N, nv = in.nv, bas = in.ba_stride;
  const at::Tensor &q = in.q, &qd = in.qd, &qdd = in.qdd, &ba = in.ba;
  at::Tensor gt, gF;
  if (g_tau.has_value()) gt = check_joint_input(*g_tau, fn, "g_tau", N, nv, reals);
  if (g_F.has_value()) gF = check_joint_input(*g_F, fn, "g_F", N, 6, reals);
  const at::Tensor fext = check_f_ext(f_ext_, fn, N, ints, reals);
  const int64_t nb = ints.data_ptr<int64_t>()[0];
  at::Tensor gq = at::empty({N, nv}, qd.options()), gqd = at::empty({N, nv}, qd.options()),
             gqdd = at::empty({N, nv}, qd.options());
  // lambda only when external wrenches are given (their cotangent); else an empty tensor
  at::Tensor glam = fext.defined() ? at::empty({N, nb, 6}, qd.options()) : at::empty({0}, qd.options());
  lanes::Flag bad;
  AT_DISPATCH_FLOATING_TYPES(qd.scalar_type(), "torch_cmtm_rnea_vjp", [&] {
    const auto m = view_model<scalar_t>(ints, reals);
    auto P = [](const at::Tensor& t) { return t.data_ptr<scalar_t>(); };
    rnea_vjp_kernel<scalar_t>(m, N, P(q), P(qd), P(qdd), P(ba), bas, gt.defined() ? P(gt) : nullptr,
                              gF.defined() ? P(gF) : nullptr, fext.defined() ? P(fext) : nullptr, P(gq), P(gqd),
                              P(gqdd), fext.defined() ? P(glam) : nullptr, coordinates, bad);
  });
  TORCH_CHECK_VALUE(!bad, fn, ": q, qd, qdd or f_ext contains non-finite values (NaN or inf)");
  return {gq, gqd, gqdd, glam};
}

// Cotangent of the local tangent -> cotangent of the coordinates (recursion.h::coordinate_map), W samples
// at a time.
template <typename T>
void coordinate_grad_kernel(const FlatModel<T>& m, int64_t N, const T* q, const T* g, T* out) {
  const int64_t nv = m.nv;
  lanes::batch_for<T>(N, [&](auto tag, int64_t n0) {
    using V = typename decltype(tag)::type;
    V* buf = lanes::scratch<V>(2 * nv);
    V *qv = buf, *gv = buf + nv;
    lanes::load(q, nv, n0, nv, qv);
    lanes::load(g, nv, n0, nv, gv);
    coordinate_map(m, qv, gv);
    lanes::store(gv, nv, out, nv, n0);
  });
}

at::Tensor coordinate_grad(const at::Tensor& ints, const at::Tensor& reals, const at::Tensor& q_,
                           const at::Tensor& g_) {
  const char* fn = "torch_cmtm.coordinate_grad";
  const int64_t N = check_q(ints, reals, q_, fn);
  const int64_t nv = ints.data_ptr<int64_t>()[1];
  at::Tensor q = q_.contiguous();
  at::Tensor g = check_joint_input(g_, fn, "g", N, nv, reals);
  at::Tensor out = at::empty({N, nv}, g.options());
  AT_DISPATCH_FLOATING_TYPES(g.scalar_type(), "torch_cmtm_coordinate_grad", [&] {
    const auto m = view_model<scalar_t>(ints, reals);
    coordinate_grad_kernel<scalar_t>(m, N, q.data_ptr<scalar_t>(), g.data_ptr<scalar_t>(), out.data_ptr<scalar_t>());
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> fk_vjp(const at::Tensor& ints, const at::Tensor& reals,
                                                      const at::Tensor& R, const at::Tensor& Rr,
                                                      const at::Tensor& pr, const at::Tensor& vp,
                                                      const at::Tensor& ap, const at::Tensor& qd_,
                                                      const at::Tensor& gR, const at::Tensor& gp,
                                                      const at::Tensor& gv, const at::Tensor& ga) {
  const char* fn = "torch_cmtm.fk_vjp";
  const int64_t N = der::check_qd(ints, reals, qd_, fn);
  const int64_t nb = ints.data_ptr<int64_t>()[0], nv = ints.data_ptr<int64_t>()[1];
  at::Tensor qd = check_joint_input(qd_, fn, "qd", N, nv, reals);
  at::Tensor R_ = der::check_state(R, fn, "R", N, nb, {3, 3}, reals);
  at::Tensor Rr_ = der::check_state(Rr, fn, "Rr", N, nb, {3, 3}, reals);
  at::Tensor pr_ = der::check_state(pr, fn, "pr", N, nb, {3}, reals);
  at::Tensor vp_ = der::check_state(vp, fn, "vp", N, nb, {6}, reals);
  at::Tensor ap_ = der::check_state(ap, fn, "ap", N, nb, {6}, reals);
  at::Tensor gR_ = der::check_state(gR, fn, "gR", N, nb, {3, 3}, reals);
  at::Tensor gp_ = der::check_state(gp, fn, "gp", N, nb, {3}, reals);
  at::Tensor gv_ = der::check_state(gv, fn, "gv", N, nb, {6}, reals);
  at::Tensor ga_ = der::check_state(ga, fn, "ga", N, nb, {6}, reals);
  at::Tensor gq = at::empty({N, nv}, qd.options()), gqd = at::empty({N, nv}, qd.options()),
             gqdd = at::empty({N, nv}, qd.options());
  AT_DISPATCH_FLOATING_TYPES(qd.scalar_type(), "torch_cmtm_fk_vjp", [&] {
    const auto m = view_model<scalar_t>(ints, reals);
    auto P = [](const at::Tensor& t) { return t.data_ptr<scalar_t>(); };
    fk_vjp_kernel<scalar_t>(m, N, P(R_), P(Rr_), P(pr_), P(vp_), P(ap_), P(qd), P(gR_), P(gp_), P(gv_), P(ga_),
                            P(gq), P(gqd), P(gqdd));
  });
  return {gq, gqd, gqdd};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> dynamics_vjp(
    const at::Tensor& ints, const at::Tensor& reals, const at::Tensor& Rr, const at::Tensor& pr,
    const at::Tensor& v, const at::Tensor& vp, const at::Tensor& ap, const at::Tensor& fj, const at::Tensor& qd_,
    const std::optional<at::Tensor>& g_tau, const std::optional<at::Tensor>& g_F) {
  const char* fn = "torch_cmtm.dynamics_vjp";
  const int64_t N = der::check_qd(ints, reals, qd_, fn);
  const int64_t nb = ints.data_ptr<int64_t>()[0], nv = ints.data_ptr<int64_t>()[1];
  at::Tensor qd = check_joint_input(qd_, fn, "qd", N, nv, reals);
  at::Tensor Rr_ = der::check_state(Rr, fn, "Rr", N, nb, {3, 3}, reals);
  at::Tensor pr_ = der::check_state(pr, fn, "pr", N, nb, {3}, reals);
  at::Tensor v_ = der::check_state(v, fn, "v", N, nb, {6}, reals);
  at::Tensor vp_ = der::check_state(vp, fn, "vp", N, nb, {6}, reals);
  at::Tensor ap_ = der::check_state(ap, fn, "ap", N, nb, {6}, reals);
  at::Tensor fj_ = der::check_state(fj, fn, "fj", N, nb, {6}, reals);
  at::Tensor gt, gF;
  if (g_tau.has_value()) gt = check_joint_input(*g_tau, fn, "g_tau", N, nv, reals);
  if (g_F.has_value()) gF = check_joint_input(*g_F, fn, "g_F", N, 6, reals);
  at::Tensor gq = at::empty({N, nv}, qd.options()), gqd = at::empty({N, nv}, qd.options()),
             gqdd = at::empty({N, nv}, qd.options());
  AT_DISPATCH_FLOATING_TYPES(qd.scalar_type(), "torch_cmtm_dynamics_vjp", [&] {
    const auto m = view_model<scalar_t>(ints, reals);
    auto P = [](const at::Tensor& t) { return t.data_ptr<scalar_t>(); };
    dynamics_vjp_kernel<scalar_t>(m, N, P(Rr_), P(pr_), P(v_), P(vp_), P(ap_), P(fj_), P(qd),
                                  gt.defined() ? P(gt) : nullptr, gF.defined() ? P(gF) : nullptr, 6, P(gq),
                                  P(gqd), P(gqdd));
  });
  return {gq, gqd, gqdd};
}

}  // namespace
}  // namespace tcm

TORCH_LIBRARY_FRAGMENT(torch_cmtm, m) {
  m.def("fk_vjp(Tensor ints, Tensor reals, Tensor R, Tensor Rr, Tensor pr, Tensor vp, Tensor ap, Tensor qd, "
        "Tensor gR, Tensor gp, Tensor gv, Tensor ga) -> (Tensor, Tensor, Tensor)");
  m.def("dynamics_vjp(Tensor ints, Tensor reals, Tensor Rr, Tensor pr, Tensor v, Tensor vp, Tensor ap, "
        "Tensor fj, Tensor qd, Tensor? g_tau, Tensor? g_F) -> (Tensor, Tensor, Tensor)");
  m.def("coordinate_grad(Tensor ints, Tensor reals, Tensor q, Tensor g) -> Tensor");
  m.def("rnea_vjp(Tensor ints, Tensor reals, Tensor q, Tensor qd, Tensor qdd, Tensor base_acc, Tensor? g_tau, "
        "Tensor? g_F, Tensor? f_ext=None, bool coordinates=False) -> (Tensor, Tensor, Tensor, Tensor)");
  m.def("link_vjp(Tensor ints, Tensor reals, Tensor q, Tensor qd, Tensor qdd, Tensor gR, Tensor gp, Tensor gv, "
        "Tensor ga) -> (Tensor, Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(torch_cmtm, CPU, m) {
  m.impl("fk_vjp", &tcm::fk_vjp);
  m.impl("dynamics_vjp", &tcm::dynamics_vjp);
  m.impl("rnea_vjp", &tcm::rnea_vjp);
  m.impl("link_vjp", &tcm::link_vjp);
  m.impl("coordinate_grad", &tcm::coordinate_grad);
}
