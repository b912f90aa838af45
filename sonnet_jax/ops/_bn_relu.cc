// Batch norm of a ReLU, in training mode (batch statistics), forward and backward, as XLA FFI
// custom calls: out = (z - mean) / sqrt(var + eps) * gamma + beta with z = max(y + h, 0) (h: the bias of
// the conv that made y, added here instead of in a pass of its own) and mean, var (biased) over every row
// of y per channel. Its own translation unit of the native
// library (sonnet_jax/ops/native.py), built with or without oneDNN; the Python side is sonnet_jax/ops/bnrelu.py.
//
// Layout: y (G..., R..., C) channels last; h, gamma, beta, mean, var (G..., C): the leading axes of
// gamma are groups (vmapped folds), each with its own statistics over the rows of its block of y.
// Each pass streams y once: forward = one pass for the sums of z and z^2 (fp32 partials of 64
// rows, accumulated in double), one for the normalised output; backward = one pass for the sums of
// dout and dout z (and what the bias's gradient is made of), one for dy. dout may come as 1-3 cotangents (one
// per use of the output), summed by the first pass into dy's buffer, which the second reads in place. Vector kernels for
// AVX-512F and AVX2 + FMA (_bn_relu_simd.h, channel
// counts of 1, 2, 4 or 8 vectors), picked at each call: AVX-512F where the CPU has it and
// SONNET_JAX_WINOGRAD_ISA is not "avx2" (the native convolutions' setting); plain code otherwise.
//
// Also the first conv of a SoNNET branch (conv1: 3x3, one input channel, "same"), whose forward sums the batch
// statistics as it writes y (Conv1FwdStats, then Apply) and whose backward computes dx and dk in one pass over dy
// (Conv1Bwd), with the same ISA choice.
#include "_native_common.h"  // SONNET_X86, the exception guard, the thread budget
#if SONNET_X86
#include <immintrin.h>
#endif
#include <omp.h>

#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <string>
#include <utility>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace bnrelu {

constexpr int64_t BLOCK = 64;  // rows per fp32 partial sum

// The backward's incoming gradient: the sum of k (1-3) cotangents d[0] + d[1] (+ d[2]), one per use of the
// output (the consumers' gradients, not summed by XLA first); with k > 1 the first pass writes their sum to
// `sum` (dy's buffer), which the second pass reads (in place) as its dout.
struct Dout {
  const float* d[3] = {nullptr, nullptr, nullptr};
  int k = 0;
  float* sum = nullptr;
};

// Sums over rows [r0, r1) of y (C channels), with z = max(y + h, 0) (h: the conv bias, per channel):
// forward s += sum z, q += sum z^2; backward s += sum dout, q += sum dout z, and x (3 C) += the sums of dout
// where y + h > 0, of z, and the count where y + h > 0 (dout: the sum of dd's cotangents, written to dd.sum).
template <int CC, bool BWD>
inline __attribute__((always_inline)) void sums(const float* __restrict y, const Dout& dd, const float* __restrict h,
                                                int64_t r0, int64_t r1, int64_t Crt, double* __restrict s,
                                                double* __restrict q, double* __restrict x) {
  const int64_t C = CC ? CC : Crt;
  const int64_t N = BWD ? 5 : 2;  // partial sums per channel
  float fp[CC ? 5 * CC : 1];
  std::vector<float> vp(CC ? 0 : N * C);
  float* pp = CC ? fp : vp.data();
  for (int64_t r = r0; r < r1; r += BLOCK) {
    for (int64_t c = 0; c < N * C; ++c) pp[c] = 0.f;
    const int64_t e = r + BLOCK < r1 ? r + BLOCK : r1;
    for (int64_t i = r; i < e; ++i) {
      const float* p = y + i * C;
      const float* g = BWD ? dd.d[0] + i * C : nullptr;
      const float* g2 = BWD && dd.k > 1 ? dd.d[1] + i * C : nullptr;
      const float* g3 = BWD && dd.k > 2 ? dd.d[2] + i * C : nullptr;
      float* gs = BWD && dd.k > 1 ? dd.sum + i * C : nullptr;
#pragma GCC ivdep
      for (int64_t c = 0; c < C; ++c) {
        const float yh = p[c] + h[c];
        const float z = yh < 0.f ? 0.f : yh;  // (a NaN stays NaN)
        if (BWD) {
          float gc = g[c];
          if (g2) gc += g2[c];
          if (g3) gc += g3[c];
          if (gs) gs[c] = gc;
          pp[c] += gc;
          pp[C + c] += gc * z;
          pp[2 * C + c] += yh > 0.f ? gc : 0.f;
          pp[3 * C + c] += z;
          pp[4 * C + c] += yh > 0.f ? 1.f : 0.f;
        } else {
          pp[c] += z;
          pp[C + c] += z * z;
        }
      }
    }
    for (int64_t c = 0; c < C; ++c) {
      s[c] += pp[c];
      q[c] += pp[C + c];
      if (BWD) {
        x[c] += pp[2 * C + c];
        x[C + c] += pp[3 * C + c];
        x[2 * C + c] += pp[4 * C + c];
      }
    }
  }
}

