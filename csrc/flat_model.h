// Flattened robot model for the C++ kernels of torch_cmtm.
//
// The Python side (torch_cmtm/_cpp.py::packed) packs a torch_cmtm.Model once into two contiguous
// 1-D tensors, cached on the model as ``model._cpp`` (the only packing; every kernel takes it):
//
//   ints  (int64):  [nb, nv, nl, parent[nb], jtype[nb], q_start[nb], nqj[nb], link_body[nl]]
//   reals (model dtype): per body  R0 (3x3 row-major) | p0 (3) | axis (3) | M (6x6 row-major, Eq. 16)
//                        (axis: the unit joint axis; a planar joint's plane normal n)
//                        then per link  link_R (3x3) | link_p (3)
//
// Bodies are in depth-first order (parent[b] < b), exactly as in torch_cmtm.model.Model. The relative
// pose of body b in its parent is ``A(p0, R0) exp(K_b q_b)`` (Eq. 22's K_b: joint axes in the body frame).
//
// check_flat_model() validates every index before any kernel does pointer arithmetic with it.
#pragma once

#include <ATen/core/Tensor.h>
#include <c10/util/Exception.h>

#include <cstdint>
#include <optional>

namespace tcm {

// torch_cmtm.model's joint types. Adding one: joint_nq below, joint_transform / K_times / KT_times in
// recursion.h and coordinate_grad_kernel in vjp.cpp (the only per-type switches of the kernels).
enum JointType : int64_t { FIXED = 0, REVOLUTE = 1, PRISMATIC = 2, SPHERICAL = 3, FREE = 4, PLANAR = 5 };
constexpr int64_t kLastJointType = PLANAR;

constexpr int64_t kHeader = 3;       // nb, nv, nl
constexpr int64_t kBodyReals = 51;   // R0 9 + p0 3 + axis 3 + M 36
constexpr int64_t kLinkReals = 12;   // R 9 + p 3

inline int64_t joint_nq(int64_t t) {
  switch (t) {
    case REVOLUTE: case PRISMATIC: return 1;
    case SPHERICAL: case PLANAR: return 3;
    case FREE: return 6;
    default: return 0;
  }
}

// Read-only view of a validated flat model; T is the scalar type of the reals.
template <typename T>
struct FlatModel {
  int64_t nb = 0, nv = 0, nl = 0;
  const int64_t* parent = nullptr;
  const int64_t* jtype = nullptr;
  const int64_t* q_start = nullptr;
  const int64_t* nqj = nullptr;
  const int64_t* link_body = nullptr;
  const T* reals = nullptr;

