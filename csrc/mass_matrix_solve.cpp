// alpha M^-1 B (and M^-1) for a batch of joint-space inertia matrices by their sparse LTDL factorisation
// (ltdl.h, the twin of torch_cmtm/algorithms/forward_dynamics.py::ltdl_factor / ltdl_solve), one sample
// at a time (the solves vectorise over the right-hand sides).
//
// Registered as torch.ops.torch_cmtm.mass_matrix_solve; the wrapper is
// torch_cmtm/_cpp_derivatives.py::mass_matrix_solve.
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/zeros.h>
#include <torch/library.h>

#include <cstring>
#include <mutex>
#include <tuple>
#include <vector>

#include "flat_model.h"
#include "lanes.h"
#include "ltdl.h"

namespace tcm {
namespace {

// One sample at a time: factor M, then X = alpha M^-1 [B_0 | ... | B_{c-1}] written to the c blocks of
// Xout (each nv x k) and, with_inverse, M^-1 to Minv. nonfinite is set when M or B holds NaN or inf.
template <typename T>
void solve_kernel(const FlatModel<T>& m, int64_t N, const T* M, int64_t Ms, const T* B, int64_t Bs, int64_t c,
                  int64_t k, bool with_inverse, const T* pivot_min, T alpha, T* Xout, T* Minv, bool* singular,
                  lanes::Flag& nonfinite) {
  const int64_t nv = m.nv, w = c * k;
  const std::vector<int64_t> lam = ltdl::dof_parents(m), vend = ltdl::dof_subtree_ends(m);
  std::mutex mu;
  at::parallel_for(0, N, 1, [&](int64_t begin, int64_t end) {
    std::vector<T> H(nv * nv), dinv(nv), X(nv * w), E(nv * nv);
    std::vector<uint8_t> bad(nv, 0);
    T acc = T(0);  // 0 while every input is finite
    for (int64_t n = begin; n < end; ++n) {
      for (int64_t i = 0; i < nv * nv; ++i) acc += (H[i] = M[n * Ms + i]) * T(0);
      ltdl::ltdl_factor(nv, lam.data(), H.data(), pivot_min, dinv.data(), bad.data());
      if (w > 0) {
        for (int64_t i = 0; i < nv; ++i)
          for (int64_t blk = 0; blk < c; ++blk)
            for (int64_t j = 0; j < k; ++j) acc += (X[i * w + blk * k + j] = B[n * Bs + (blk * nv + i) * k + j]) * T(0);
        ltdl::ltdl_solve(nv, w, w, lam.data(), vend.data(), H.data(), dinv.data(), alpha, X.data());
        for (int64_t i = 0; i < nv; ++i)
          for (int64_t blk = 0; blk < c; ++blk)
            std::memcpy(Xout + ((n * c + blk) * nv + i) * k, X.data() + i * w + blk * k, sizeof(T) * k);
      }
      if (with_inverse) {
        ltdl::ltdl_inverse<T>(nv, nv, lam.data(), vend.data(), H.data(), dinv.data(), Minv + n * nv * nv);
      }
    }
    nonfinite |= acc != acc;
    bool any = false;
    for (int64_t i = 0; i < nv; ++i) any = any || bad[i];
    if (any) {
      std::lock_guard<std::mutex> lock(mu);
      for (int64_t i = 0; i < nv; ++i) singular[i] = singular[i] || bad[i];
    }
  });
}

// A (N, *inner) tensor whose per-sample block is contiguous (the sample stride may be larger: views such
// as dtau[:, 2] of rnea_jacobians' output are accepted without a copy). Returns the sample stride.
int64_t sample_stride(const at::Tensor& x, const char* fn, const char* name, int64_t N,
                      std::initializer_list<int64_t> inner, const at::Tensor& reals) {
  std::vector<int64_t> want{N};
  want.insert(want.end(), inner.begin(), inner.end());
  TORCH_CHECK(x.device().is_cpu(), fn, ": ", name, " must be a CPU tensor");
  TORCH_CHECK(x.scalar_type() == reals.scalar_type(), fn, ": ", name, " has dtype ", x.scalar_type(),
              " but the model is ", reals.scalar_type());
  TORCH_CHECK(x.sizes().vec() == want, fn, ": ", name, " has shape ", x.sizes(), ", expected ",
              at::IntArrayRef(want));
  int64_t expect = 1;
  for (int64_t d = x.dim() - 1; d >= 1; --d) {
    TORCH_CHECK(x.size(d) == 1 || x.stride(d) == expect, fn, ": ", name,
                " must be contiguous within each sample (call .contiguous())");
    expect *= x.size(d);
  }
  return N > 1 ? x.stride(0) : expect;
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> mass_matrix_solve(const at::Tensor& ints, const at::Tensor& reals,
                                                                 const at::Tensor& M, const at::Tensor& B,
                                                                 const at::Tensor& pivot_min_, double alpha,
                                                                 bool with_inverse) {
  const char* fn = "torch_cmtm.mass_matrix_solve";
  check_flat_model(ints, reals);
  const int64_t nv = ints.data_ptr<int64_t>()[1];
  TORCH_CHECK(M.dim() == 3, fn, ": M must be (N, nv, nv), got ", M.sizes());
  TORCH_CHECK(B.dim() == 4, fn, ": B must be (N, c, nv, k), got ", B.sizes());
  const int64_t N = M.size(0), c = B.size(1), k = B.size(3);
  const int64_t Ms = sample_stride(M, fn, "M", N, {nv, nv}, reals);
  const int64_t Bs = sample_stride(B, fn, "B", N, {c, nv, k}, reals);
  TORCH_CHECK(pivot_min_.device().is_cpu() && pivot_min_.scalar_type() == reals.scalar_type() &&
                  pivot_min_.dim() == 1 && pivot_min_.size(0) == nv,
              fn, ": pivot_min must be a CPU tensor (nv,) of the model's dtype, got ", pivot_min_.sizes());
  const at::Tensor pivot_min = pivot_min_.contiguous();
  at::Tensor X = at::empty({N, c, nv, k}, M.options());
  at::Tensor Minv = with_inverse ? at::empty({N, nv, nv}, M.options()) : at::empty({0}, M.options());
  at::Tensor singular = at::zeros({nv}, M.options().dtype(at::kBool));
  lanes::Flag bad;
  AT_DISPATCH_FLOATING_TYPES(M.scalar_type(), "torch_cmtm_mass_matrix_solve", [&] {
    const auto m = view_model<scalar_t>(ints, reals);
    solve_kernel<scalar_t>(m, N, M.data_ptr<scalar_t>(), Ms, B.data_ptr<scalar_t>(), Bs, c, k, with_inverse,
                           pivot_min.data_ptr<scalar_t>(), static_cast<scalar_t>(alpha), X.data_ptr<scalar_t>(),
                           with_inverse ? Minv.data_ptr<scalar_t>() : nullptr, singular.data_ptr<bool>(), bad);
  });
  TORCH_CHECK_VALUE(!bad, fn, ": M or B contains non-finite values (NaN or inf)");
  return {X, Minv, singular};
}

}  // namespace
}  // namespace tcm

TORCH_LIBRARY_FRAGMENT(torch_cmtm, m) {
  m.def("mass_matrix_solve(Tensor ints, Tensor reals, Tensor M, Tensor B, Tensor pivot_min, float alpha, "
        "bool with_inverse) -> (Tensor, Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(torch_cmtm, CPU, m) { m.impl("mass_matrix_solve", &tcm::mass_matrix_solve); }