// out = z a + b (forward) or dy = y + h > 0 ? dout a + z b + k : 0 (backward), rows [r0, r1); z = max(y + h, 0).
template <int CC, bool BWD>
inline __attribute__((always_inline)) void apply(const float* __restrict y, const float* __restrict d,
                                                 const float* __restrict h, float* __restrict o, int64_t r0,
                                                 int64_t r1, int64_t Crt, const float* __restrict a,
                                                 const float* __restrict b, const float* __restrict k) {
  const int64_t C = CC ? CC : Crt;
  for (int64_t i = r0; i < r1; ++i) {
    const float* p = y + i * C;
    float* q = o + i * C;
    if (BWD) {
      const float* g = d + i * C;
#pragma GCC ivdep
      for (int64_t c = 0; c < C; ++c) {
        const float yh = p[c] + h[c];
        q[c] = yh > 0.f ? g[c] * a[c] + yh * b[c] + k[c] : 0.f;
      }
    } else {
#pragma GCC ivdep
      for (int64_t c = 0; c < C; ++c) {
        const float yh = p[c] + h[c];
        q[c] = (yh < 0.f ? 0.f : yh) * a[c] + b[c];
      }
    }
  }
}

// The first conv's row kernels (see _bn_relu_simd.h conv1_fwd_row / conv1_bwd_row), any channel count C.
inline void conv1_fwd_plain(const float* const* xr, int64_t wd, int64_t C, const float* k, const float* h, float* y,
                            float* s, float* q) {
  for (int64_t c = 0; c < C; ++c) s[c] = q[c] = 0.f;
  for (int64_t b = 0; b < wd; ++b) {
    float* o = y + b * C;
    for (int64_t c = 0; c < C; ++c) o[c] = 0.f;
    for (int t = 0; t < 9; ++t) {
      const float xv = xr[t / 3][b + t % 3];
      const float* kt = k + t * C;
#pragma GCC ivdep
      for (int64_t c = 0; c < C; ++c) o[c] += xv * kt[c];
    }
#pragma GCC ivdep
    for (int64_t c = 0; c < C; ++c) {
      const float yh = o[c] + h[c];
      const float z = yh < 0.f ? 0.f : yh;
      s[c] += z;
      q[c] += z * z;
    }
  }
}

inline void conv1_bwd_plain(const float* const* dyr, const float* const* xr, int64_t wd, int64_t C, const float* k,
                            float* dx, float* dk, const float*) {
  for (int64_t c = 0; c < 9 * C; ++c) dk[c] = 0.f;
  for (int64_t b = 0; b < wd; ++b) {
    float acc = 0.f;
    for (int t = 0; t < 9; ++t) {
      const float* row = dyr[t / 3];
      const int64_t col = b - t % 3 + 1;
      if (!row || col < 0 || col >= wd) continue;
      for (int64_t c = 0; c < C; ++c) acc += row[col * C + c] * k[t * C + c];
    }
    dx[b] = acc;
    const float* g = dyr[1] + b * C;
    for (int t = 0; t < 9; ++t) {
      const float xv = xr[t / 3][b + t % 3];
      float* d = dk + t * C;
#pragma GCC ivdep
      for (int64_t c = 0; c < C; ++c) d[c] += xv * g[c];
    }
  }
}

// One ISA's per-thread kernels (rows [r0, r1) of one group): the sums (forward: z, z^2; backward:
// dout, dout z) and the elementwise pass. Compiled per target below; the OpenMP regions that call
// them are target-independent code (GCC outlines a parallel region before inlining, so a region
// inside a target-specific inline function would not get that target).
using SumsFn = void (*)(const float*, const Dout&, const float*, int64_t, int64_t, int64_t, double*, double*, double*);
using ApplyFn = void (*)(const float*, const float*, const float*, float*, int64_t, int64_t, int64_t, const float*,
                         const float*, const float*);
using Conv1FwdFn = void (*)(const float* const*, int64_t, int64_t, const float*, const float*, float*, float*, float*);
using Conv1BwdFn = void (*)(const float* const*, const float* const*, int64_t, int64_t, const float*, float*, float*,
                            const float*);
struct Kernels {
  SumsFn sums_fwd, sums_bwd;
  ApplyFn apply_fwd, apply_bwd;
  Conv1FwdFn conv1_fwd;
  Conv1BwdFn conv1_bwd;
};

#define BNRELU_DISPATCH(FN, BWD, ...)                  \
  switch (C) {                                         \
    case 16: return FN<16, BWD>(__VA_ARGS__);          \
    case 32: return FN<32, BWD>(__VA_ARGS__);          \
    case 64: return FN<64, BWD>(__VA_ARGS__);          \
    default: return FN<0, BWD>(__VA_ARGS__);           \
  }

