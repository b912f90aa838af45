// Native strided convs: 3x3, stride 2, VALID, fp32, NHWC x (N, H, W, Ci), HWIO kernel (3, 3, Ci, Co), y (N, Ho, Wo,
// Co), Ci and Co multiples of 16: the SoNNET's `conv_ar` / `conv_cr` (32w -> 16w channels). Forward, input gradient
// and kernel gradient, each a register-blocked FMA kernel whose addressing is the im2col (nothing gathered or
// copied but one dL/dy row per dx row). oneDNN 3.2 runs these convs with its older direct kernels (jit:avx512_core
// on AVX-512, jit:avx2 on AVX2); _onednn_conv.cc takes these instead where they fit and measured faster
// (SONNET_JAX_NATIVE_STRIDED).
// The vector code (_strided_simd.h) is compiled per instruction set next to the Winograd kernels' (_winograd.h:
// AVX2 + FMA, AVX-512F; the caller picks one with wino::choose_isa).
#pragma once
#include <atomic>
#include <cstdint>
#include <cstring>

#include "_winograd.h"

namespace wino {
struct SGeo {
  int64_t n, h, w, ci, co, ho, wo;  // x n x h x w x ci, y n x ho x wo x co
};
// One tap of an input-gradient column phase (_strided_simd.h, sdgrad_block)
struct STap {
  const float* dy;  // the dL/dy row, copied with a zero pixel at both ends: this points at pixel 0
  const float* kt;  // the tap's kernel, transposed: co x ci
  int64_t shift;    // the dL/dy pixel of the phase's pixel c: c - shift
};
}  // namespace wino

#define WINO_SIMD_HEADER "_strided_simd.h"
#include "_per_isa.h"

