// Winograd F(m x m, 3x3) convolutions, m = 2, 4 or 6 (forward, input gradient, kernel gradient), fp32,
// one image batch: x (N, H, W, Ci) NHWC, kernel (3, 3, Ci, Co) HWIO, y (N, Ho, Wo, Co), stride 1,
// any top/left pads (rows and columns outside the image read as zero). Included by
// _winograd_ffi.cc, which exposes it as XLA FFI handlers (conv impl "winograd_native",
// sonnet_jax/ops/onednn.py). Lavin and Gray 2016: Y = A^T [(G k G^T) (.) (B^T d B)] A per m x m
// output tile, with a = m + 2 input rows and columns per tile and a^2 transform points. The tiles
// (image, tile row, tile column, flattened) are cut into blocks of tb; per block and OpenMP thread:
// the input transform into V[a^2][tb][Ci] (cache-resident), one GEMM M[p] = V[p] U[p] per point
// with a register-blocked FMA kernel, the output transform back to pixels. The input gradient is
// the same forward on dL/dy with the kernel flipped in space and Ci, Co swapped; the kernel
// gradient sums dU[p] += V[p]^T (A dY A^T)[p] per thread and maps dU back with G^T dU G.
//
// The vector code (_winograd_simd.h) is compiled twice into one library (_per_isa.h), per function for its
// instruction set (#pragma GCC target): wino::avx2 (8-lane AVX2 + FMA, a 6 x 16 GEMM kernel) and
// wino::avx512 (16-lane AVX-512F, a 12 x 32 GEMM kernel in the 32 zmm registers). The caller picks
// one with choose_isa (the CPU's flags, SONNET_JAX_WINOGRAD_ISA) and passes it to fwd / wgrad;
// nothing is emulated. Needs Ci and Co in multiples of 16.
#pragma once
#include <immintrin.h>
#include <omp.h>

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <vector>

namespace wino {

struct Geo {
  int64_t n, h, w, ci, co, ho, wo, pt, pl;  // input n x h x w x ci, output n x ho x wo x co, pads top/left
  int m;                                    // output tile size: 2, 4 or 6
  int tbk = 0;                              // tiles per block (choose_tb); 0: the default of m
  bool pf = true;                           // software prefetch of the next tile's input (choose_prefetch)
  int64_t th() const { return (ho + m - 1) / m; }
  int64_t tw() const { return (wo + m - 1) / m; }
  int64_t tiles() const { return n * th() * tw(); }
  int a() const { return m + 2; }
  int points() const { return a() * a(); }
  // tiles per block: the block's V and M stay in L2; the caller sets tbk (choose_tb) before it sizes the
  // threads' scratch (work_floats), which the kernels then cut with the same tb()
  int tb() const { return tbk > 0 ? tbk : m == 4 ? 24 : 36; }
  // floats between the point planes of V and of M: one cache line more than a plane, so that a tile's a^2
  // points do not fall in a few L1 sets (at 64 channels and 36 tiles the planes would lie 9 KiB apart, and
  // the 64 points of F(6x6) in 4 of the L1's 64 sets)
  static constexpr int64_t PLANE_PAD = 16;
  int64_t vstride() const { return (int64_t)tb() * ci + PLANE_PAD; }
  int64_t mstride() const { return (int64_t)tb() * co + PLANE_PAD; }
  size_t work_floats() const { return (size_t)points() * (vstride() + mstride()); }  // one thread's V and M
};

// A conv's input as the sum of its addends, read where the input transform reads the input (the sum is never
// written): x alone; x + x2; or (xb + x) + x2, xb one channel broadcast over x's (the SoNNET's b0 and c0). x2 has
// x's shape, xb x's with one channel. The sums round as the same sums in XLA do (fp32, in this order).
struct Src {
  const float* x = nullptr;
  const float* x2 = nullptr;
  const float* xb = nullptr;
  Src() = default;
  Src(const float* x_) : x(x_) {}  // NOLINT: x alone
  Src(const float* x_, const float* x2_, const float* xb_) : x(x_), x2(x2_), xb(xb_) {}
  // the addends of group i, of x_size floats each (xb: x_size / ci)
  Src group(int64_t i, int64_t x_size, int64_t ci) const {
    return {x + i * x_size, x2 ? x2 + i * x_size : nullptr, xb ? xb + i * (x_size / ci) : nullptr};
  }
};

inline void tile_of(const Geo& g, int64_t id, int64_t* b, int64_t* ty, int64_t* tx) {
  const int64_t per = g.th() * g.tw(), r = id % per;
  *b = id / per;
  *ty = r / g.tw();
  *tx = r % g.tw();
}

// G (a x 3) of F(m, 3), in double
inline const double* gmat(int m) {
  static const double g2[4 * 3] = {1, 0, 0, .5, .5, .5, .5, -.5, .5, 0, 0, 1};
  static const double g4[6 * 3] = {1. / 4,  0,        0,       -1. / 6, -1. / 6, -1. / 6,
                                   -1. / 6, 1. / 6,   -1. / 6, 1. / 24, 1. / 12, 1. / 6,
                                   1. / 24, -1. / 12, 1. / 6,  0,       0,       1};
  // F(6, 3), the points 0, 1, -1, 2, -2, 1/2, -1/2 and infinity (Lavin and Gray 2016; NNPACK's 8x8 tiles)
  static const double g6[8 * 3] = {1,          0,          0,         -2. / 9,   -2. / 9,  -2. / 9,
                                   -2. / 9,    2. / 9,     -2. / 9,   1. / 90,   1. / 45,  2. / 45,
                                   1. / 90,    -1. / 45,   2. / 45,   32. / 45,  16. / 45, 8. / 45,
                                   32. / 45,   -16. / 45,  8. / 45,   0,         0,        1};
  return m == 2 ? g2 : m == 4 ? g4 : g6;
}

}  // namespace wino