#define BNRELU_VARIANT(NAME, ATTR)                                                                             \
  ATTR void sums_fwd_##NAME(const float* y, const Dout& d, const float* h, int64_t r0, int64_t r1, int64_t C,    \
                            double* s, double* q, double* x) {                                                 \
    BNRELU_DISPATCH(sums, false, y, d, h, r0, r1, C, s, q, x)                                                  \
  }                                                                                                            \
  ATTR void sums_bwd_##NAME(const float* y, const Dout& d, const float* h, int64_t r0, int64_t r1, int64_t C,    \
                            double* s, double* q, double* x) {                                                 \
    BNRELU_DISPATCH(sums, true, y, d, h, r0, r1, C, s, q, x)                                                   \
  }                                                                                                            \
  ATTR void apply_fwd_##NAME(const float* y, const float* d, const float* h, float* o, int64_t r0, int64_t r1,  \
                             int64_t C, const float* a, const float* b, const float* k) {                      \
    BNRELU_DISPATCH(apply, false, y, d, h, o, r0, r1, C, a, b, k)                                              \
  }                                                                                                            \
  ATTR void apply_bwd_##NAME(const float* y, const float* d, const float* h, float* o, int64_t r0, int64_t r1,  \
                             int64_t C, const float* a, const float* b, const float* k) {                      \
    BNRELU_DISPATCH(apply, true, y, d, h, o, r0, r1, C, a, b, k)                                               \
  }                                                                                                            \
  const Kernels kernels_##NAME{sums_fwd_##NAME, sums_bwd_##NAME, apply_fwd_##NAME, apply_bwd_##NAME, conv1_fwd_plain, \
                              conv1_bwd_plain};

BNRELU_VARIANT(plain, )  // any channel count, any CPU: vectorised by the compiler for the baseline ISA
}  // namespace bnrelu

// The vector kernels (channel counts of 1, 2, 4 or 8 vectors), per instruction set (x86-64 only).
#if SONNET_X86
#pragma GCC push_options
#pragma GCC target("avx512f")
#define BN_W 16
#define BN_NS avx512
#include "_bn_relu_simd.h"
#undef BN_NS
#undef BN_W
#pragma GCC pop_options
#pragma GCC push_options
#pragma GCC target("avx2,fma")
#define BN_W 8
#define BN_NS avx2
#include "_bn_relu_simd.h"
#undef BN_NS
#undef BN_W
#pragma GCC pop_options

namespace bnrelu {
const Kernels kernels_avx512{avx512::sums_c<false>, avx512::sums_c<true>, avx512::apply_c<false>,
                             avx512::apply_c<true>,  avx512::conv1_fwd_c,  avx512::conv1_bwd_c};
const Kernels kernels_avx2{avx2::sums_c<false>, avx2::sums_c<true>, avx2::apply_c<false>,
                           avx2::apply_c<true>,  avx2::conv1_fwd_c,  avx2::conv1_bwd_c};
}  // namespace bnrelu
#endif

