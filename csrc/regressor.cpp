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
// Registered as torch.ops.torch_cmtm.{joint_torque_regressor, external_wrench_regressor}; the Python
// wrappers (torch_cmtm/_cpp_regressor.py) flatten the batch and pass the flattened model.
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <torch/library.h>

#include <cstdint>
#include <cstring>
#include <vector>

#if defined(__linux__)
#include <sys/mman.h>
#endif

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
template <typename T>
inline void world_regressor(const T* R, const T* p, const T* Yb, T* W) {
  for (int k = 0; k < kParams; ++k) {
    T c[6];
    sm::transform_force(R, p, Yb + 6 * k, c);
    for (int s = 0; s < 6; ++s) W[s * kParams + k] = c[s];
  }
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

template <typename T, bool kWrench>
void regressor_kernel(const FlatModel<T>& m, int64_t N, const T* q, const T* qd, const T* qdd, const T* ba,
                      int64_t bas, T* out) {
  const int64_t nb = m.nb, nv = m.nv, ncol = nb * kParams;
  const std::vector<char> desc = subtree_table(nb, m.parent);
  std::vector<int64_t> dof_body(nv);
  for (int64_t b = 0; b < nb; ++b)
    for (int64_t j = 0; j < m.nqj[b]; ++j) dof_body[m.q_start[b] + j] = b;
  at::parallel_for(0, N, kGrain, [&](int64_t begin, int64_t end) {
    std::vector<T> buf(nb * 36 + nb * 6 * kParams + nv * 6);
    T *R = buf.data(), *p = R + 9 * nb, *Rr = p + 3 * nb, *pr = Rr + 9 * nb, *v = pr + 3 * nb, *a = v + 6 * nb;
    T *W = a + 6 * nb, *S = W + 6 * kParams * nb;
    for (int64_t n = begin; n < end; ++n) {
      forward_sample<T>(m, q + nv * n, qd + nv * n, qdd + nv * n, ba + bas * n, R, p, Rr, pr, v, a, nullptr,
                        nullptr, nullptr, nullptr);
      for (int64_t b = 0; b < nb; ++b) {
        T Yb[6 * kParams];
        body_regressor(v + 6 * b, a + 6 * b, Yb);
        world_regressor(R + 9 * b, p + 3 * b, Yb, W + 6 * kParams * b);
      }
      if (kWrench) {
        T* o = out + 6 * ncol * n;
        for (int s = 0; s < 6; ++s)
          for (int64_t b = 0; b < nb; ++b)
            std::memcpy(o + s * ncol + b * kParams, W + 6 * kParams * b + s * kParams, sizeof(T) * kParams);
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
        for (int64_t d = 0; d < nb; ++d) {
          T* od = orow + d * kParams;
          if (!row_desc[d]) {
            std::memset(od, 0, sizeof(T) * kParams);
            continue;
          }
          const T* Wd = W + 6 * kParams * d;
          T acc[kParams];
          for (int k = 0; k < kParams; ++k) acc[k] = Si[0] * Wd[k];
          for (int s = 1; s < 6; ++s)
            for (int k = 0; k < kParams; ++k) acc[k] += Si[s] * Wd[s * kParams + k];
          for (int k = 0; k < kParams; ++k) od[k] = acc[k];
        }
      }
    }
  });
}

template <bool kWrench>
at::Tensor run(const char* fn, const at::Tensor& ints, const at::Tensor& reals, const at::Tensor& q_,
               const at::Tensor& qd_, const at::Tensor& qdd_, const at::Tensor& base_acc_) {
  const StateInputs in = check_state_inputs(fn, ints, reals, q_, qd_, qdd_, base_acc_);
  const int64_t N = in.N, nv = in.nv, nb = ints.data_ptr<int64_t>()[0];
  at::Tensor out = at::empty({N, kWrench ? int64_t(6) : nv, nb * kParams}, in.q.options());
  advise_huge_pages(out.data_ptr(), out.nbytes());
  AT_DISPATCH_FLOATING_TYPES(in.q.scalar_type(), "torch_cmtm_regressor", [&] {
    const auto m = view_model<scalar_t>(ints, reals);
    auto P = [](const at::Tensor& t) { return t.data_ptr<scalar_t>(); };
    regressor_kernel<scalar_t, kWrench>(m, N, P(in.q), P(in.qd), P(in.qdd), P(in.ba), in.ba_stride, P(out));
  });
  return out;
}

at::Tensor joint_torque_regressor(const at::Tensor& ints, const at::Tensor& reals, const at::Tensor& q,
                                  const at::Tensor& qd, const at::Tensor& qdd, const at::Tensor& base_acc) {
  return run<false>("torch_cmtm.joint_torque_regressor", ints, reals, q, qd, qdd, base_acc);
}

at::Tensor external_wrench_regressor(const at::Tensor& ints, const at::Tensor& reals, const at::Tensor& q,
                                     const at::Tensor& qd, const at::Tensor& qdd, const at::Tensor& base_acc) {
  return run<true>("torch_cmtm.external_wrench_regressor", ints, reals, q, qd, qdd, base_acc);
}

}  // namespace
}  // namespace tcm

TORCH_LIBRARY_FRAGMENT(torch_cmtm, m) {
  m.def("joint_torque_regressor(Tensor ints, Tensor reals, Tensor q, Tensor qd, Tensor qdd, Tensor base_acc) "
        "-> Tensor");
  m.def("external_wrench_regressor(Tensor ints, Tensor reals, Tensor q, Tensor qd, Tensor qdd, "
        "Tensor base_acc) -> Tensor");
}

TORCH_LIBRARY_IMPL(torch_cmtm, CPU, m) {
  m.impl("joint_torque_regressor", &tcm::joint_torque_regressor);
  m.impl("external_wrench_regressor", &tcm::external_wrench_regressor);
}
