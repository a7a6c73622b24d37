// Fixed-size 3-vector / 3x3 / 6-vector arithmetic on raw arrays (row-major), the structured forms of
// torch_cmtm/spatial.py. Everything is inline and allocation-free so the per-body recursions stay in
// registers / on the stack. Spatial vectors are [linear; angular] (the conventions page, docs/conventions.md).
//
// Every helper is generic in its value types (lanes.h): arguments may be scalars or W-lane packs, mixed
// (a scalar model constant times a pack of samples); the output's type is the out-pointer's.
#pragma once

#include <cmath>
#include <type_traits>

namespace tcm {
namespace sm {

// x as a value of type O (a scalar broadcast to every lane of a pack; x - 0 keeps the sign of zero).
template <typename O, typename X> inline O lift(X x) {
  if constexpr (std::is_same<O, X>::value) return x; else return x - O{};
}

template <typename A, typename O> inline void copy3(const A* a, O* o) {
  for (int i = 0; i < 3; ++i) o[i] = lift<O>(a[i]);
}
template <typename A, typename O> inline void copy6(const A* a, O* o) {
  for (int i = 0; i < 6; ++i) o[i] = lift<O>(a[i]);
}
template <typename A, typename O> inline void copy9(const A* a, O* o) {
  for (int i = 0; i < 9; ++i) o[i] = lift<O>(a[i]);
}
template <typename O> inline void zero6(O* o) { for (int i = 0; i < 6; ++i) o[i] = O{}; }

// o = a x b (o may not alias a or b)
template <typename A, typename B, typename O> inline void cross(const A* a, const B* b, O* o) {
  o[0] = a[1] * b[2] - a[2] * b[1];
  o[1] = a[2] * b[0] - a[0] * b[2];
  o[2] = a[0] * b[1] - a[1] * b[0];
}
template <typename A, typename B> inline auto dot3(const A* a, const B* b) {
  return a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
}

// o = A x
template <typename M, typename X, typename O> inline void mv3(const M* A, const X* x, O* o) {
  o[0] = A[0] * x[0] + A[1] * x[1] + A[2] * x[2];
  o[1] = A[3] * x[0] + A[4] * x[1] + A[5] * x[2];
  o[2] = A[6] * x[0] + A[7] * x[1] + A[8] * x[2];
}
// o = A^T x
template <typename M, typename X, typename O> inline void mtv3(const M* A, const X* x, O* o) {
  o[0] = A[0] * x[0] + A[3] * x[1] + A[6] * x[2];
  o[1] = A[1] * x[0] + A[4] * x[1] + A[7] * x[2];
  o[2] = A[2] * x[0] + A[5] * x[1] + A[8] * x[2];
}
// O = A B
template <typename MA, typename MB, typename O> inline void mm3(const MA* A, const MB* B, O* C) {
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) C[3 * i + j] = A[3 * i] * B[j] + A[3 * i + 1] * B[3 + j] + A[3 * i + 2] * B[6 + j];
}
// o = M x for a 6x6 row-major M
template <typename M, typename X, typename O> inline void mv6(const M* A, const X* x, O* o) {
  for (int i = 0; i < 6; ++i) {
    const M* r = A + 6 * i;
    o[i] = r[0] * x[0] + r[1] * x[1] + r[2] * x[2] + r[3] * x[3] + r[4] * x[4] + r[5] * x[5];
  }
}

// o = M x for a rigid-body inertia of Eq. (16), M = [[m E, -[h x]], [[h x], I]] (h = m c, I about the
// frame origin), read from its row-major 6x6 storage: [m x_l - h x x_a; h x x_l + I x_a]. 42 flops instead
// of the 66 of mv6; torch_cmtm/_cpp.py checks that every M has this structure.
template <typename S, typename X, typename O> inline void mv_inertia(const S* M, const X* x, O* o) {
  const S mass = M[0];
  const S h[3] = {M[31], M[20], M[24]};  // [h x] at rows 3..5, cols 0..2: h1 = M(5,1), h2 = M(3,2), h3 = M(4,0)
  O c1[3], c2[3];
  cross(h, x + 3, c1);
  cross(h, x, c2);
  o[0] = mass * x[0] - c1[0]; o[1] = mass * x[1] - c1[1]; o[2] = mass * x[2] - c1[2];
  o[3] = c2[0] + M[21] * x[3] + M[22] * x[4] + M[23] * x[5];
  o[4] = c2[1] + M[27] * x[3] + M[28] * x[4] + M[29] * x[5];
  o[5] = c2[2] + M[33] * x[3] + M[34] * x[4] + M[35] * x[5];
}

// Threshold of so3._angle_coeffs: theta^2 below it uses the Taylor branch.
template <typename T> inline T small_angle_t2();
template <> inline double small_angle_t2<double>() { return 1e-8; }
template <> inline float small_angle_t2<float>() { return 1e-4f; }

// sin and cos of one angle in one libm call where glibc has it.
inline void sin_cos(double x, double* s, double* c) {
#if defined(__GLIBC__) && defined(_GNU_SOURCE)
  ::sincos(x, s, c);
#else
  *s = std::sin(x); *c = std::cos(x);
#endif
}
inline void sin_cos(float x, float* s, float* c) {
#if defined(__GLIBC__) && defined(_GNU_SOURCE)
  ::sincosf(x, s, c);
#else
  *s = std::sin(x); *c = std::cos(x);
#endif
}

// A(p, R)^-1 v: parent-frame twist to child frame  [R^T (v - p x w); R^T w]
template <typename M, typename P, typename X, typename O>
inline void inv_transform_motion(const M* R, const P* p, const X* v, O* o) {
  O c[3], d[3];
  cross(p, v + 3, c);
  d[0] = v[0] - c[0]; d[1] = v[1] - c[1]; d[2] = v[2] - c[2];
  mtv3(R, d, o);
  mtv3(R, v + 3, o + 3);
}
// A(p, R) v: child-frame twist to parent frame  [R v + p x R w; R w]
template <typename M, typename P, typename X, typename O>
inline void transform_motion(const M* R, const P* p, const X* v, O* o) {
  O w[3], c[3];
  mv3(R, v + 3, w);
  mv3(R, v, o);
  cross(p, w, c);
  o[0] += c[0]; o[1] += c[1]; o[2] += c[2];
  copy3(w, o + 3);
}
// A(p, R)^-T h: child-frame wrench to parent frame  [R f; p x R f + R n]
template <typename M, typename P, typename X, typename O>
inline void transform_force(const M* R, const P* p, const X* h, O* o) {
  O f[3], c[3], n[3];
  mv3(R, h, f);
  cross(p, f, c);
  mv3(R, h + 3, n);
  copy3(f, o);
  o[3] = c[0] + n[0]; o[4] = c[1] + n[1]; o[5] = c[2] + n[2];
}
// o += A(p, R)^-T h
template <typename M, typename P, typename X, typename O>
inline void add_transform_force(const M* R, const P* p, const X* h, O* o) {
  O t[6];
  transform_force(R, p, h, t);
  for (int i = 0; i < 6; ++i) o[i] += t[i];
}
// [v .] u = [w x u_l + v x u_a; w x u_a]  (Eq. 8)
template <typename A, typename B, typename O> inline void cross_motion(const A* v, const B* u, O* o) {
  O c1[3], c2[3];
  cross(v + 3, u, c1);
  cross(v, u + 3, c2);
  o[0] = c1[0] + c2[0]; o[1] = c1[1] + c2[1]; o[2] = c1[2] + c2[2];
  cross(v + 3, u + 3, o + 3);
}
// [v .]^T h = [f x w; f x v + n x w]  (Eq. 35)
template <typename A, typename B, typename O> inline void cross_force_dual(const A* v, const B* h, O* o) {
  O c1[3], c2[3];
  cross(h, v + 3, o);
  cross(h, v, c1);
  cross(h + 3, v + 3, c2);
  o[3] = c1[0] + c2[0]; o[4] = c1[1] + c2[1]; o[5] = c1[2] + c2[2];
}

}  // namespace sm
}  // namespace tcm
