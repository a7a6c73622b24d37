// Joint-torque and external-wrench regressors: the C++ twin of torch_cmtm/algorithms/regressor.py
// (whose docstring has the derivation). Per sample: the forward pass (recursion.h's forward_sample, with
// the base acceleration -g), every body's inertial-wrench regressor Yb(v, dv) of Eq. (18) moved to the
// world frame about the origin, W_b = A_b^{-T} Yb (6 x 10), and the world joint axes S_i = A_{b(i)} K_i;
// then
//   torque:  Y[i, d] = S_i^T W_d for d in the subtree of b(i), zero otherwise   (Eqs. 31, 36)
//   wrench:  Y_ex[:, d] = W_d                                                   (Eq. 39)
// Each output row is written once, contiguously (the output dominates the cost: Talos is 38 x 330 reals
// per state).
//
// regressor_vjp is the backward (regressor.regressor_vjp followed by the kinematics VJP, Eqs. 25-27): the
// cotangent of Y goes to cotangents of W and S, of the world poses and of (v, dv), then through the
// shared backward sweep of derivatives.h, each sample's forward states recomputed in a scratch buffer.
//
// Registered as torch.ops.torch_cmtm.{joint_torque_regressor, external_wrench_regressor, regressor_out,
// regressor_vjp};
// the Python wrappers (torch_cmtm/_cpp_regressor.py) flatten the batch and pass the flattened model.
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <torch/library.h>

#include <cstdint>
#include <cstring>
#include <tuple>
#include <vector>

#if defined(__linux__)
#include <sys/mman.h>
#endif

#include "derivatives.h"
#include "flat_model.h"
#include "recursion.h"
#include "small_matrix.h"

