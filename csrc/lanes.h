// Batch lanes: W samples evaluated at once in structure-of-arrays form.
//
// Every per-body step of the recursions (recursion.h, derivatives.h, small_matrix.h) is a template on its
// value type V: either the scalar T (one sample, the reference path, also used for a batch's tail) or a
// pack of W scalars, one lane per sample (GCC/Clang vector extensions: + - * / and comparisons act
// lane-wise, scalars broadcast). The model's constants stay scalars. W follows the build: 8 doubles /
// 16 floats with AVX-512, 4 / 8 with AVX2, 1 (scalar only) for the portable build.
//
// The batch driver (batch_for) groups samples in fixed W-blocks by absolute index, so which samples share a
// block never depends on how at::parallel_for splits the work: results are bitwise independent of the
// thread count. Data-dependent branches become lane-wise selects (sel); sin/cos of a pack is evaluated by
// Cody-Waite range reduction and the minimax polynomials of Cephes (about 1 ulp), lanes with very large
// arguments by libm.
#pragma once

#include <ATen/Parallel.h>

#include <atomic>
#include <cmath>
#include <cstdint>
#include <type_traits>
#include <vector>
#if defined(__AVX2__) || defined(__AVX512F__)
#include <immintrin.h>
#endif

#include "small_matrix.h"

