// Joint-space inertia matrix by the composite rigid body algorithm, in body frames:
//   M^_b = M_b + sum_{c in C(b)} A_c^{-T} M^_c A_c^{-1}   (the M block of Eq. 33's H^),
//   H_ij = K_i^T (A^{-T} ... A^{-T}) M^_{b(j)} K_j   for b(i) an ancestor-or-self of b(j), H symmetric.
// Same matrix as dynamics.mass_matrix_from (which works in world frames); equal to dtau/dqdd. W samples
// per step (lanes.h).
//
// Registered as torch.ops.torch_cmtm.mass_matrix (schema at the end).
#include <ATen/Dispatch.h>
#include <ATen/ops/empty.h>
#include <torch/library.h>

#include "lanes.h"
#include "recursion.h"

namespace tcm {

namespace {

constexpr int kScratch = 48;  // per body: Rr 9, pr 3, composite inertia 36

// Ic_par += A(p, R)^-T Ic A(p, R)^-1 for a symmetric 6x6 Ic: transform the columns of Ic, then the
// columns of the transpose of the result.
template <typename V>
inline void add_congruence(const V* R, const V* p, const V* Ic, V* Ip) {
  V Y[36], col[6], out[6];
  for (int c = 0; c < 6; ++c) {  // Y = A^-T Ic, stored row-major
    for (int i = 0; i < 6; ++i) col[i] = Ic[6 * i + c];
    sm::transform_force(R, p, col, out);
    for (int i = 0; i < 6; ++i) Y[6 * i + c] = out[i];
  }
  for (int c = 0; c < 6; ++c) {  // column c of A^-T Y^T is A^-T (row c of Y)
    sm::transform_force(R, p, Y + 6 * c, out);
    for (int i = 0; i < 6; ++i) Ip[6 * i + c] += out[i];
  }
}

template <typename T>
void crba_kernel(const FlatModel<T>& m, int64_t N, const T* q, T* H, lanes::Flag& bad) {
  const int64_t nb = m.nb, nv = m.nv;
  lanes::batch_for<T>(N, [&](auto tag, int64_t n0) {
    using V = typename decltype(tag)::type;
    V* s = lanes::scratch<V>(kScratch * nb + nv + nv * nv);
    V *qv = s + kScratch * nb, *Hn = qv + nv;
    bad |= lanes::load(q, nv, n0, nv, qv);
    for (int64_t i = 0; i < nv * nv; ++i) Hn[i] = V{};
    for (int64_t b = 0; b < nb; ++b) {
      V* sb = s + kScratch * b;
      joint_transform(m, b, qv + m.q_start[b], sb, sb + 9);
      const T* M = m.M(b);
      for (int i = 0; i < 36; ++i) sb[12 + i] = sm::lift<V>(M[i]);
    }
    for (int64_t b = nb - 1; b > 0; --b) {
      const int64_t par = m.parent[b];
      if (par >= 0) {
        const V* sb = s + kScratch * b;
        add_congruence(sb, sb + 9, sb + 12, s + kScratch * par + 12);
      }
    }
    for (int64_t b = 0; b < nb; ++b) {
      const int64_t nj = m.nqj[b], sj = m.q_start[b];
      if (!nj) continue;
      V F[6][6];  // F[k] = M^_b K_b e_k, carried up the tree as a force
      for (int64_t k = 0; k < nj; ++k) {
        T e[6] = {0, 0, 0, 0, 0, 0}, S[6];
        e[k] = T(1);
        K_times(m, b, e, S);
        sm::mv6(s + kScratch * b + 12, S, F[k]);
        V col[6];
        KT_times(m, b, F[k], col);
        for (int64_t i = 0; i < nj; ++i) Hn[(sj + i) * nv + sj + k] = col[i];
      }
      int64_t j = b;
      while (m.parent[j] >= 0) {
        const V* sjb = s + kScratch * j;
        for (int64_t k = 0; k < nj; ++k) {
          V t[6];
          sm::transform_force(sjb, sjb + 9, F[k], t);
          sm::copy6(t, F[k]);
        }
        j = m.parent[j];
        const int64_t ni = m.nqj[j], si = m.q_start[j];
        if (!ni) continue;
        for (int64_t k = 0; k < nj; ++k) {
          V col[6];
          KT_times(m, j, F[k], col);
          for (int64_t i = 0; i < ni; ++i) {
            Hn[(si + i) * nv + sj + k] = col[i];
            Hn[(sj + k) * nv + si + i] = col[i];
          }
        }
      }
    }
    lanes::store_lines(Hn, nv * nv, H, nv * nv, n0);
  });
}

at::Tensor mass_matrix(const at::Tensor& ints, const at::Tensor& reals, const at::Tensor& q_) {
  const char* fn = "torch_cmtm.mass_matrix";
  const int64_t N = check_q(ints, reals, q_, fn);
  const int64_t nv = q_.size(1);
  at::Tensor q = q_.contiguous();
  at::Tensor H = at::empty({N, nv, nv}, q.options());
  lanes::Flag bad;
  AT_DISPATCH_FLOATING_TYPES(q.scalar_type(), "torch_cmtm_mass_matrix", [&] {
    const auto m = view_model<scalar_t>(ints, reals);
    crba_kernel<scalar_t>(m, N, q.data_ptr<scalar_t>(), H.data_ptr<scalar_t>(), bad);
  });
  TORCH_CHECK_VALUE(!bad, fn, ": q contains non-finite values (NaN or inf)");
  return H;
}

}  // namespace
}  // namespace tcm

TORCH_LIBRARY_FRAGMENT(torch_cmtm, m) { m.def("mass_matrix(Tensor ints, Tensor reals, Tensor q) -> Tensor"); }

TORCH_LIBRARY_IMPL(torch_cmtm, CPU, m) { m.impl("mass_matrix", &tcm::mass_matrix); }