namespace tcm {
namespace {

constexpr int kParams = 10;  // [m, m c, I_xx, I_xy, I_yy, I_xz, I_yz, I_zz]

// Yb(v, dv) of regressor.body_regressor, stored column-major: column k at Y + 6 k.
//   rows 0-2: [a', [dw x] + [w x]^2, 0],  rows 3-5: [0, -[a' x], L(dw) + [w x] L(w)],  a' = dv_l + w x v_l
template <typename T>
inline void body_regressor(const T* v, const T* a, T* Y) {
  const T *vl = v, *w = v + 3, *dw = a + 3;
  T ap[3];
  sm::cross(w, vl, ap);
  for (int i = 0; i < 3; ++i) ap[i] += a[i];
  for (int i = 0; i < 6 * kParams; ++i) Y[i] = T(0);
  // column 0 (mass): [a'; 0]
  sm::copy3(ap, Y);
  // columns 1-3 (h = m c): top ([dw x] + [w x]^2) e_j = dw x e_j + w x (w x e_j); bottom -a' x e_j = e_j x a'
  for (int j = 0; j < 3; ++j) {
    T e[3] = {T(0), T(0), T(0)}, c[3], wc[3];
    e[j] = T(1);
    T* col = Y + 6 * (1 + j);
    sm::cross(dw, e, col);
    sm::cross(w, e, c);
    sm::cross(w, c, wc);
    for (int i = 0; i < 3; ++i) col[i] += wc[i];
    sm::cross(e, ap, col + 3);
  }
  // columns 4-9 (I): bottom L(dw) e_k + w x (L(w) e_k); L(x) e_k is the I x of the unit parameter k
  // k:   xx      xy            yy      xz            yz            zz
  //      [x0,0,0] [x1,x0,0]   [0,x1,0] [x2,0,x0]   [0,x2,x1]   [0,0,x2]
  auto Lcol = [](int k, const T* x, T* o) {
    o[0] = o[1] = o[2] = T(0);
    switch (k) {
      case 0: o[0] = x[0]; break;
      case 1: o[0] = x[1]; o[1] = x[0]; break;
      case 2: o[1] = x[1]; break;
      case 3: o[0] = x[2]; o[2] = x[0]; break;
      case 4: o[1] = x[2]; o[2] = x[1]; break;
      default: o[2] = x[2]; break;
    }
  };
  for (int k = 0; k < 6; ++k) {
    T ld[3], lw[3], c[3];
    Lcol(k, dw, ld);
    Lcol(k, w, lw);
    sm::cross(w, lw, c);
    T* col = Y + 6 * (4 + k) + 3;
    for (int i = 0; i < 3; ++i) col[i] = ld[i] + c[i];
  }
}

// W = A(p, R)^{-T} Yb column by column; Yb column-major, W row-major (6 rows of kParams) so that the
// row products S^T W below run along contiguous memory.
// kStride >= kParams is the row stride of W (the forward kernel pads rows to 12 for whole SIMD vectors).
// Yb's zero blocks are skipped: column 0 is [a'; 0] -> [R a'; p x R a'], columns 4-9 are [0; n] -> [0; R n].
template <typename T, int kStride = kParams>
inline void world_regressor(const T* R, const T* p, const T* Yb, T* W) {
  T c[6];
  sm::mv3(R, Yb, c);
  sm::cross(p, c, c + 3);
  for (int s = 0; s < 6; ++s) W[s * kStride] = c[s];
  for (int k = 1; k < 4; ++k) {
    sm::transform_force(R, p, Yb + 6 * k, c);
    for (int s = 0; s < 6; ++s) W[s * kStride + k] = c[s];
  }
  for (int k = 4; k < kParams; ++k) {
    sm::mv3(R, Yb + 6 * k + 3, c);
    for (int s = 0; s < 3; ++s) {
      W[s * kStride + k] = T(0);
      W[(s + 3) * kStride + k] = c[s];
    }
  }
  for (int k = kParams; k < kStride; ++k)
    for (int s = 0; s < 6; ++s) W[s * kStride + k] = T(0);
}

// Large outputs are written once, front to back: ask the kernel for transparent huge pages on them (an
// advisory hint on the tensor's own pages; one fault per 2 MiB instead of per 4 KiB roughly halves the
// time of a Talos batch, whose output is 100 kB per state). No effect where THP is off or unsupported.
inline void advise_huge_pages(void* ptr, size_t bytes) {
#if defined(__linux__) && defined(MADV_HUGEPAGE)
  constexpr uintptr_t kHuge = uintptr_t(2) << 20;
  if (bytes < 4 * kHuge) return;
  const uintptr_t p = reinterpret_cast<uintptr_t>(ptr);
  const uintptr_t s = (p + kHuge - 1) / kHuge * kHuge, e = (p + bytes) / kHuge * kHuge;
  if (e > s) (void)madvise(reinterpret_cast<void*>(s), e - s, MADV_HUGEPAGE);
#else
  (void)ptr;
  (void)bytes;
#endif
}

// Body-in-subtree table: desc[bi * nb + d] = 1 when d is in the subtree of bi (bi an ancestor-or-self of d).
inline std::vector<char> subtree_table(int64_t nb, const int64_t* parent) {
  std::vector<char> desc(nb * nb, 0);
  for (int64_t d = 0; d < nb; ++d)
    for (int64_t a = d; a >= 0; a = parent[a]) desc[a * nb + d] = 1;
  return desc;
}

constexpr int kPad = 12;  // padded row stride of W in the forward kernel

template <typename T, bool kWrench>
void regressor_kernel(const FlatModel<T>& m, int64_t N, const T* q, const T* qd, const T* qdd, const T* ba,
                      int64_t bas, T* out) {
  const int64_t nb = m.nb, nv = m.nv, ncol = nb * kParams;
  const std::vector<char> desc = subtree_table(nb, m.parent);
  std::vector<int64_t> dof_body(nv), lo(nv), hi(nv);
  std::vector<char> contiguous(nv);
  for (int64_t b = 0; b < nb; ++b)
    for (int64_t j = 0; j < m.nqj[b]; ++j) dof_body[m.q_start[b] + j] = b;
  for (int64_t i = 0; i < nv; ++i) {  // the subtree of dof i's body as a range [lo, hi) (depth-first order)
    const char* row = desc.data() + dof_body[i] * nb;
    lo[i] = dof_body[i];
    hi[i] = lo[i];
    while (hi[i] < nb && row[hi[i]]) ++hi[i];
    contiguous[i] = 1;
    for (int64_t d = hi[i]; d < nb; ++d) contiguous[i] &= !row[d];
  }
  at::parallel_for(0, N, kGrain, [&](int64_t begin, int64_t end) {
    std::vector<T> buf(nb * 36 + nb * 6 * kPad + nv * 6);
    T *R = buf.data(), *p = R + 9 * nb, *Rr = p + 3 * nb, *pr = Rr + 9 * nb, *v = pr + 3 * nb, *a = v + 6 * nb;
    T *W = a + 6 * nb, *S = W + 6 * kPad * nb;
    for (int64_t n = begin; n < end; ++n) {
      forward_sample<T, T>(m, q + nv * n, qd + nv * n, qdd + nv * n, ba + bas * n, R, p, Rr, pr, v, a, nullptr,
                        nullptr, nullptr, nullptr);
      for (int64_t b = 0; b < nb; ++b) {
        T Yb[6 * kParams];
        body_regressor(v + 6 * b, a + 6 * b, Yb);
        world_regressor<T, kPad>(R + 9 * b, p + 3 * b, Yb, W + 6 * kPad * b);
      }
      if (kWrench) {
        T* o = out + 6 * ncol * n;
        for (int s = 0; s < 6; ++s)
          for (int64_t b = 0; b < nb; ++b)
            std::memcpy(o + s * ncol + b * kParams, W + 6 * kPad * b + s * kPad, sizeof(T) * kParams);
        continue;
      }
      // world joint axes S_i = A_{b(i)} K_i e_j
      for (int64_t b = 0; b < nb; ++b) {
        for (int64_t j = 0; j < m.nqj[b]; ++j) {
          T e[6] = {T(0), T(0), T(0), T(0), T(0), T(0)}, k[6];
          e[j] = T(1);
          K_times(m, b, e, k);
          sm::transform_motion(R + 9 * b, p + 3 * b, k, S + 6 * (m.q_start[b] + j));
        }
      }
      T* o = out + nv * ncol * n;
      for (int64_t i = 0; i < nv; ++i) {
        const T* Si = S + 6 * i;
        const char* row_desc = desc.data() + dof_body[i] * nb;
        T* orow = o + i * ncol;
        auto block = [&](int64_t d) {  // Y[i, d] = S_i^T W_d, 12 lanes (whole vectors), 10 kept
          const T* Wd = W + 6 * kPad * d;
          T acc[kPad];
          for (int k = 0; k < kPad; ++k) acc[k] = Si[0] * Wd[k];
          for (int s = 1; s < 6; ++s)
            for (int k = 0; k < kPad; ++k) acc[k] += Si[s] * Wd[s * kPad + k];
          std::memcpy(orow + d * kParams, acc, sizeof(T) * kParams);
        };
        if (contiguous[i]) {
          std::memset(orow, 0, sizeof(T) * kParams * lo[i]);
          for (int64_t d = lo[i]; d < hi[i]; ++d) block(d);
          std::memset(orow + kParams * hi[i], 0, sizeof(T) * kParams * (nb - hi[i]));
          continue;
        }
        for (int64_t d = 0; d < nb; ++d) {
          if (row_desc[d]) block(d); else std::memset(orow + d * kParams, 0, sizeof(T) * kParams);
        }
      }
    }
  });
}

// ---- backward ------------------------------------------------------------------------------------------

// ax(M) with <M, [x x]> = x . ax(M) for a row-major 3 x 3 M
template <typename T>
inline void ax3(const T* M, T* o) {
  o[0] = M[7] - M[5];
  o[1] = M[2] - M[6];
  o[2] = M[3] - M[1];
}

// Cotangents of (v, dv) from a cotangent G (column-major 6 x 10, like Yb) of body_regressor
// (regressor._body_regressor_vjp).
template <typename T>
inline void body_regressor_vjp(const T* v, const T* a, const T* G, T* gv, T* ga) {
  const T *vl = v, *w = v + 3, *dw = a + 3;
  (void)dw;
  T ap[3];
  sm::cross(w, vl, ap);
  for (int i = 0; i < 3; ++i) ap[i] += a[i];
  // blocks: Gt (rows 0-2, cols 1-3), Gb (rows 3-5, cols 1-3), row-major 3 x 3
  T Gt[9], Gb[9];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) {
      Gt[3 * i + j] = G[6 * (1 + j) + i];
      Gb[3 * i + j] = G[6 * (1 + j) + 3 + i];
    }
  T axb[3], axt[3];
  ax3(Gb, axb);
  ax3(Gt, axt);
  T g_ap[3] = {G[0] - axb[0], G[1] - axb[1], G[2] - axb[2]};
  // GI: rows 3-5 of columns 4-9; Lt(GI) = (GI00 + GI11 + GI23, GI01 + GI12 + GI24, GI03 + GI14 + GI25)
  auto GI = [&](int r, int k) { return G[6 * (4 + k) + 3 + r]; };
  const T lt[3] = {GI(0, 0) + GI(1, 1) + GI(2, 3), GI(0, 1) + GI(1, 2) + GI(2, 4), GI(0, 3) + GI(1, 4) + GI(2, 5)};
  T g_dw[3] = {axt[0] + lt[0], axt[1] + lt[1], axt[2] + lt[2]};
  // -ax(Gt W + W Gt), W = [w x]
  T Wm[9] = {T(0), -w[2], w[1], w[2], T(0), -w[0], -w[1], w[0], T(0)}, P[9], t1[9], t2[9];
  sm::mm3(Gt, Wm, t1);
  sm::mm3(Wm, Gt, t2);
  for (int i = 0; i < 9; ++i) P[i] = t1[i] + t2[i];
  T g_w[3];
  ax3(P, g_w);
  for (int i = 0; i < 3; ++i) g_w[i] = -g_w[i];
  // + ax(GI L(w)^T) + Lt(W^T GI): column k of L(w) is Lcol(k, w); (W^T GI)_k = -(w x GI_k) = GI_k x w
  T Q[9] = {T(0), T(0), T(0), T(0), T(0), T(0), T(0), T(0), T(0)}, WG[18];
  for (int k = 0; k < 6; ++k) {
    T lw[3] = {T(0), T(0), T(0)}, gk[3] = {GI(0, k), GI(1, k), GI(2, k)}, c[3];
    switch (k) {
      case 0: lw[0] = w[0]; break;
      case 1: lw[0] = w[1]; lw[1] = w[0]; break;
      case 2: lw[1] = w[1]; break;
      case 3: lw[0] = w[2]; lw[2] = w[0]; break;
      case 4: lw[1] = w[2]; lw[2] = w[1]; break;
      default: lw[2] = w[2]; break;
    }
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) Q[3 * i + j] += gk[i] * lw[j];
    sm::cross(gk, w, c);
    for (int i = 0; i < 3; ++i) WG[6 * i + k] = c[i];
  }
  T axq[3];
  ax3(Q, axq);
  const T lt2[3] = {WG[0] + WG[7] + WG[15], WG[1] + WG[8] + WG[16], WG[3] + WG[10] + WG[17]};
  T c[3];
  sm::cross(vl, g_ap, c);
  for (int i = 0; i < 3; ++i) g_w[i] += axq[i] + lt2[i] + c[i];
  sm::cross(g_ap, w, gv);
  sm::copy3(g_w, gv + 3);
  sm::copy3(g_ap, ga);
  sm::copy3(g_dw, ga + 3);
}