namespace bnrelu {

// The row range of thread t of nt over R rows.
inline void split(int64_t R, int t, int nt, int64_t* r0, int64_t* r1) {
  *r0 = R * t / nt;
  *r1 = R * (t + 1) / nt;
}

// Per-channel sums over all R rows of one group (threads each sum a contiguous range; their double
// partials are added in thread order, so the result does not depend on scheduling): s, q (C each) and,
// backward, x (3 C).
void reduce(SumsFn fn, const float* y, const Dout& d, const float* h, int64_t R, int64_t C, double* s, double* q,
            double* x) {
  sonnet::Team team(std::max<int64_t>(1, R / BLOCK));  // its share of the thread budget
  const int nt = team.size();
  std::vector<double> part((size_t)nt * 5 * C, 0.0);
#pragma omp parallel num_threads(nt)
  {
    const int t = omp_get_thread_num(), n = omp_get_num_threads();
    int64_t r0, r1;
    split(R, t, n, &r0, &r1);
    double* mine = part.data() + (size_t)t * 5 * C;
    fn(y, d, h, r0, r1, C, mine, mine + C, mine + 2 * C);
  }
  for (int64_t c = 0; c < C; ++c) s[c] = q[c] = 0.0;
  if (x)
    for (int64_t c = 0; c < 3 * C; ++c) x[c] = 0.0;
  for (int t = 0; t < nt; ++t) {
    const double* mine = part.data() + (size_t)t * 5 * C;
    for (int64_t c = 0; c < C; ++c) {
      s[c] += mine[c];
      q[c] += mine[C + c];
    }
    if (x)
      for (int64_t c = 0; c < 3 * C; ++c) x[c] += mine[2 * C + c];
  }
}

void apply_all(ApplyFn fn, const float* y, const float* d, const float* h, float* o, int64_t R, int64_t C,
               const float* a, const float* b, const float* k) {
  sonnet::Team team(std::max<int64_t>(1, R / BLOCK));
#pragma omp parallel num_threads(team.size())
  {
    int64_t r0, r1;
    split(R, omp_get_thread_num(), omp_get_num_threads(), &r0, &r1);
    fn(y, d, h, o, r0, r1, C, a, b, k);
  }
}

// out = (z - mean) * gamma / sqrt(var + eps) + beta over R rows of one group, z = max(y + h, 0), from the fp32
// batch statistics (fwd_group's, or the native Winograd forward's: _winograd_ffi.cc).
void apply_group(const Kernels& K, const float* y, const float* h, int64_t R, int64_t C, const float* gamma,
                 const float* beta, float eps, const float* mean, const float* var, float* out) {
  std::vector<float> a(C), b(C);
  for (int64_t c = 0; c < C; ++c) {
    const double m = mean[c], inv = 1.0 / std::sqrt((double)var[c] + (double)eps);
    a[c] = (float)(gamma[c] * inv);
    b[c] = (float)(beta[c] - m * gamma[c] * inv);
  }
  apply_all(K.apply_fwd, y, nullptr, h, out, R, C, a.data(), b.data(), nullptr);
}

// One group's forward: mean, var of z = max(y + h, 0) over R rows (sonnet::bn_moments); then apply_group.
void fwd_group(const Kernels& K, const float* y, const float* h, int64_t R, int64_t C, const float* gamma,
               const float* beta, float eps, float* out, float* mean, float* var) {
  std::vector<double> s(C), q(C);
  reduce(K.sums_fwd, y, Dout{}, h, R, C, s.data(), q.data(), nullptr);
  for (int64_t c = 0; c < C; ++c) sonnet::bn_moments(s[c], q[c], R, mean + c, var + c);
  apply_group(K, y, h, R, C, gamma, beta, eps, mean, var, out);
}

// One group's backward, from dout and the cotangents of mean and var (dmean, dvar): dy, dgamma, dbeta and
// dh = sum of dy over the rows, from the first pass's sums: dy = [y + h > 0] (dout a + z b + k), so
// dh = a sum[y+h>0] dout + b sum z + k count[y+h>0].
void bwd_group(const Kernels& K, const float* y, const float* h, const Dout& dout, int64_t R, int64_t C,
               const float* gamma, const float* mean, const float* var, const float* dmean, const float* dvar,
               float eps, float* dy, float* dgamma, float* dbeta, float* dh) {
  std::vector<double> s(C), q(C), x(3 * C);
  reduce(K.sums_bwd, y, dout, h, R, C, s.data(), q.data(), x.data());  // with k > 1 writes dout's sum into dy
  std::vector<float> a(C), b(C), k(C);
  const double n = R ? (double)R : 1.0;
  for (int64_t c = 0; c < C; ++c) {
    const double m = mean[c], inv = 1.0 / std::sqrt((double)var[c] + (double)eps);
    const double db = s[c], dg = inv * (q[c] - m * s[c]);  // sum dout, sum dout xhat
    dbeta[c] = (float)db;
    dgamma[c] = (float)dg;
    const double kk = gamma[c] * inv;
    const double bz = -kk * inv * dg / n + 2.0 * dvar[c] / n;  // the coefficient of (z - mean)
    const double k0 = -kk * db / n + dmean[c] / n - bz * m;
    a[c] = (float)kk;
    b[c] = (float)bz;
    k[c] = (float)k0;
    dh[c] = (float)(kk * x[c] + bz * x[C + c] + k0 * x[2 * C + c]);
  }
  apply_all(K.apply_bwd, y, dout.k > 1 ? dy : dout.d[0], h, dy, R, C, a.data(), b.data(), k.data());  // (in place)
}

// The first conv (conv1): 3x3, one input channel, "same" (zero padding 1), stride 1, of one group: x (N, H, W),
// k (3, 3, C) HWIO, y (N, H, W, C); the fused batch norm of its output follows (Conv1FwdStats, then Apply).
struct Conv1 {
  int64_t n, h, w, c;
};

// Rows `rows` of the zero-padded input around image row r (r - 1, r, r + 1), each w + 2 long.
inline void conv1_padded_rows(const Conv1& g, const float* x, int64_t r, float* buf, const float* out[3]) {
  const int64_t img = r / g.h, hr = r % g.h;
  for (int i = 0; i < 3; ++i) {
    float* row = buf + i * (g.w + 2);
    const int64_t src = hr + i - 1;
    row[0] = row[g.w + 1] = 0.f;
    if (src < 0 || src >= g.h)
      std::fill(row + 1, row + g.w + 1, 0.f);
    else
      std::memcpy(row + 1, x + (img * g.h + src) * g.w, g.w * sizeof(float));
    out[i] = row;
  }
}

// y and the batch statistics (mean, var: sonnet::bn_moments) of z = max(y + h, 0): each image row's fp32 sums are
// kept in double and added in row order, so that the statistics do not depend on the threads.
void conv1_fwd_group(const Kernels& K, const Conv1& g, const float* x, const float* k, const float* h, float* y,
                     float* mean, float* var) {
  const int64_t R = g.n * g.h, C = g.c;
  sonnet::Scratch sc;
  sc.check((size_t)R * 4 * C);  // the rows' sums, in doubles
  std::vector<double> rows((size_t)R * 2 * C);
  {
    sonnet::Team team(std::max<int64_t>(1, R / 8));
    std::vector<float> bufs = sc.floats((size_t)team.size() * (3 * (g.w + 2) + 2 * C));
#pragma omp parallel num_threads(team.size())
    {
      int64_t r0, r1;
      split(R, omp_get_thread_num(), omp_get_num_threads(), &r0, &r1);
      float* buf = bufs.data() + (size_t)omp_get_thread_num() * (3 * (g.w + 2) + 2 * C);
      float *s = buf + 3 * (g.w + 2), *q = s + C;
      const float* xr[3];
      for (int64_t r = r0; r < r1; ++r) {
        conv1_padded_rows(g, x, r, buf, xr);
        K.conv1_fwd(xr, g.w, C, k, h, y + r * g.w * C, s, q);
        double* d = rows.data() + (size_t)r * 2 * C;
        for (int64_t c = 0; c < C; ++c) d[c] = s[c], d[C + c] = q[c];
      }
    }
  }
  for (int64_t c = 0; c < C; ++c) {
    double ss = 0.0, qq = 0.0;
    for (int64_t r = 0; r < R; ++r) ss += rows[(size_t)r * 2 * C + c], qq += rows[(size_t)r * 2 * C + C + c];
    sonnet::bn_moments(ss, qq, R * g.w, mean + c, var + c);
  }
}

// dx (N, H, W) and dk (3, 3, C) from dy (N, H, W, C), in one pass over dy: each image row's fp32 kernel-gradient
// sums are added in double per thread, the threads' in thread order.
void conv1_bwd_group(const Kernels& K, const Conv1& g, const float* x, const float* k, const float* dy, float* dx,
                     float* dk) {
  const int64_t R = g.n * g.h, C = g.c;
  sonnet::Scratch sc;
  sonnet::Team team(std::max<int64_t>(1, R / 8));
  const int nt = team.size();
  std::vector<float> bufs = sc.floats((size_t)nt * (3 * (g.w + 2) + 9 * C));
  const std::vector<float> zero = sc.floats((size_t)g.w * C);  // the rows of dL/dy beyond the image
  sc.check((size_t)nt * 18 * C);
  std::vector<double> acc((size_t)nt * 9 * C, 0.0);
#pragma omp parallel num_threads(nt)
  {
    const int t = omp_get_thread_num();
    int64_t r0, r1;
    split(R, t, omp_get_num_threads(), &r0, &r1);
    float* buf = bufs.data() + (size_t)t * (3 * (g.w + 2) + 9 * C);
    float* part = buf + 3 * (g.w + 2);
    double* mine = acc.data() + (size_t)t * 9 * C;
    const float* xr[3];
    const int64_t row = g.w * C;
    for (int64_t r = r0; r < r1; ++r) {
      conv1_padded_rows(g, x, r, buf, xr);
      const int64_t hr = r % g.h;
      const float* dyr[3] = {hr + 1 < g.h ? dy + (r + 1) * row : nullptr, dy + r * row,
                             hr > 0 ? dy + (r - 1) * row : nullptr};
      K.conv1_bwd(dyr, xr, g.w, C, k, dx + r * g.w, part, zero.data());
      for (int64_t c = 0; c < 9 * C; ++c) mine[c] += part[c];
    }
  }
  for (int64_t c = 0; c < 9 * C; ++c) {
    double v = 0.0;
    for (int i = 0; i < nt; ++i) v += acc[(size_t)i * 9 * C + c];
    dk[c] = (float)v;
  }
}

// 2: AVX-512F, 1: AVX2 + FMA, 0: neither (plain code); SONNET_JAX_WINOGRAD_ISA=avx2 stops at AVX2.
int isa() {
  const char* want = std::getenv("SONNET_JAX_WINOGRAD_ISA");
  const bool only2 = want && std::strcmp(want, "avx2") == 0;
#if SONNET_X86
  if (!only2 && __builtin_cpu_supports("avx512f")) return 2;
  if (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma")) return 1;
#endif
  (void)only2;
  return 0;
}

// Groups and rows of y for per-channel vectors p (G..., C): y's dimensions begin with p's leading ones
// and end with C.
ffi::Error shape(ffi::Span<const int64_t> yd, ffi::Span<const int64_t> pd, int64_t* G, int64_t* R, int64_t* C) {
  if (pd.size() < 1 || yd.size() < pd.size() || yd.back() != pd.back())
    return ffi::Error::InvalidArgument("bn_relu: y must be (G..., rows..., C) and gamma (G..., C)");
  *G = 1;
  for (size_t i = 0; i + 1 < pd.size(); ++i) {
    if (yd[i] != pd[i]) return ffi::Error::InvalidArgument("bn_relu: y's leading (group) axes differ from gamma's");
    *G *= pd[i];
  }
  *C = pd.back();
  int64_t rows = 1;
  for (size_t i = pd.size() - 1; i + 1 < yd.size(); ++i) rows *= yd[i];
  *R = rows;
  return ffi::Error::Success();
}

// A per-channel operand (the conv bias h, ...) has gamma's shape.
ffi::Error same(ffi::Span<const int64_t> hd, ffi::Span<const int64_t> pd, const char* what = "the conv bias") {
  bool eq = hd.size() == pd.size();
  for (size_t i = 0; eq && i < hd.size(); ++i) eq = hd[i] == pd[i];
  return eq ? ffi::Error::Success() : ffi::Error::InvalidArgument(std::string("bn_relu: ") + what + " must have gamma's shape");
}

// The kernels a call with C channels runs on ISA `which` (lowered to the plain ones where the vector
// kernels do not take C); *which gets the one used.
const Kernels& kernels(int* which, int64_t C) {
#if SONNET_X86
  if (*which == 2 && avx512::fits(C)) return kernels_avx512;
  if (*which >= 1 && avx2::fits(C)) return *which = 1, kernels_avx2;
#endif
  *which = 0;
  return kernels_plain;
}

std::atomic<long> calls[3];

ffi::Error Fwd(ffi::Buffer<ffi::F32> y, ffi::Buffer<ffi::F32> h, ffi::Buffer<ffi::F32> gamma,
               ffi::Buffer<ffi::F32> beta, ffi::ResultBuffer<ffi::F32> out, ffi::ResultBuffer<ffi::F32> mean, ffi::ResultBuffer<ffi::F32> var,
               float eps) {
  return sonnet::guarded("bn_relu forward", [&]() -> ffi::Error {
  int64_t G, R, C;
  if (auto e = shape(y.dimensions(), gamma.dimensions(), &G, &R, &C); e.failure()) return e;
  if (auto e = same(h.dimensions(), gamma.dimensions()); e.failure()) return e;
  int which = isa();
  const Kernels& K = kernels(&which, C);
  calls[which]++;
  for (int64_t g = 0; g < G; ++g) {
    const float* yp = y.typed_data() + g * R * C;
    const float *gp = gamma.typed_data() + g * C, *bp = beta.typed_data() + g * C, *hp = h.typed_data() + g * C;
    float *op = out->typed_data() + g * R * C, *mp = mean->typed_data() + g * C, *vp = var->typed_data() + g * C;
    fwd_group(K, yp, hp, R, C, gp, bp, eps, op, mp, vp);
  }
  return ffi::Error::Success();
  });
}

// The forward's elementwise pass alone, from given batch statistics (mean, var: the native Winograd forward's,
// computed where it wrote y).
ffi::Error Apply(ffi::Buffer<ffi::F32> y, ffi::Buffer<ffi::F32> h, ffi::Buffer<ffi::F32> gamma,
                 ffi::Buffer<ffi::F32> beta, ffi::Buffer<ffi::F32> mean, ffi::Buffer<ffi::F32> var,
                 ffi::ResultBuffer<ffi::F32> out, float eps) {
  return sonnet::guarded("bn_relu forward", [&]() -> ffi::Error {
    int64_t G, R, C;
    if (auto e = shape(y.dimensions(), gamma.dimensions(), &G, &R, &C); e.failure()) return e;
    const std::pair<ffi::Buffer<ffi::F32>*, const char*> per_channel[] = {
        {&h, "the conv bias"}, {&beta, "beta"}, {&mean, "the mean"}, {&var, "the variance"}};
    for (const auto& [d, what] : per_channel)
      if (auto e = same(d->dimensions(), gamma.dimensions(), what); e.failure()) return e;
    int which = isa();
    const Kernels& K = kernels(&which, C);
    calls[which]++;
    for (int64_t g = 0; g < G; ++g) {
      const int64_t o = g * R * C, p = g * C;
      apply_group(K, y.typed_data() + o, h.typed_data() + p, R, C, gamma.typed_data() + p, beta.typed_data() + p, eps,
                  mean.typed_data() + p, var.typed_data() + p, out->typed_data() + o);
    }
    return ffi::Error::Success();
  });
}

// dout, dout2, dout3: the output's cotangents, one per use (`cotangents` of them, 1-3; an unused one is a
// placeholder), summed here in that order.
ffi::Error Bwd(ffi::Buffer<ffi::F32> y, ffi::Buffer<ffi::F32> h, ffi::Buffer<ffi::F32> gamma,
               ffi::Buffer<ffi::F32> mean, ffi::Buffer<ffi::F32> var, ffi::Buffer<ffi::F32> dout,
               ffi::Buffer<ffi::F32> dout2, ffi::Buffer<ffi::F32> dout3, ffi::Buffer<ffi::F32> dmean,
               ffi::Buffer<ffi::F32> dvar, ffi::ResultBuffer<ffi::F32> dy, ffi::ResultBuffer<ffi::F32> dgamma,
               ffi::ResultBuffer<ffi::F32> dbeta, ffi::ResultBuffer<ffi::F32> dh, float eps, int64_t cotangents) {
  return sonnet::guarded("bn_relu backward", [&]() -> ffi::Error {
  int64_t G, R, C;
  if (auto e = shape(y.dimensions(), gamma.dimensions(), &G, &R, &C); e.failure()) return e;
  if (auto e = same(h.dimensions(), gamma.dimensions()); e.failure()) return e;
  if (cotangents < 1 || cotangents > 3) return ffi::Error::InvalidArgument("bn_relu: 1 to 3 cotangents");
  const ffi::Buffer<ffi::F32>* douts[3] = {&dout, &dout2, &dout3};
  for (int i = 0; i < cotangents; ++i)
    if (douts[i]->element_count() != y.element_count())
      return ffi::Error::InvalidArgument("bn_relu: each cotangent must have y's shape");
  int which = isa();
  const Kernels& K = kernels(&which, C);
  calls[which]++;
  for (int64_t g = 0; g < G; ++g) {
    const int64_t o = g * R * C, p = g * C;
    const float* hp = h.typed_data() + p;
    float* dhp = dh->typed_data() + p;
    const float* yp = y.typed_data() + o;
    Dout dp;
    dp.k = (int)cotangents;
    for (int i = 0; i < dp.k; ++i) dp.d[i] = douts[i]->typed_data() + o;
    dp.sum = dp.k > 1 ? dy->typed_data() + o : nullptr;
    const float *gp = gamma.typed_data() + p, *mp = mean.typed_data() + p, *vp = var.typed_data() + p;
    const float *dmp = dmean.typed_data() + p, *dvp = dvar.typed_data() + p;
    float *dyp = dy->typed_data() + o, *dgp = dgamma->typed_data() + p, *dbp = dbeta->typed_data() + p;
    bwd_group(K, yp, hp, dp, R, C, gp, mp, vp, dmp, dvp, eps, dyp, dgp, dbp, dhp);
  }
  return ffi::Error::Success();
  });
}

// The first conv's groups and geometry: x (G..., N, H, W, 1), k (G..., 3, 3, 1, C), y-like (G..., N, H, W, C) and
// per-channel p (G..., C) (or null).
ffi::Error conv1_shape(ffi::Span<const int64_t> xd, ffi::Span<const int64_t> kd, ffi::Span<const int64_t> yd,
                       int64_t* G, Conv1* g) {
  if (kd.size() < 4 || kd[kd.size() - 4] != 3 || kd[kd.size() - 3] != 3 || kd[kd.size() - 2] != 1)
    return ffi::Error::InvalidArgument("conv1: the kernel must be (G..., 3, 3, 1, C)");
  const size_t lead = kd.size() - 4;
  if (xd.size() != lead + 4 || xd.back() != 1 || yd.size() != xd.size())
    return ffi::Error::InvalidArgument("conv1: x must be (G..., N, H, W, 1) and y (G..., N, H, W, C)");
  *G = 1;
  for (size_t i = 0; i < lead; ++i) {
    if (xd[i] != kd[i] || yd[i] != kd[i]) return ffi::Error::InvalidArgument("conv1: the group axes differ");
    *G *= kd[i];
  }
  *g = {xd[lead], xd[lead + 1], xd[lead + 2], kd.back()};
  for (int i = 0; i < 3; ++i)
    if (yd[lead + i] != xd[lead + i]) return ffi::Error::InvalidArgument("conv1: y must have x's N, H and W");
  if (yd.back() != g->c) return ffi::Error::InvalidArgument("conv1: y must have the kernel's output channels");
  return ffi::Error::Success();
}

std::atomic<long> conv1_calls[3];

// y = conv1(x, k) and the fused batch norm's mean and var of z = max(y + h, 0) per group and channel (h: the conv
// bias), the values Fwd computes from y, without its pass over y.
ffi::Error Conv1FwdStats(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> k, ffi::Buffer<ffi::F32> h,
                         ffi::ResultBuffer<ffi::F32> y, ffi::ResultBuffer<ffi::F32> mean,
                         ffi::ResultBuffer<ffi::F32> var) {
  return sonnet::guarded("conv1 forward", [&]() -> ffi::Error {
    int64_t G;
    Conv1 g;
    if (auto e = conv1_shape(x.dimensions(), k.dimensions(), y->dimensions(), &G, &g); e.failure()) return e;
    if (h.element_count() != G * g.c || mean->element_count() != G * g.c || var->element_count() != G * g.c)
      return ffi::Error::InvalidArgument("conv1: the bias, mean and variance must be (G..., C)");
    int which = isa();
    const Kernels& K = kernels(&which, g.c);
    conv1_calls[which]++;
    const int64_t xs = g.n * g.h * g.w, ys = xs * g.c;
    for (int64_t i = 0; i < G; ++i)
      conv1_fwd_group(K, g, x.typed_data() + i * xs, k.typed_data() + i * 9 * g.c, h.typed_data() + i * g.c,
                      y->typed_data() + i * ys, mean->typed_data() + i * g.c, var->typed_data() + i * g.c);
    return ffi::Error::Success();
  });
}

// dx and dk of conv1 from dL/dy, one pass over dy.
ffi::Error Conv1Bwd(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> k, ffi::Buffer<ffi::F32> dy,
                    ffi::ResultBuffer<ffi::F32> dx, ffi::ResultBuffer<ffi::F32> dk) {
  return sonnet::guarded("conv1 backward", [&]() -> ffi::Error {
    int64_t G;
    Conv1 g;
    if (auto e = conv1_shape(x.dimensions(), k.dimensions(), dy.dimensions(), &G, &g); e.failure()) return e;
    if (dx->element_count() != x.element_count() || dk->element_count() != k.element_count())
      return ffi::Error::InvalidArgument("conv1: dx and dk must have x's and the kernel's shapes");
    int which = isa();
    const Kernels& K = kernels(&which, g.c);
    conv1_calls[which]++;
    const int64_t xs = g.n * g.h * g.w, ys = xs * g.c;
    for (int64_t i = 0; i < G; ++i)
      conv1_bwd_group(K, g, x.typed_data() + i * xs, k.typed_data() + i * 9 * g.c, dy.typed_data() + i * ys,
                      dx->typed_data() + i * xs, dk->typed_data() + i * 9 * g.c);
    return ffi::Error::Success();
  });
}

}  // namespace bnrelu

XLA_FFI_DEFINE_HANDLER_SYMBOL(SonnetConv1FwdStats, bnrelu::Conv1FwdStats,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()  // x
                                  .Arg<ffi::Buffer<ffi::F32>>()  // k
                                  .Arg<ffi::Buffer<ffi::F32>>()  // h
                                  .Ret<ffi::Buffer<ffi::F32>>()  // y
                                  .Ret<ffi::Buffer<ffi::F32>>()  // mean
                                  .Ret<ffi::Buffer<ffi::F32>>());  // var

XLA_FFI_DEFINE_HANDLER_SYMBOL(SonnetConv1Bwd, bnrelu::Conv1Bwd,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()  // x
                                  .Arg<ffi::Buffer<ffi::F32>>()  // k
                                  .Arg<ffi::Buffer<ffi::F32>>()  // dy
                                  .Ret<ffi::Buffer<ffi::F32>>()  // dx
                                  .Ret<ffi::Buffer<ffi::F32>>());  // dk

XLA_FFI_DEFINE_HANDLER_SYMBOL(SonnetBnReluFwd, bnrelu::Fwd,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<float>("eps"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(SonnetBnReluApply, bnrelu::Apply,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()  // y
                                  .Arg<ffi::Buffer<ffi::F32>>()  // h
                                  .Arg<ffi::Buffer<ffi::F32>>()  // gamma
                                  .Arg<ffi::Buffer<ffi::F32>>()  // beta
                                  .Arg<ffi::Buffer<ffi::F32>>()  // mean
                                  .Arg<ffi::Buffer<ffi::F32>>()  // var
                                  .Ret<ffi::Buffer<ffi::F32>>()  // out
                                  .Attr<float>("eps"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(SonnetBnReluBwd, bnrelu::Bwd,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()  // y
                                  .Arg<ffi::Buffer<ffi::F32>>()  // h
                                  .Arg<ffi::Buffer<ffi::F32>>()  // gamma
                                  .Arg<ffi::Buffer<ffi::F32>>()  // mean
                                  .Arg<ffi::Buffer<ffi::F32>>()  // var
                                  .Arg<ffi::Buffer<ffi::F32>>()  // dout
                                  .Arg<ffi::Buffer<ffi::F32>>()  // dout2
                                  .Arg<ffi::Buffer<ffi::F32>>()  // dout3
                                  .Arg<ffi::Buffer<ffi::F32>>()  // dmean
                                  .Arg<ffi::Buffer<ffi::F32>>()  // dvar
                                  .Ret<ffi::Buffer<ffi::F32>>()  // dy
                                  .Ret<ffi::Buffer<ffi::F32>>()  // dgamma
                                  .Ret<ffi::Buffer<ffi::F32>>()  // dbeta
                                  .Ret<ffi::Buffer<ffi::F32>>()  // dh
                                  .Attr<float>("eps")
                                  .Attr<int64_t>("cotangents"));

// Forward and backward calls so far, per kernel ISA (2: AVX-512F, 1: AVX2 + FMA, 0: plain).
extern "C" long sonnet_bnrelu_isa_calls(int which) { return bnrelu::calls[which < 0 || which > 2 ? 0 : which].load(); }

// The first conv's forward and backward calls so far, per kernel ISA (as sonnet_bnrelu_isa_calls).
extern "C" long sonnet_conv1_isa_calls(int which) {
  return bnrelu::conv1_calls[which < 0 || which > 2 ? 0 : which].load();
}