namespace wino {

// native strided passes run in this process, per ISA ([0] AVX2, [1] AVX-512) and pass (fwd, dgrad, wgrad)
inline std::atomic<long> strided_calls[2][3];

// Whether these kernels compute a conv of these dimensions (both channel counts multiples of 16, which every ISA's
// vectors divide; an output of at least one pixel)
inline bool strided_fits(int64_t kh, int64_t kw, int64_t sh, int64_t sw, int64_t ci, int64_t co, int64_t ho,
                         int64_t wo) {
  return kh == 3 && kw == 3 && sh == 2 && sw == 2 && ci > 0 && co > 0 && ci % 16 == 0 && co % 16 == 0 && ho > 0 &&
         wo > 0;
}

inline void strided_fwd(const SGeo& g, const float* x, const float* k, float* y, int isa, int nth) {
  strided_calls[isa == ISA_AVX512][0].fetch_add(1);
  // runs of contiguous output rows, 4 per thread: the kernel prefetches the next row's input, and the threads write
  // far apart (into freshly faulted pages, threads that write the same huge page wait for one another's fault)
  const int64_t rows = g.n * g.ho, run = std::max<int64_t>(1, rows / (4 * nth));
#pragma omp parallel for schedule(dynamic, run) num_threads(nth)
  for (int64_t r = 0; r < rows; r++) {
    if (isa == ISA_AVX512)
      avx512::sfwd_row(g, x, k, y, r / g.ho, r % g.ho);
    else
      avx2::sfwd_row(g, x, k, y, r / g.ho, r % g.ho);
  }
}

// The floats strided_dgrad's scratch takes: the transposed kernel, then nth threads' two padded dL/dy rows.
inline int64_t strided_dgrad_row(const SGeo& g) { return (g.wo + 2) * g.co; }
inline size_t strided_dgrad_floats(const SGeo& g, int nth) {
  return (size_t)9 * g.ci * g.co + (size_t)nth * 2 * strided_dgrad_row(g);
}

// dx from dy = dL/dy and the kernel; scratch: strided_dgrad_floats(g, nth), taken by the caller. dx is written with
// plain stores: into freshly faulted pages (XLA's temporaries) streaming stores took 1.7x the time (the kernel's
// zeroing leaves the lines in cache, which a streaming store must then evict).
inline void strided_dgrad(const SGeo& g, const float* dy, const float* k, float* dx, int isa, int nth,
                          float* scratch) {
  strided_calls[isa == ISA_AVX512][1].fetch_add(1);
  const int64_t C = g.ci, O = g.co, RW = strided_dgrad_row(g);
  float* kt = scratch;  // kt[tap][co][ci] = k[tap][ci][co]
  for (int t = 0; t < 9; t++)
    for (int64_t c = 0; c < C; c++)
      for (int64_t o = 0; o < O; o++) kt[(t * O + o) * C + c] = k[(t * C + c) * O + o];
  float* rows_all = scratch + 9 * C * O;
  std::memset(rows_all, 0, sizeof(float) * nth * 2 * RW);  // the pad pixels, -1 and wo, stay zero
  // runs of contiguous dx rows, 4 per thread: the threads write far apart (as strided_fwd)
  const int64_t units = g.n * g.h, run = std::max<int64_t>(1, units / (4 * nth));
#pragma omp parallel num_threads(nth)
  {
    float* mine = rows_all + (size_t)omp_get_thread_num() * 2 * RW;
#pragma omp for schedule(dynamic, run)
    for (int64_t u = 0; u < units; u++) {
      const int64_t n = u / g.h, yy = u % g.h;
      float* dxrow = dx + (n * g.h + yy) * g.w * C;
      const float* src[2];
      int trow[2], nr = 0;
      for (int i = (int)(yy % 2); i < 3; i += 2) {  // the kernel rows that reach dx row yy: yy = 2 oy + i
        const int64_t oy = (yy - i) / 2;
        if (oy < 0 || oy >= g.ho) continue;
        float* pr = mine + nr * RW + O;  // pixel 0
        std::memcpy(pr, dy + (n * g.ho + oy) * g.wo * O, sizeof(float) * g.wo * O);
        src[nr] = pr;
        trow[nr++] = i;
      }
      if (nr == 0) {  // no tap reaches this row (VALID's last row)
        std::memset(dxrow, 0, sizeof(float) * g.w * C);
        continue;
      }
      for (int b = 0; b < 2; b++) {  // dx columns 2 c + b: the kernel columns j = b, b + 2 (dy pixel c - (j - b) / 2)
        STap taps[4];
        int nt = 0;
        for (int q = 0; q < nr; q++)
          for (int j = b; j < 3; j += 2) taps[nt++] = {src[q], kt + (trow[q] * 3 + j) * O * C, (j - b) / 2};
        if (isa == ISA_AVX512)
          avx512::sdgrad_phase(g, taps, nt, dxrow, b);
        else
          avx2::sdgrad_phase(g, taps, nt, dxrow, b);
      }
    }
  }
}

// The kernel gradient's rows of dL/dy are summed in STRIDED_CHUNKS contiguous runs, each into its own accumulator,
// and the runs' sums added in run order: the same bits whatever the threads and whoever took which run.
constexpr int64_t STRIDED_CHUNKS = 16;
inline size_t strided_wgrad_floats(const SGeo& g) { return (size_t)STRIDED_CHUNKS * 9 * g.ci * g.co; }

// dk from x and dy = dL/dy; acc: strided_wgrad_floats(g), taken by the caller
inline void strided_wgrad(const SGeo& g, const float* x, const float* dy, float* dk, int isa, int nth, float* acc) {
  strided_calls[isa == ISA_AVX512][2].fetch_add(1);
  const int64_t rows = g.n * g.ho, S = 9 * g.ci * g.co, nc = std::min<int64_t>(STRIDED_CHUNKS, rows);
  std::memset(acc, 0, sizeof(float) * nc * S);
#pragma omp parallel for schedule(dynamic, 1) num_threads(nth)
  for (int64_t ch = 0; ch < nc; ch++)
    for (int64_t r = rows * ch / nc; r < rows * (ch + 1) / nc; r++) {
      if (isa == ISA_AVX512)
        avx512::swgrad_row(g, x, dy, acc + ch * S, r / g.ho, r % g.ho);
      else
        avx2::swgrad_row(g, x, dy, acc + ch * S, r / g.ho, r % g.ho);
    }
  const int64_t C = g.ci, O = g.co;  // acc: [tap][co][ci]; dk: [tap][ci][co]
  for (int64_t t = 0; t < 9; t++)
    for (int64_t c = 0; c < C; c++)
      for (int64_t o = 0; o < O; o++) {
        const int64_t e = (t * O + o) * C + c;
        float s = acc[e];
        for (int64_t ch = 1; ch < nc; ch++) s += acc[ch * S + e];
        dk[(t * C + c) * O + o] = s;
      }
}

}  // namespace wino