template <typename T, bool kWrench>
void regressor_vjp_kernel(const FlatModel<T>& m, int64_t N, const T* q, const T* qd, const T* qdd, const T* ba,
                          int64_t bas, const T* G, T* gq, T* gqd, T* gqdd) {
  const int64_t nb = m.nb, nv = m.nv, ncol = nb * kParams, rows = kWrench ? 6 : nv;
  const std::vector<char> desc = subtree_table(nb, m.parent);
  std::vector<int64_t> dof_body(nv), dof_j(nv);
  for (int64_t b = 0; b < nb; ++b)
    for (int64_t j = 0; j < m.nqj[b]; ++j) {
      dof_body[m.q_start[b] + j] = b;
      dof_j[m.q_start[b] + j] = j;
    }
  at::parallel_for(0, N, kGrain, [&](int64_t begin, int64_t end) {
    // R p Rr pr (24) v a vp ap (24) | Yb W gW (180) | gR gp (12) ua uv uacc (18) per body; S gS (12) per dof
    std::vector<T> buf(nb * (48 + 180 + 30) + nv * 12);
    T *R = buf.data(), *p = R + 9 * nb, *Rr = p + 3 * nb, *pr = Rr + 9 * nb, *v = pr + 3 * nb, *a = v + 6 * nb;
    T *vp = a + 6 * nb, *ap = vp + 6 * nb, *Yb = ap + 6 * nb, *W = Yb + 60 * nb, *gW = W + 60 * nb;
    T *gR = gW + 60 * nb, *gp = gR + 9 * nb, *ua = gp + 3 * nb, *uv = ua + 6 * nb, *uacc = uv + 6 * nb;
    T *S = uacc + 6 * nb, *gS = S + 6 * nv;
    for (int64_t n = begin; n < end; ++n) {
      forward_sample<T, T>(m, q + nv * n, qd + nv * n, qdd + nv * n, ba + bas * n, R, p, Rr, pr, v, a, vp, ap, nullptr,
                        nullptr);
      for (int64_t b = 0; b < nb; ++b) {
        body_regressor(v + 6 * b, a + 6 * b, Yb + 60 * b);
        world_regressor(R + 9 * b, p + 3 * b, Yb + 60 * b, W + 60 * b);
      }
      const T* Gn = G + rows * ncol * n;
      if (kWrench) {
        for (int64_t b = 0; b < nb; ++b)
          for (int s = 0; s < 6; ++s)
            for (int k = 0; k < kParams; ++k) gW[60 * b + s * kParams + k] = Gn[s * ncol + b * kParams + k];
      } else {
        std::memset(gW, 0, sizeof(T) * 60 * nb);
        std::memset(gS, 0, sizeof(T) * 6 * nv);
        for (int64_t b = 0; b < nb; ++b)
          for (int64_t j = 0; j < m.nqj[b]; ++j) {
            T k6[6];
            der::K_col(m, b, int(j), k6);
            sm::transform_motion(R + 9 * b, p + 3 * b, k6, S + 6 * (m.q_start[b] + j));
          }
        for (int64_t i = 0; i < nv; ++i) {
          const T* Si = S + 6 * i;
          T* gSi = gS + 6 * i;
          const char* row_desc = desc.data() + dof_body[i] * nb;
          for (int64_t d = 0; d < nb; ++d) {
            if (!row_desc[d]) continue;
            const T *Gid = Gn + i * ncol + d * kParams, *Wd = W + 60 * d;
            T* gWd = gW + 60 * d;
            for (int s = 0; s < 6; ++s) {
              T acc = T(0);
              for (int k = 0; k < kParams; ++k) {
                gWd[s * kParams + k] += Si[s] * Gid[k];
                acc += Wd[s * kParams + k] * Gid[k];
              }
              gSi[s] += acc;
            }
          }
        }
      }
      // W = A^{-T} Yb: top u = R f, bottom p x u + R n (column k of Yb = [f; n])
      for (int64_t b = 0; b < nb; ++b) {
        const T *Rb = R + 9 * b, *pb = p + 3 * b, *Wb = W + 60 * b, *gWb = gW + 60 * b, *Ybb = Yb + 60 * b;
        T *gRb = gR + 9 * b, *gpb = gp + 3 * b;
        for (int i = 0; i < 9; ++i) gRb[i] = T(0);
        for (int i = 0; i < 3; ++i) gpb[i] = T(0);
        T gYb[60];
        for (int k = 0; k < kParams; ++k) {
          const T u[3] = {Wb[k], Wb[kParams + k], Wb[2 * kParams + k]};
          const T gt[3] = {gWb[k], gWb[kParams + k], gWb[2 * kParams + k]};
          const T gb[3] = {gWb[3 * kParams + k], gWb[4 * kParams + k], gWb[5 * kParams + k]};
          T gu[3], c[3];
          sm::cross(gb, pb, c);
          for (int i = 0; i < 3; ++i) gu[i] = gt[i] + c[i];
          sm::cross(u, gb, c);
          for (int i = 0; i < 3; ++i) gpb[i] += c[i];
          const T *f = Ybb + 6 * k, *nn = Ybb + 6 * k + 3;
          for (int i = 0; i < 3; ++i)
            for (int j = 0; j < 3; ++j) gRb[3 * i + j] += gu[i] * f[j] + gb[i] * nn[j];
          sm::mtv3(Rb, gu, gYb + 6 * k);
          sm::mtv3(Rb, gb, gYb + 6 * k + 3);
        }
        body_regressor_vjp(v + 6 * b, a + 6 * b, gYb, uv + 6 * b, uacc + 6 * b);
      }
      if (!kWrench) {  // S_i = [R k_l + p x (R k_a); R k_a]
        for (int64_t i = 0; i < nv; ++i) {
          const int64_t b = dof_body[i];
          const T *Rb = R + 9 * b, *pb = p + 3 * b, *gl = gS + 6 * i, *gan = gS + 6 * i + 3;
          T k6[6], Rka[3], g_rka[3], c[3];
          der::K_col(m, b, int(dof_j[i]), k6);
          sm::mv3(Rb, k6 + 3, Rka);
          sm::cross(gl, pb, c);
          for (int r = 0; r < 3; ++r) g_rka[r] = gan[r] + c[r];
          sm::cross(Rka, gl, c);
          for (int r = 0; r < 3; ++r) gp[3 * b + r] += c[r];
          for (int r = 0; r < 3; ++r)
            for (int cc = 0; cc < 3; ++cc) gR[9 * b + 3 * r + cc] += gl[r] * k6[cc] + g_rka[r] * k6[3 + cc];
        }
      }
      // the kinematics VJP (vjp.cpp's fk_vjp): u_alpha = [R^T g_p; 2 vex(R^T g_R)], then the shared sweep
      for (int64_t b = 0; b < nb; ++b) {
        const T *Rb = R + 9 * b, *Gr = gR + 9 * b;
        T X[9];
        for (int i = 0; i < 3; ++i)
          for (int j = 0; j < 3; ++j) X[3 * i + j] = Rb[i] * Gr[j] + Rb[3 + i] * Gr[3 + j] + Rb[6 + i] * Gr[6 + j];
        sm::mtv3(Rb, gp + 3 * b, ua + 6 * b);
        ua[6 * b + 3] = X[7] - X[5];
        ua[6 * b + 4] = X[2] - X[6];
        ua[6 * b + 5] = X[3] - X[1];
      }
      der::state_sweep<T, true>(m, Rr, pr, vp, ap, qd + nv * n, ua, uv, uacc, nullptr, gq + nv * n, gqd + nv * n,
                                gqdd + nv * n);
    }
  });
}