  const T* R0(int64_t b) const { return reals + b * kBodyReals; }
  const T* p0(int64_t b) const { return reals + b * kBodyReals + 9; }
  const T* axis(int64_t b) const { return reals + b * kBodyReals + 12; }
  const T* M(int64_t b) const { return reals + b * kBodyReals + 15; }
  const T* link_R(int64_t l) const { return reals + nb * kBodyReals + l * kLinkReals; }
  const T* link_p(int64_t l) const { return reals + nb * kBodyReals + l * kLinkReals + 9; }
};

// Validates the packed model (layout, tree order, joint types, dof ranges). Throws c10::Error
// (a Python RuntimeError) naming what is wrong.
inline void check_flat_model(const at::Tensor& ints, const at::Tensor& reals) {
  TORCH_CHECK(ints.device().is_cpu() && reals.device().is_cpu(),
              "torch_cmtm._C: the flattened model must be on the CPU");
  TORCH_CHECK(ints.scalar_type() == at::kLong, "torch_cmtm._C: model ints must be int64, got ",
              ints.scalar_type());
  TORCH_CHECK(ints.dim() == 1 && ints.is_contiguous() && ints.numel() >= kHeader,
              "torch_cmtm._C: model ints must be a contiguous 1-D tensor with a 3-entry header");
  TORCH_CHECK(reals.scalar_type() == at::kFloat || reals.scalar_type() == at::kDouble,
              "torch_cmtm._C: model reals must be float32 or float64, got ", reals.scalar_type());
  TORCH_CHECK(reals.dim() == 1 && reals.is_contiguous(),
              "torch_cmtm._C: model reals must be a contiguous 1-D tensor");
  const int64_t* I = ints.data_ptr<int64_t>();
  const int64_t nb = I[0], nv = I[1], nl = I[2];
  TORCH_CHECK(nb >= 1 && nv >= 0 && nl >= 0, "torch_cmtm._C: bad model header (nb=", nb, ", nv=", nv,
              ", nl=", nl, ")");
  TORCH_CHECK(ints.numel() == kHeader + 4 * nb + nl, "torch_cmtm._C: model ints have ", ints.numel(),
              " entries, expected ", kHeader + 4 * nb + nl, " for nb=", nb, ", nl=", nl);
  TORCH_CHECK(reals.numel() == nb * kBodyReals + nl * kLinkReals, "torch_cmtm._C: model reals have ",
              reals.numel(), " entries, expected ", nb * kBodyReals + nl * kLinkReals);
  const int64_t *parent = I + kHeader, *jtype = parent + nb, *q_start = jtype + nb, *nqj = q_start + nb,
                *link_body = nqj + nb;
  int64_t dof = 0;
  for (int64_t b = 0; b < nb; ++b) {
    TORCH_CHECK(parent[b] >= -1 && parent[b] < b, "torch_cmtm._C: body ", b, " has parent ", parent[b],
                " (bodies must be in depth-first order, parent < child)");
    TORCH_CHECK(jtype[b] >= FIXED && jtype[b] <= kLastJointType, "torch_cmtm._C: body ", b, " has unknown joint type ",
                jtype[b]);
    TORCH_CHECK(nqj[b] == joint_nq(jtype[b]), "torch_cmtm._C: body ", b, " has nqj=", nqj[b],
                " but joint type ", jtype[b], " needs ", joint_nq(jtype[b]));
    TORCH_CHECK(q_start[b] == dof, "torch_cmtm._C: body ", b, " has q_start=", q_start[b], ", expected ", dof);
    dof += nqj[b];
  }
  TORCH_CHECK(dof == nv, "torch_cmtm._C: joints have ", dof, " dofs but the header says nv=", nv);
  for (int64_t l = 0; l < nl; ++l)
    TORCH_CHECK(link_body[l] >= 0 && link_body[l] < nb, "torch_cmtm._C: link ", l, " names body ",
                link_body[l], " (nb=", nb, ")");
}

template <typename T>
inline FlatModel<T> view_model(const at::Tensor& ints, const at::Tensor& reals) {
  FlatModel<T> m;
  const int64_t* I = ints.data_ptr<int64_t>();
  m.nb = I[0];
  m.nv = I[1];
  m.nl = I[2];
  m.parent = I + kHeader;
  m.jtype = m.parent + m.nb;
  m.q_start = m.jtype + m.nb;
  m.nqj = m.q_start + m.nb;
  m.link_body = m.nqj + m.nb;
  m.reals = reals.data_ptr<T>();
  return m;
}

// ---- inputs ------------------------------------------------------------------------------------------

// Checks a batched joint-space input (N, n) against the model and returns it contiguous.
inline at::Tensor check_joint_input(const at::Tensor& x, const char* fn, const char* name, int64_t N, int64_t n,
                                    const at::Tensor& reals) {
  TORCH_CHECK(x.device().is_cpu(), fn, ": ", name, " must be a CPU tensor, got device ", x.device());
  TORCH_CHECK(x.scalar_type() == reals.scalar_type(), fn, ": ", name, " has dtype ", x.scalar_type(),
              " but the model is ", reals.scalar_type());
  TORCH_CHECK(x.dim() == 2 && x.size(0) == N && x.size(1) == n, fn, ": ", name, " has shape ", x.sizes(),
              ", expected (", N, ", ", n, ")");
  return x.contiguous();
}

// The batch size N from q (N, nv) after validating q and the model.
inline int64_t check_q(const at::Tensor& ints, const at::Tensor& reals, const at::Tensor& q, const char* fn) {
  check_flat_model(ints, reals);
  TORCH_CHECK(q.device().is_cpu(), fn, ": q must be a CPU tensor, got device ", q.device());
  TORCH_CHECK(q.scalar_type() == at::kFloat || q.scalar_type() == at::kDouble, fn,
              ": q must be float32 or float64, got ", q.scalar_type());
  TORCH_CHECK(q.dim() == 2, fn, ": q must be 2-D (N, nv) (the Python wrapper flattens batch dims), got shape ",
              q.sizes());
  const int64_t nv = ints.data_ptr<int64_t>()[1];
  TORCH_CHECK(q.size(1) == nv, fn, ": q has shape ", q.sizes(), ", expected (N, ", nv, ")");
  TORCH_CHECK(q.scalar_type() == reals.scalar_type(), fn, ": q has dtype ", q.scalar_type(),
              " but the model is ", reals.scalar_type(), " (cast the model with model.to(dtype))");
  return q.size(0);
}

// base_acc: (6,) shared by the batch or (N, 6) per sample. Returns it contiguous; *stride = 0 or 6.
inline at::Tensor check_base_acc(const at::Tensor& ba, const char* fn, int64_t N, const at::Tensor& reals,
                                 int64_t* stride) {
  TORCH_CHECK(ba.device().is_cpu(), fn, ": base_acc must be a CPU tensor");
  TORCH_CHECK(ba.scalar_type() == reals.scalar_type(), fn, ": base_acc has dtype ", ba.scalar_type(),
              " but the model is ", reals.scalar_type());
  if (ba.dim() == 1) {
    TORCH_CHECK(ba.size(0) == 6, fn, ": base_acc has shape ", ba.sizes(), ", expected (6,) or (N, 6)");
    *stride = 0;
  } else {
    TORCH_CHECK(ba.dim() == 2 && ba.size(0) == N && ba.size(1) == 6, fn, ": base_acc has shape ", ba.sizes(),
                ", expected (6,) or (", N, ", 6)");
    *stride = 6;
  }
  return ba.contiguous();
}

// Optional external wrenches f_ext (N, nb, 6), or (nb, 6) for one state (single), body frame,
// [force; moment] about the body origin. Returns them contiguous, or an undefined tensor when absent.
inline at::Tensor check_f_ext(const std::optional<at::Tensor>& f_ext, const char* fn, int64_t N,
                              const at::Tensor& ints, const at::Tensor& reals, bool single = false) {
  if (!f_ext.has_value() || !f_ext->defined()) return at::Tensor();
  const at::Tensor& f = *f_ext;
  const int64_t nb = ints.data_ptr<int64_t>()[0];
  TORCH_CHECK(f.device().is_cpu(), fn, ": f_ext must be a CPU tensor, got device ", f.device());
  TORCH_CHECK(f.scalar_type() == reals.scalar_type(), fn, ": f_ext has dtype ", f.scalar_type(),
              " but the model is ", reals.scalar_type());
  if (single) {
    TORCH_CHECK(f.dim() == 2 && f.size(0) == nb && f.size(1) == 6, fn, ": f_ext has shape ", f.sizes(),
                ", expected (", nb, ", 6) for one state");
  } else {
    TORCH_CHECK(f.dim() == 3 && f.size(0) == N && f.size(1) == nb && f.size(2) == 6, fn, ": f_ext has shape ",
                f.sizes(), ", expected (", N, ", ", nb, ", 6)");
  }
  return f.contiguous();
}

// The inputs of every kernel that runs the forward recursion: q, qd, qdd (N, nv) and the base
// acceleration, validated against the model and made contiguous. With one_state, q, qd, qdd may also be
// a single state (nv,) (single: N = 1; the caller returns its output without the batch dim).
struct StateInputs {
  int64_t N = 0, nv = 0, ba_stride = 0;
  bool single = false;
  at::Tensor q, qd, qdd, ba;
};

inline StateInputs check_state_inputs(const char* fn, const at::Tensor& ints, const at::Tensor& reals,
                                      const at::Tensor& q, const at::Tensor& qd, const at::Tensor& qdd,
                                      const at::Tensor& base_acc, bool one_state = false) {
  StateInputs s;
  if (one_state && q.dim() == 1) {  // one state: N = 1, no reshapes (the sizes are all that differ)
    check_flat_model(ints, reals);
    s.single = true;
    s.N = 1;
    s.nv = ints.data_ptr<int64_t>()[1];
    auto one = [&](const at::Tensor& x, const char* name) {
      TORCH_CHECK(x.device().is_cpu(), fn, ": ", name, " must be a CPU tensor, got device ", x.device());
      TORCH_CHECK(x.scalar_type() == reals.scalar_type(), fn, ": ", name, " has dtype ", x.scalar_type(),
                  " but the model is ", reals.scalar_type(), " (cast the model with model.to(dtype))");
      TORCH_CHECK(x.dim() == 1 && x.size(0) == s.nv, fn, ": ", name, " has shape ", x.sizes(), ", expected (",
                  s.nv, ",)");
      return x.contiguous();
    };
    s.q = one(q, "q");
    s.qd = one(qd, "qd");
    s.qdd = one(qdd, "qdd");
    s.ba = check_base_acc(base_acc, fn, 1, reals, &s.ba_stride);
    return s;
  }
  s.N = check_q(ints, reals, q, fn);
  s.nv = ints.data_ptr<int64_t>()[1];
  s.q = q.contiguous();
  s.qd = check_joint_input(qd, fn, "qd", s.N, s.nv, reals);
  s.qdd = check_joint_input(qdd, fn, "qdd", s.N, s.nv, reals);
  s.ba = check_base_acc(base_acc, fn, s.N, reals, &s.ba_stride);
  return s;
}

// Batch grain for at::parallel_for: a few samples per task amortise the fork.
constexpr int64_t kGrain = 4;

}  // namespace tcm