#define WINO_SIMD_HEADER "_winograd_simd.h"
#include "_per_isa.h"

namespace wino {

constexpr int ISA_AVX2 = 256, ISA_AVX512 = 512;
inline std::atomic<long> isa_calls[2];  // native Winograd calls run per ISA in this process: [0] AVX2, [1] AVX-512

// The kernels' ISA for this call: SONNET_JAX_WINOGRAD_ISA = auto (default: AVX-512F where the CPU has it,
// else AVX2 + FMA) | avx512 | avx2, read at each call. 0 with *why set where it cannot run here.
inline int choose_isa(const char** why) {
  const char* env = std::getenv("SONNET_JAX_WINOGRAD_ISA");
  const bool has512 = __builtin_cpu_supports("avx512f");
  const bool has2 = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
  if (env == nullptr || !*env || !std::strcmp(env, "auto")) {
    if (has512) return ISA_AVX512;
    if (has2) return ISA_AVX2;
    *why = "the CPU lacks AVX2 + FMA";
    return 0;
  }
  if (!std::strcmp(env, "avx512")) {
    if (has512) return ISA_AVX512;
    *why = "SONNET_JAX_WINOGRAD_ISA=avx512 but the CPU lacks AVX-512F";
    return 0;
  }
  if (!std::strcmp(env, "avx2")) {
    if (has2) return ISA_AVX2;
    *why = "SONNET_JAX_WINOGRAD_ISA=avx2 but the CPU lacks AVX2 + FMA";
    return 0;
  }
  *why = "SONNET_JAX_WINOGRAD_ISA is not one of auto, avx512, avx2";
  return 0;
}

// The tiles per block of a call, read at each call: SONNET_JAX_WINOGRAD_TB = N (a positive multiple of the
// ISA's GEMM register block, 12 rows for AVX-512, 6 for AVX2, at most TB_MAX), else the measured default:
// F(2x2) 36 (a 2-core Zen 3 EPYC); F(4x4) 36 on the AVX-512 kernels for 64 -> 64 and 32 -> 32 channels and
// 24 elsewhere (a 2-core Zen 5 EPYC, family 26 model 2: 36 beat 24 by about 8 % per conv at 64 channels;
// at 32 the w = 1 training step took 0.97x the time with 36; 48 was worse at both); F(6x6) 36 (the same Zen 5;
// with padded planes, Geo::PLANE_PAD, 24, 48 and 72 were no better). 0 with *why set where the setting is refused.
constexpr int TB_MAX = 240;
inline int choose_tb(const Geo& g, int isa, const char** why) {
  const char* env = std::getenv("SONNET_JAX_WINOGRAD_TB");
  if (env == nullptr || !*env) {
    if (g.m == 4 && isa == ISA_AVX512 && g.ci == g.co && (g.ci == 64 || g.ci == 32)) return 36;
    Geo d = g;
    d.tbk = 0;
    return d.tb();  // the default of m
  }
  char* end = nullptr;
  const long v = std::strtol(env, &end, 10);
  const int rb = isa == ISA_AVX512 ? avx512::RB : avx2::RB;
  if (*end || v <= 0 || v > TB_MAX || v % rb) {
    *why = isa == ISA_AVX512
               ? "SONNET_JAX_WINOGRAD_TB is not a multiple of 12 (the AVX-512 kernels' register block) in 12..240"
               : "SONNET_JAX_WINOGRAD_TB is not a multiple of 6 (the AVX2 kernels' register block) in 6..240";
    return 0;
  }
  return (int)v;
}
inline std::atomic<int> last_tb{0};  // the tiles per block of the last native Winograd pass in this process

// Whether a call's transforms prefetch the next tile's input, read at each call: SONNET_JAX_WINOGRAD_PREFETCH = 1
// (or unset) | 0. The input and dL/dy transforms read each tile's window from memory (the tensors are far larger
// than the caches) and the hardware prefetchers do not run ahead of their 8 (6) row streams: with the next
// window's new columns prefetched into L1, direct calls at 32 -> 32 channels, B = 32, 2 threads (a 2-core Zen 5
// EPYC, family 26 model 2, a loaded host) took 0.87-0.95x the time without (backward) and 0.93x (forward of one
// input) to 1.00x (of two addends); the training step, within its noise (docs/models.md).
// Returns 0 (refused, *why set), 1 (off) or 2 (on).
inline int choose_prefetch(const char** why) {
  const char* env = std::getenv("SONNET_JAX_WINOGRAD_PREFETCH");
  if (env == nullptr || !*env || !std::strcmp(env, "1")) return 2;
  if (!std::strcmp(env, "0")) return 1;
  *why = "SONNET_JAX_WINOGRAD_PREFETCH is not 0 or 1";
  return 0;
}
inline std::atomic<int> last_pf{-1};  // whether the last native Winograd pass prefetched (1, 0; -1: none ran yet)

// U[p][i][o] = (G k G^T)[p] of k[a][b][ci][co]; flip: of k[2-a][2-b][o][i] (the input gradient's kernel), in
// double, on nth threads, by the code of isa (WINO_NS::kernel_transform)
inline void kernel_transform(const float* k, int64_t ci, int64_t co, bool flip, int m, float* U, int nth, int isa) {
  if (isa == ISA_AVX512)
    avx512::kernel_transform(k, ci, co, flip, m, U, nth);
  else
    avx2::kernel_transform(k, ci, co, flip, m, U, nth);
}

// dk = G^T (sum of the nth per-thread accumulators dU, each a^2 x S) G, by the code of isa
inline void kernel_from_dU(int m, int64_t S, int nth, const float* dU, float* dk, int isa) {
  if (isa == ISA_AVX512)
    avx512::kernel_from_dU(m, S, nth, dU, dk);
  else
    avx2::kernel_from_dU(m, S, nth, dU, dk);
}

// fwd_t<m, STATS> for g.m, by the kernels of isa
template <bool STATS>
inline void fwd_any(const Geo& g, const Src& x, const float* U, float* y, int isa, int nth, float* work,
                    const float* h, double* bstats, float* bs) {
  isa_calls[isa == ISA_AVX512].fetch_add(1);
  last_tb.store(g.tb());
  last_pf.store(g.pf);
  if (isa == ISA_AVX512)
    g.m == 6   ? avx512::fwd_t<6, STATS>(g, x, U, y, nth, work, h, bstats, bs)
    : g.m == 4 ? avx512::fwd_t<4, STATS>(g, x, U, y, nth, work, h, bstats, bs)
               : avx512::fwd_t<2, STATS>(g, x, U, y, nth, work, h, bstats, bs);
  else
    g.m == 6   ? avx2::fwd_t<6, STATS>(g, x, U, y, nth, work, h, bstats, bs)
    : g.m == 4 ? avx2::fwd_t<4, STATS>(g, x, U, y, nth, work, h, bstats, bs)
               : avx2::fwd_t<2, STATS>(g, x, U, y, nth, work, h, bstats, bs);
}

// y = conv(x, U), U from kernel_transform with the same m, by the kernels of isa (choose_isa), on nth
// threads; work: nth * g.work_floats() floats taken by the caller
inline void fwd(const Geo& g, const Src& x, const float* U, float* y, int isa, int nth, float* work) {
  fwd_any<false>(g, x, U, y, isa, nth, work, nullptr, nullptr, nullptr);
}

// fwd, and the batch norm's statistics of z = max(y + h, 0) (h: the conv bias, g.co floats) over y's pixels: sum z
// and sum z^2 per channel into s and q (g.co doubles each), the blocks' sums added in block order (the same
// whichever threads took which block). bstats: stats_doubles(g) doubles, bs: nth * 2 g.co floats, both taken by
// the caller.
inline size_t stats_doubles(const Geo& g) { return (size_t)((g.tiles() + g.tb() - 1) / g.tb()) * 2 * g.co; }
inline void fwd_stats(const Geo& g, const Src& x, const float* U, float* y, const float* h, double* s, double* q,
                      int isa, int nth, float* work, double* bstats, float* bs) {
  fwd_any<true>(g, x, U, y, isa, nth, work, h, bstats, bs);
  const int64_t C = g.co, nb = (int64_t)(stats_doubles(g) / (2 * C));
  std::fill(s, s + C, 0.0);
  std::fill(q, q + C, 0.0);
  for (int64_t blk = 0; blk < nb; blk++)
    for (int64_t c = 0; c < C; c++) {
      s[c] += bstats[blk * 2 * C + c];
      q[c] += bstats[blk * 2 * C + C + c];
    }
}

// The floats wgrad's per-thread accumulators take: nth * a^2 * ci * co.
inline size_t wgrad_acc_floats(const Geo& g, int nth) { return (size_t)nth * g.points() * g.ci * g.co; }

// dk[a][b][ci][co] = d loss / d k from x and dy = d loss / d y, by the kernels of isa, on nth threads;
// dU: wgrad_acc_floats zeroed floats, work: nth * g.work_floats(), both taken by the caller
inline void wgrad(const Geo& g, const Src& x, const float* dy, float* dk, int isa, int nth, float* dU, float* work) {
  isa_calls[isa == ISA_AVX512].fetch_add(1);
  last_tb.store(g.tb());
  last_pf.store(g.pf);
  if (isa == ISA_AVX512)
    g.m == 6   ? avx512::wgrad_t<6>(g, x, dy, dU, nth, work)
    : g.m == 4 ? avx512::wgrad_t<4>(g, x, dy, dU, nth, work)
               : avx512::wgrad_t<2>(g, x, dy, dU, nth, work);
  else
    g.m == 6   ? avx2::wgrad_t<6>(g, x, dy, dU, nth, work)
    : g.m == 4 ? avx2::wgrad_t<4>(g, x, dy, dU, nth, work)
               : avx2::wgrad_t<2>(g, x, dy, dU, nth, work);
  kernel_from_dU(g.m, g.ci * g.co, nth, dU, dk, isa);
}

// dx and dk of one conv in one sweep (WINO_NS::bwd_t): gw the kernel gradient's geometry (x -> dy), gd the
// input gradient's (dy -> dx, as for fwd with the flipped kernel), Uf = kernel_transform(k, flip); dU:
// wgrad_acc_floats(gw) zeroed floats, work: nth * bwd_work_floats(gw, gd), both taken by the caller
inline size_t bwd_work_floats(const Geo& gw, const Geo& gd) { return avx512::bwd_work_floats(gw, gd); }
inline void bwd(const Geo& gw, const Geo& gd, const Src& x, const float* dy, const float* Uf, float* dx, float* dk,
                int isa, int nth, float* dU, float* work) {
  isa_calls[isa == ISA_AVX512].fetch_add(1);
  last_tb.store(gw.tb());
  last_pf.store(gw.pf);  // gd's is the same call's setting
  if (isa == ISA_AVX512)
    gw.m == 6   ? avx512::bwd_t<6>(gw, gd, x, dy, Uf, dx, dU, nth, work)
    : gw.m == 4 ? avx512::bwd_t<4>(gw, gd, x, dy, Uf, dx, dU, nth, work)
                : avx512::bwd_t<2>(gw, gd, x, dy, Uf, dx, dU, nth, work);
  else
    gw.m == 6   ? avx2::bwd_t<6>(gw, gd, x, dy, Uf, dx, dU, nth, work)
    : gw.m == 4 ? avx2::bwd_t<4>(gw, gd, x, dy, Uf, dx, dU, nth, work)
                : avx2::bwd_t<2>(gw, gd, x, dy, Uf, dx, dU, nth, work);
  kernel_from_dU(gw.m, gw.ci * gw.co, nth, dU, dk, isa);
}

}  // namespace wino