// The regressor of the states written into `out` (N, rows, nb * 10); `out` == nullptr: a fresh tensor.
template <bool kWrench>
at::Tensor run(const char* fn, const at::Tensor& ints, const at::Tensor& reals, const at::Tensor& q_,
               const at::Tensor& qd_, const at::Tensor& qdd_, const at::Tensor& base_acc_, int64_t nb_arg,
               const at::Tensor* out_ = nullptr) {
  const StateInputs in = check_state_inputs(fn, ints, reals, q_, qd_, qdd_, base_acc_);
  const int64_t N = in.N, nv = in.nv, nb = ints.data_ptr<int64_t>()[0];
  TORCH_CHECK(nb_arg == nb, fn, ": nb=", nb_arg, " but the packed model has ", nb, " bodies");
  const int64_t rows = kWrench ? int64_t(6) : nv;
  at::Tensor out;
  if (out_ != nullptr) {
    out = *out_;
    TORCH_CHECK_VALUE(out.device().is_cpu() && out.scalar_type() == reals.scalar_type() && out.is_contiguous(), fn,
                      ": out must be a contiguous CPU tensor of the model's dtype");
    TORCH_CHECK_VALUE(out.dim() == 3 && out.size(0) == N && out.size(1) == rows && out.size(2) == nb * kParams, fn,
                      ": out has shape ", out.sizes(), ", expected (", N, ", ", rows, ", ", nb * kParams, ")");
  } else {
    out = at::empty({N, rows, nb * kParams}, in.q.options());
    advise_huge_pages(out.data_ptr(), out.nbytes());
  }
  AT_DISPATCH_FLOATING_TYPES(in.q.scalar_type(), "torch_cmtm_regressor", [&] {
    const auto m = view_model<scalar_t>(ints, reals);
    auto P = [](const at::Tensor& t) { return t.data_ptr<scalar_t>(); };
    regressor_kernel<scalar_t, kWrench>(m, N, P(in.q), P(in.qd), P(in.qdd), P(in.ba), in.ba_stride, P(out));
  });
  return out;
}