namespace tcm {
namespace lanes {

#if defined(__AVX512F__)
constexpr int kBytes = 64;
#elif defined(__AVX2__)
constexpr int kBytes = 32;
#else
constexpr int kBytes = 0;  // portable build: scalar path only
#endif

// Lanes per pack for scalar type T (1: no packs).
template <typename T> constexpr int width() { return kBytes ? kBytes / int(sizeof(T)) : 1; }

template <typename T, int W> struct PackOf { typedef T type __attribute__((vector_size(sizeof(T) * W))); };
template <typename T> using Pack = typename PackOf<T, (kBytes ? kBytes : 16) / int(sizeof(T))>::type;
template <typename T> using IntPack =
    typename PackOf<std::conditional_t<sizeof(T) == 8, int64_t, int32_t>, (kBytes ? kBytes : 16) / int(sizeof(T))>::type;

// Which value type a generic kernel body is instantiated for.
template <typename V> struct Tag { using type = V; };

template <typename V> constexpr bool is_pack() { return !std::is_arithmetic<V>::value; }

// The scalar type of a lane value.
template <typename V, typename = void> struct ScalarOf { using type = V; };
template <typename V> struct ScalarOf<V, std::enable_if_t<!std::is_arithmetic<V>::value>> {
  using type = std::remove_cv_t<std::remove_reference_t<decltype(std::declval<V&>()[0])>>;
};
template <typename V> using scalar_t = typename ScalarOf<V>::type;
template <typename V> constexpr int lanes_of() { return is_pack<V>() ? int(sizeof(V) / sizeof(scalar_t<V>)) : 1; }

template <typename V> inline V vsqrt(V x) {
  if constexpr (is_pack<V>()) {
    V r;
    for (int i = 0; i < lanes_of<V>(); ++i) r[i] = std::sqrt(x[i]);
    return r;
  } else {
    return std::sqrt(x);
  }
}

template <typename M> inline bool any(M m) {
  if constexpr (std::is_arithmetic<M>::value || std::is_same<M, bool>::value) {
    return bool(m);
  } else {
    bool r = false;
    for (int i = 0; i < int(sizeof(M) / sizeof(m[0])); ++i) r |= (m[i] != 0);
    return r;
  }
}

namespace detail {

// Cephes sin.c / sinf.c: octant j of |x| (made even), z = |x| - j pi/4 in three parts, polynomials on
// [-pi/4, pi/4].
template <typename V>
inline void sincos_pack(V x, V* s, V* c) {
  using T = scalar_t<V>;
  using I = IntPack<T>;
  constexpr bool dbl = sizeof(T) == 8;
  const T fopi = T(1.27323954473516268615), big = dbl ? T(1e7) : T(8192);
  const T dp1 = dbl ? T(7.85398125648498535156E-1) : T(0.78515625);
  const T dp2 = dbl ? T(3.77489470793079817668E-8) : T(2.4187564849853515625e-4);
  const T dp3 = dbl ? T(2.69515142907905952645E-15) : T(3.77489497744594108e-8);
  const V ax = x < T(0) ? -x : x;
  if (any(ax > big)) {  // beyond the reduction's exact range (rare): libm lane by lane
    for (int i = 0; i < lanes_of<V>(); ++i) {
      T si, ci;
      sm::sin_cos(x[i], &si, &ci);
      (*s)[i] = si;
      (*c)[i] = ci;
    }
    return;
  }
  I j = __builtin_convertvector(ax * fopi, I);
  j += j & 1;
  const V y = __builtin_convertvector(j, V);
  const V z = ((ax - y * dp1) - y * dp2) - y * dp3;
  const V zz = z * z;
  V ps, pc;
  if constexpr (dbl) {
    ps = z + z * zz * (((((T(1.58962301576546568060E-10) * zz - T(2.50507477628578072866E-8)) * zz +
                           T(2.75573136213857245213E-6)) * zz - T(1.98412698295895385996E-4)) * zz +
                         T(8.33333333332211858878E-3)) * zz - T(1.66666666666666307295E-1));
    pc = T(1) - T(0.5) * zz + zz * zz * (((((T(-1.13585365213876817300E-11) * zz + T(2.08757008419747316778E-9)) * zz -
                                          T(2.75573141792967388112E-7)) * zz + T(2.48015872888517045348E-5)) * zz -
                                        T(1.38888888888730564116E-3)) * zz + T(4.16666666666665929218E-2));
  } else {
    ps = ((T(-1.9515295891E-4) * zz + T(8.3321608736E-3)) * zz - T(1.6666654611E-1)) * zz * z + z;
    pc = ((T(2.443315711809948E-005) * zz - T(1.388731625493765E-003)) * zz + T(4.166664568298827E-002)) * zz * zz -
         T(0.5) * zz + T(1);
  }
  const I swap = (j & 2) != 0, neg4 = (j & 4) != 0;
  const I neg_s = neg4 ^ (x < T(0)), neg_c = neg4 ^ swap;
  const V sv = swap ? pc : ps, cv = swap ? ps : pc;
  *s = neg_s ? -sv : sv;
  *c = neg_c ? -cv : cv;
}

}  // namespace detail

// sin and cos of every lane (libm's sincos for a scalar: the reference path).
template <typename V> inline void sin_cos(V x, V* s, V* c) {
  if constexpr (is_pack<V>()) detail::sincos_pack(x, s, c); else sm::sin_cos(x, s, c);
}

// ---- moving samples between the row-major batch (N, n) and lanes --------------------------------------

namespace detail {

#if defined(__GNUC__) && !defined(__clang__)
constexpr bool kShuffle = true;
// Transposes the W x W block r[0..W) in place (row i, lane c -> row c, lane i): log2 W stages, each swapping
// the off-diagonal d-blocks of every 2d x 2d block (two shuffles per pair of rows). The generic form; the
// AVX-512 and AVX2 packs use transpose_x86 below.
template <typename V>
inline void transpose_butterfly(V* r) {
  using I = IntPack<scalar_t<V>>;
  constexpr int W = lanes_of<V>();
  for (int d = 1; d < W; d <<= 1) {
    I lo, hi;
    for (int c = 0; c < W; ++c) {
      lo[c] = (c & d) ? W + c - d : c;
      hi[c] = (c & d) ? W + c : c + d;
    }
    for (int i = 0; i < W; ++i)
      if (!(i & d)) {
        const V x = r[i], y = r[i + d];
        r[i] = __builtin_shuffle(x, y, lo);
        r[i + d] = __builtin_shuffle(x, y, hi);
      }
  }
}

// The same transpose from in-lane unpacks followed by 128-bit block shuffles, the instructions x86 executes
// fastest: the butterfly's two-source permutes of arbitrary lanes took 7x as long (16 x 16 floats, on an AMD EPYC),
// and the transposes of the full Jacobians' stores had become as costly as computing them.
template <typename V>
constexpr bool has_x86_transpose() {
#if defined(__AVX512F__)
  if (sizeof(V) == 64) return true;
#endif
#if defined(__AVX2__)
  if (sizeof(V) == 32) return true;
#endif
  return false;
}

#if defined(__AVX512F__)
// AVX-512 pieces (the masked forms with every lane selected are the same instructions; the unmasked
// intrinsics start from _mm512_undefined_*, which GCC 12 reports as maybe-uninitialized).
inline __m512d unpack_lo(__m512d a, __m512d b) { return _mm512_mask_unpacklo_pd(a, 0xff, a, b); }
inline __m512d unpack_hi(__m512d a, __m512d b) { return _mm512_mask_unpackhi_pd(a, 0xff, a, b); }
// 128-bit blocks (0, 2) of a then of b (imm 0x88), or (1, 3) (imm 0xdd)
template <int imm> inline __m512 blocks(__m512 a, __m512 b) { return _mm512_mask_shuffle_f32x4(a, 0xffff, a, b, imm); }
template <int imm> inline __m512d blocks(__m512d a, __m512d b) { return _mm512_mask_shuffle_f64x2(a, 0xff, a, b, imm); }

// The last two stages of a W x W transpose whose 4 x 4 grid of 128-bit blocks is already transposed within
// each block: the blocks exchanged between rows, from r into v.
template <int W, typename R, typename V>
__attribute__((always_inline)) inline void transpose_blocks(R* r, V* v) {
  R t[W];
  for (int h = 0; h < W; h += W / 2)
    for (int i = 0; i < W / 4; ++i) {
      t[h + i] = blocks<0x88>(r[h + i], r[h + i + W / 4]);
      t[h + i + W / 4] = blocks<0xdd>(r[h + i], r[h + i + W / 4]);
    }
  for (int i = 0; i < W / 2; ++i) {
    v[i] = (V)blocks<0x88>(t[i], t[i + W / 2]);
    v[i + W / 2] = (V)blocks<0xdd>(t[i], t[i + W / 2]);
  }
}
#endif

template <typename V>
__attribute__((always_inline)) inline void transpose_x86(V* v) {
#if defined(__AVX512F__)
  if constexpr (sizeof(V) == 64 && std::is_same_v<scalar_t<V>, float>) {
    __m512 r[16];
    __m512d t[16];
    for (int i = 0; i < 16; i += 2) {  // pairs of floats, then pairs of pairs, within 128-bit lanes
      t[i] = (__m512d)_mm512_mask_unpacklo_ps((__m512)v[i], 0xffff, (__m512)v[i], (__m512)v[i + 1]);
      t[i + 1] = (__m512d)_mm512_mask_unpackhi_ps((__m512)v[i], 0xffff, (__m512)v[i], (__m512)v[i + 1]);
    }
    for (int i = 0; i < 16; i += 4) {
      r[i] = (__m512)unpack_lo(t[i], t[i + 2]);
      r[i + 1] = (__m512)unpack_hi(t[i], t[i + 2]);
      r[i + 2] = (__m512)unpack_lo(t[i + 1], t[i + 3]);
      r[i + 3] = (__m512)unpack_hi(t[i + 1], t[i + 3]);
    }
    transpose_blocks<16>(r, v);
    return;
  }
  if constexpr (sizeof(V) == 64 && std::is_same_v<scalar_t<V>, double>) {
    __m512d r[8];
    for (int i = 0; i < 8; i += 2) {  // pairs of doubles within 128-bit lanes
      r[i] = unpack_lo((__m512d)v[i], (__m512d)v[i + 1]);
      r[i + 1] = unpack_hi((__m512d)v[i], (__m512d)v[i + 1]);
    }
    transpose_blocks<8>(r, v);
    return;
  }
#endif
#if defined(__AVX2__)
  if constexpr (sizeof(V) == 32 && std::is_same_v<scalar_t<V>, float>) {
    __m256 r[8], t[8];
    for (int i = 0; i < 8; ++i) r[i] = (__m256)v[i];
    for (int i = 0; i < 8; i += 2) {
      t[i] = _mm256_unpacklo_ps(r[i], r[i + 1]);
      t[i + 1] = _mm256_unpackhi_ps(r[i], r[i + 1]);
    }
    for (int i = 0; i < 8; i += 4) {
      r[i] = _mm256_shuffle_ps(t[i], t[i + 2], 0x44);
      r[i + 1] = _mm256_shuffle_ps(t[i], t[i + 2], 0xee);
      r[i + 2] = _mm256_shuffle_ps(t[i + 1], t[i + 3], 0x44);
      r[i + 3] = _mm256_shuffle_ps(t[i + 1], t[i + 3], 0xee);
    }
    for (int i = 0; i < 4; ++i) {
      v[i] = (V)_mm256_permute2f128_ps(r[i], r[i + 4], 0x20);
      v[i + 4] = (V)_mm256_permute2f128_ps(r[i], r[i + 4], 0x31);
    }
    return;
  }
  if constexpr (sizeof(V) == 32 && std::is_same_v<scalar_t<V>, double>) {
    __m256d r[4], t[4];
    for (int i = 0; i < 4; ++i) r[i] = (__m256d)v[i];
    t[0] = _mm256_unpacklo_pd(r[0], r[1]);
    t[1] = _mm256_unpackhi_pd(r[0], r[1]);
    t[2] = _mm256_unpacklo_pd(r[2], r[3]);
    t[3] = _mm256_unpackhi_pd(r[2], r[3]);
    v[0] = (V)_mm256_permute2f128_pd(t[0], t[2], 0x20);
    v[1] = (V)_mm256_permute2f128_pd(t[1], t[3], 0x20);
    v[2] = (V)_mm256_permute2f128_pd(t[0], t[2], 0x31);
    v[3] = (V)_mm256_permute2f128_pd(t[1], t[3], 0x31);
    return;
  }
#endif
  (void)v;
}

template <typename V>
__attribute__((always_inline)) inline void transpose(V* r) {
  if constexpr (has_x86_transpose<V>()) transpose_x86(r); else transpose_butterfly(r);
}
#else
constexpr bool kShuffle = false;
template <typename V> inline void transpose(V*) {}
#endif

}  // namespace detail

// out[i] = lanes of x[(n0 + l) * stride + i], i < n; returns true when any value is NaN or inf.
// W x W blocks go through a register transpose (W contiguous loads instead of W^2 scalar ones).
template <typename V>
inline bool load(const scalar_t<V>* x, int64_t stride, int64_t n0, int64_t n, V* out) {
  using T = scalar_t<V>;
  if constexpr (is_pack<V>()) {
    constexpr int W = lanes_of<V>();
    V acc{};
    int64_t i0 = 0;
    if constexpr (detail::kShuffle) {
      for (; i0 + W <= n; i0 += W) {
        V blk[W];
        for (int l = 0; l < W; ++l) __builtin_memcpy(&blk[l], x + (n0 + l) * stride + i0, sizeof(V));
        detail::transpose(blk);
        for (int j = 0; j < W; ++j) {
          out[i0 + j] = blk[j];
          acc += blk[j] - blk[j];  // 0 for finite lanes, NaN otherwise
        }
      }
    }
    for (int64_t i = i0; i < n; ++i) {
      V v;
      for (int l = 0; l < W; ++l) v[l] = x[(n0 + l) * stride + i];
      out[i] = v;
      acc += v - v;
    }
    return any(acc != acc);
  } else {
    T acc = 0;
    for (int64_t i = 0; i < n; ++i) {
      out[i] = x[n0 * stride + i];
      acc += out[i] - out[i];
    }
    return acc != acc;
  }
}

// x[(n0 + l) * stride + i] = lanes of v[i], i < n: W x W blocks through a register transpose, then
// contiguous row stores (the full Jacobians write 35 KB per Talos state).
template <typename V>
inline void store(const V* v, int64_t n, scalar_t<V>* x, int64_t stride, int64_t n0) {
  if constexpr (is_pack<V>()) {
    constexpr int W = lanes_of<V>();
    int64_t i0 = 0;
    if constexpr (detail::kShuffle) {
      for (; i0 + W <= n; i0 += W) {
        V blk[W];
        for (int j = 0; j < W; ++j) blk[j] = v[i0 + j];
        detail::transpose(blk);
        for (int l = 0; l < W; ++l) __builtin_memcpy(x + (n0 + l) * stride + i0, &blk[l], sizeof(V));
      }
    }
    for (int l = 0; l < W; ++l) {
      scalar_t<V>* row = x + (n0 + l) * stride;
      for (int64_t i = i0; i < n; ++i) row[i] = v[i][l];
    }
  } else {
    for (int64_t i = 0; i < n; ++i) x[n0 * stride + i] = v[i];
  }
}

// store() for large outputs (the full Jacobians write 35 KB per Talos state): the same values, bitwise,
// written as whole aligned packs. A row of the batch starts anywhere within a pack, so store()'s packs
// straddle two cache lines in most rows (3 in 4 rows of float32 with AVX-512) and each costs two line
// accesses; here each aligned pack of row l is assembled by one shuffle from the row's values in two
// consecutive transposed W x W blocks, and only the partial packs at either end of a row are written value
// by value. (Non-temporal stores of the same packs measured no faster.)
template <typename V>
inline void store_lines(const V* v, int64_t n, scalar_t<V>* x, int64_t stride, int64_t n0) {
  using T = scalar_t<V>;
  constexpr int W = lanes_of<V>();
  if constexpr (!is_pack<V>() || !detail::kShuffle) {
    store(v, n, x, stride, n0);
  } else {
    if (n < 2 * W || reinterpret_cast<uintptr_t>(x) % sizeof(T) != 0) {
      store(v, n, x, stride, n0);
      return;
    }
    using I = IntPack<T>;
    T* row[W];
    int off[W];  // index of row l's first pack-aligned value
    I idx[W];    // its aligned pack in (previous block, this block): values off .. off + W - 1
    for (int l = 0; l < W; ++l) {
      row[l] = x + (n0 + l) * stride;
      off[l] = int((W - (reinterpret_cast<uintptr_t>(row[l]) / sizeof(T)) % W) % W);
      for (int c = 0; c < W; ++c) idx[l][c] = off[l] + c;
    }
    V prev[W], blk[W];
    int64_t i0 = 0;
    for (; i0 + W <= n; i0 += W) {
      for (int j = 0; j < W; ++j) blk[j] = v[i0 + j];
      detail::transpose(blk);
      for (int l = 0; l < W; ++l) {
        if (off[l] == 0) {
          __builtin_memcpy(row[l] + i0, &blk[l], sizeof(V));
          continue;
        }
        if (i0 == 0) {  // the head, before the first aligned pack
          for (int c = 0; c < off[l]; ++c) row[l][c] = blk[l][c];
        } else {
          const V p = __builtin_shuffle(prev[l], blk[l], idx[l]);
          __builtin_memcpy(row[l] + i0 - W + off[l], &p, sizeof(V));
        }
        prev[l] = blk[l];
      }
    }
    for (int l = 0; l < W; ++l) {  // what the last aligned pack left of the last block, then the rest
      if (off[l])
        for (int c = off[l]; c < W; ++c) row[l][i0 - W + c] = prev[l][c];
      for (int64_t i = i0; i < n; ++i) row[l][i] = v[i][l];
    }
  }
}

// A per-thread scratch buffer of n values of type V (reused across calls; kernels carve it up).
template <typename V> inline V* scratch(size_t n) {
  thread_local std::vector<V> buf;
  if (buf.size() < n) buf.resize(n);
  return buf.data();
}

// body(Tag<Pack<T>>{}, n0) for every full block of W samples (n0 = k W), body(Tag<T>{}, n) for each of the
// remaining samples, in parallel over those units.
template <typename T, typename Body>
inline void batch_for(int64_t N, Body&& body) {
  constexpr int W = width<T>();
  const int64_t nfull = W > 1 ? N / W : 0, nunits = nfull + (N - nfull * W);
  at::parallel_for(0, nunits, 1, [&](int64_t u0, int64_t u1) {
    for (int64_t u = u0; u < u1; ++u) {
      if constexpr (W > 1) {
        if (u < nfull) {
          body(Tag<Pack<T>>{}, u * W);
          continue;
        }
      }
      body(Tag<T>{}, nfull * W + (u - nfull));
    }
  });
}

// Set from any thread when a kernel met a non-finite input.
struct Flag {
  std::atomic<bool> bad{false};
  void operator|=(bool b) {
    if (b) bad.store(true, std::memory_order_relaxed);
  }
  explicit operator bool() const { return bad.load(); }
};

}  // namespace lanes
}  // namespace tcm