// nb (the number of bodies, also in ints) is in the schema so that the fake implementation
// (torch_cmtm/_cpp_fake.py) knows the output's shape without reading the packed model.
at::Tensor joint_torque_regressor(const at::Tensor& ints, const at::Tensor& reals, const at::Tensor& q,
                                  const at::Tensor& qd, const at::Tensor& qdd, const at::Tensor& base_acc,
                                  int64_t nb) {
  return run<false>("torch_cmtm.joint_torque_regressor", ints, reals, q, qd, qdd, base_acc, nb);
}

at::Tensor external_wrench_regressor(const at::Tensor& ints, const at::Tensor& reals, const at::Tensor& q,
                                     const at::Tensor& qd, const at::Tensor& qdd, const at::Tensor& base_acc,
                                     int64_t nb) {
  return run<true>("torch_cmtm.external_wrench_regressor", ints, reals, q, qd, qdd, base_acc, nb);
}

// Into a caller's buffer (identification loops that evaluate batches of the same size repeatedly): the
// output is 100 kB per Talos state, and a fresh tensor's first touch (page faults, the kernel's zeroing)
// costs more than computing it.
void regressor_out(const at::Tensor& ints, const at::Tensor& reals, const at::Tensor& q, const at::Tensor& qd,
                   const at::Tensor& qdd, const at::Tensor& base_acc, int64_t nb, bool wrench, at::Tensor out) {
  if (wrench)
    run<true>("torch_cmtm.regressor_out", ints, reals, q, qd, qdd, base_acc, nb, &out);
  else
    run<false>("torch_cmtm.regressor_out", ints, reals, q, qd, qdd, base_acc, nb, &out);
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> regressor_vjp(const at::Tensor& ints, const at::Tensor& reals,
                                                           const at::Tensor& q_, const at::Tensor& qd_,
                                                           const at::Tensor& qdd_, const at::Tensor& base_acc_,
                                                           const at::Tensor& G_, bool wrench) {
  const char* fn = "torch_cmtm.regressor_vjp";
  const StateInputs in = check_state_inputs(fn, ints, reals, q_, qd_, qdd_, base_acc_);
  const int64_t N = in.N, nv = in.nv, nb = ints.data_ptr<int64_t>()[0];
  const int64_t rows = wrench ? int64_t(6) : nv;
  TORCH_CHECK(G_.device().is_cpu() && G_.scalar_type() == reals.scalar_type(), fn,
              ": G must be a CPU tensor of the model's dtype");
  TORCH_CHECK(G_.dim() == 3 && G_.size(0) == N && G_.size(1) == rows && G_.size(2) == nb * kParams, fn,
              ": G has shape ", G_.sizes(), ", expected (", N, ", ", rows, ", ", nb * kParams, ")");
  const at::Tensor G = G_.contiguous();
  at::Tensor gq = at::empty({N, nv}, in.q.options()), gqd = at::empty({N, nv}, in.q.options()),
             gqdd = at::empty({N, nv}, in.q.options());
  AT_DISPATCH_FLOATING_TYPES(in.q.scalar_type(), "torch_cmtm_regressor_vjp", [&] {
    const auto m = view_model<scalar_t>(ints, reals);
    auto P = [](const at::Tensor& t) { return t.data_ptr<scalar_t>(); };
    if (wrench)
      regressor_vjp_kernel<scalar_t, true>(m, N, P(in.q), P(in.qd), P(in.qdd), P(in.ba), in.ba_stride, P(G), P(gq),
                                           P(gqd), P(gqdd));
    else
      regressor_vjp_kernel<scalar_t, false>(m, N, P(in.q), P(in.qd), P(in.qdd), P(in.ba), in.ba_stride, P(G), P(gq),
                                            P(gqd), P(gqdd));
  });
  return {gq, gqd, gqdd};
}

}  // namespace
}  // namespace tcm

TORCH_LIBRARY_FRAGMENT(torch_cmtm, m) {
  m.def("joint_torque_regressor(Tensor ints, Tensor reals, Tensor q, Tensor qd, Tensor qdd, Tensor base_acc, "
        "int nb) -> Tensor");
  m.def("external_wrench_regressor(Tensor ints, Tensor reals, Tensor q, Tensor qd, Tensor qdd, "
        "Tensor base_acc, int nb) -> Tensor");
  m.def("regressor_out(Tensor ints, Tensor reals, Tensor q, Tensor qd, Tensor qdd, Tensor base_acc, int nb, "
        "bool wrench, Tensor(a!) out) -> ()");
  m.def("regressor_vjp(Tensor ints, Tensor reals, Tensor q, Tensor qd, Tensor qdd, Tensor base_acc, Tensor G, "
        "bool wrench) -> (Tensor, Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(torch_cmtm, CPU, m) {
  m.impl("joint_torque_regressor", &tcm::joint_torque_regressor);
  m.impl("external_wrench_regressor", &tcm::external_wrench_regressor);
  m.impl("regressor_out", &tcm::regressor_out);
  m.impl("regressor_vjp", &tcm::regressor_vjp);
}
