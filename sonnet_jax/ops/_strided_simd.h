// The vector half of the native strided convs (_strided.h): 3x3, stride 2, VALID, fp32, NHWC / HWIO, the
// SoNNET's `conv_ar` / `conv_cr`. Included by _strided.h once per instruction set, after _winograd.h has included
// _winograd_simd.h for it (whose vf wrappers, W and RB it uses), in namespace wino::WINO_NS. No include guard on
// purpose.
//
// Each pass is a register-blocked FMA kernel with the im2col implicit in its addressing (nothing gathered):
// - forward: up to FR1 output pixels of a row (FR2 at two vectors of output channels), summed over the 9 taps x Cin,
//   each input pixel broadcast once for the taps of a kernel row that read it;
// - input gradient: one dx row per work unit, its even and odd columns in turn (each a stride-1 correlation of a
//   dL/dy row, copied with a zero pixel at both ends, with the taps of that column phase); rows no tap reaches
//   are written as zeros;
// - kernel gradient: WR output channels x 2 vectors of input channels x the 3 taps of a kernel row, summed over a
//   dL/dy row's pixels, into the accumulator of the run of rows (_strided.h: fixed runs, added in run order).
namespace wino {
namespace WINO_NS {

template <int R, int NV>
inline void szero(vf (&acc)[R][NV]) {
#pragma GCC unroll 24
  for (int r = 0; r < R; r++)
#pragma GCC unroll 2
    for (int v = 0; v < NV; v++) acc[r][v] = vzero();
}

// The register blocks: output pixels (forward) per 1 or 2 vectors of output channels, and output channels (kernel
// gradient) per 2 vectors of input channels, as many accumulators as the vector registers hold beside the operands
#if WINO_W == 16
constexpr int FR1 = 24, FR2 = 12, WR = 4;
#else
constexpr int FR1 = 10, FR2 = 4, WR = 1;
#endif

// Forward: R pixels (ox0 ..) of output row (n, oy), output channels [c0, c0 + NV W). Per kernel row and input
// channel, each input pixel 2 ox0 + q is broadcast once for the taps that read it: even q for taps 0 and 2 (output
// pixels q / 2 and q / 2 - 1), odd q for tap 1.
template <int R, int NV>
inline void sfwd_block(const SGeo& g, const float* x, const float* k, float* y, int64_t n, int64_t oy, int64_t ox0,
                       int64_t c0) {
  vf acc[R][NV];
  szero(acc);
  const int64_t C = g.ci, O = g.co, T = C * O;
  // Software prefetch: the x reads are a broadcast per input channel of 2 R + 1 pixels (lines 128 B apart at 32
  // channels), which the hardware prefetchers do not run ahead of: the next output row's two new input rows into
  // L2, the next kernel row's span into L1. On a 2-core Zen 5 EPYC, B = 32 (direct calls, interleaved, median of
  // per-round ratios): 0.77x the time without at 32 -> 16 channels (60 rounds), 0.76x at 64 -> 32 (30).
  if (c0 == 0 && 2 * oy + 4 < g.h)
    for (int i = 3; i < 5; i++) {
      const char* p = (const char*)(x + ((n * g.h + 2 * oy + i) * g.w + 2 * ox0) * C);
      for (int64_t off = 0; off < 2 * R * C * 4; off += 64) _mm_prefetch(p + off, _MM_HINT_T1);
    }
  for (int i = 0; i < 3; i++) {
    const float* row = x + ((n * g.h + 2 * oy + i) * g.w + 2 * ox0) * C;
    if (i < 2) {
      const char* p = (const char*)(row + g.w * C);
      for (int64_t off = 0; off < (2 * R + 1) * C * 4; off += 64) _mm_prefetch(p + off, _MM_HINT_T0);
    }
    const float* kr = k + i * 3 * T + c0;
    for (int64_t ci = 0; ci < C; ci++) {
      vf b0[NV], b1[NV], b2[NV];
#pragma GCC unroll 2
      for (int v = 0; v < NV; v++) {
        b0[v] = vload(kr + ci * O + v * W);
        b1[v] = vload(kr + T + ci * O + v * W);
        b2[v] = vload(kr + 2 * T + ci * O + v * W);
      }
      const float* rc = row + ci;
#pragma GCC unroll 64
      for (int q = 0; q <= 2 * R; q++) {
        const vf av = vset1(rc[q * C]);
        const int r = q / 2;
        if (q % 2 == 0) {
          if (r < R)
#pragma GCC unroll 2
            for (int v = 0; v < NV; v++) acc[r][v] = vfmadd(av, b0[v], acc[r][v]);
          if (r >= 1)
#pragma GCC unroll 2
            for (int v = 0; v < NV; v++) acc[r - 1][v] = vfmadd(av, b2[v], acc[r - 1][v]);
        } else {
#pragma GCC unroll 2
          for (int v = 0; v < NV; v++) acc[r][v] = vfmadd(av, b1[v], acc[r][v]);
        }
      }
    }
  }
  float* out = y + ((n * g.ho + oy) * g.wo + ox0) * O + c0;
#pragma GCC unroll 24
  for (int r = 0; r < R; r++)
#pragma GCC unroll 2
    for (int v = 0; v < NV; v++) vstore(out + r * O + v * W, acc[r][v]);
}
template <int R, int NV>
inline void sfwd_rows(int rows, const SGeo& g, const float* x, const float* k, float* y, int64_t n, int64_t oy,
                      int64_t ox0, int64_t c0) {
  if constexpr (R > 0) {
    if (rows == R)
      sfwd_block<R, NV>(g, x, k, y, n, oy, ox0, c0);
    else
      sfwd_rows<R - 1, NV>(rows, g, x, k, y, n, oy, ox0, c0);
  }
}
// Block b of the nb blocks of a row of n pixels, as even as they come: its first pixel and its size
inline void even_blocks(int64_t n, int64_t b, int64_t nb, int64_t* p0, int* sz) {
  const int64_t base = n / nb, extra = n % nb;
  *p0 = b * base + std::min(b, extra);
  *sz = (int)(base + (b < extra));
}
inline void sfwd_row(const SGeo& g, const float* x, const float* k, float* y, int64_t n, int64_t oy) {
  for (int64_t c0 = 0; c0 < g.co; c0 += 2 * W) {
    const bool two = c0 + 2 * W <= g.co;
    const int rmax = two ? FR2 : FR1;
    const int64_t nb = (g.wo + rmax - 1) / rmax;
    for (int64_t b = 0; b < nb; b++) {
      int64_t ox;
      int sz;
      even_blocks(g.wo, b, nb, &ox, &sz);
      two ? sfwd_rows<FR2, 2>(sz, g, x, k, y, n, oy, ox, c0) : sfwd_rows<FR1, 1>(sz, g, x, k, y, n, oy, ox, c0);
    }
  }
}

// Input gradient, one column phase of one dx row: R pixels c0 .. of the phase, input channels [v0, v0 + NV W).
// taps: the nt taps of this phase (STap, _strided.h).
template <int R, int NV>
inline void sdgrad_block(const SGeo& g, const STap* taps, int nt, float* dx_row, int64_t b, int64_t c0, int64_t v0) {
  vf acc[R][NV];
  szero(acc);
  const int64_t O = g.co, C = g.ci;
  for (int t = 0; t < nt; t++)
    acc_fma<R, NV>(acc, taps[t].dy + (c0 - taps[t].shift) * O, O, 1, taps[t].kt + v0, C, O);
  float* out = dx_row + (2 * c0 + b) * C + v0;
#pragma GCC unroll 24
  for (int r = 0; r < R; r++)
#pragma GCC unroll 2
    for (int v = 0; v < NV; v++) vstore(out + 2 * r * C + v * W, acc[r][v]);
}
template <int R, int NV>
inline void sdgrad_rows(int rows, const SGeo& g, const STap* taps, int nt, float* dx_row, int64_t b, int64_t c0,
                        int64_t v0) {
  if constexpr (R > 0) {
    if (rows == R)
      sdgrad_block<R, NV>(g, taps, nt, dx_row, b, c0, v0);
    else
      sdgrad_rows<R - 1, NV>(rows, g, taps, nt, dx_row, b, c0, v0);
  }
}
inline void sdgrad_phase(const SGeo& g, const STap* taps, int nt, float* dx_row, int64_t b) {
  const int64_t np = (g.w - b + 1) / 2;  // the phase's pixels: columns b, b + 2, ... < w
  for (int64_t v0 = 0; v0 < g.ci; v0 += 2 * W) {
    const bool two = v0 + 2 * W <= g.ci;
    int64_t c = 0;
    for (; c + RB <= np; c += RB)
      two ? sdgrad_block<RB, 2>(g, taps, nt, dx_row, b, c, v0) : sdgrad_block<RB, 1>(g, taps, nt, dx_row, b, c, v0);
    if (c < np)
      two ? sdgrad_rows<RB - 1, 2>((int)(np - c), g, taps, nt, dx_row, b, c, v0)
          : sdgrad_rows<RB - 1, 1>((int)(np - c), g, taps, nt, dx_row, b, c, v0);
  }
}

// Kernel gradient of kernel row i from dL/dy row (n, oy), its three taps at once: acc[j][co][ci] += sum_ox
// x(2 oy + i, 2 ox + j, ci) dy(oy, ox, co) for co in [o0, o0 + R), ci in [v0, v0 + NV W): per dL/dy pixel, each
// dL/dy element is broadcast once for the three taps' input vectors. acc: the accumulator, [tap][co][ci].
template <int R, int NV>
inline void swgrad_block(const SGeo& g, const float* xrow, const float* dyrow, float* acc, int64_t o0, int64_t v0) {
  const int64_t C = g.ci, O = g.co;
  vf a[3][R][NV];
#pragma GCC unroll 3
  for (int j = 0; j < 3; j++)
#pragma GCC unroll 8
    for (int r = 0; r < R; r++)
#pragma GCC unroll 2
      for (int v = 0; v < NV; v++) a[j][r][v] = vload(acc + (j * O + o0 + r) * C + v0 + v * W);
  for (int64_t ox = 0; ox < g.wo; ox++) {
    const float* xp = xrow + 2 * ox * C + v0;
    vf xv[3][NV];
#pragma GCC unroll 3
    for (int j = 0; j < 3; j++)
#pragma GCC unroll 2
      for (int v = 0; v < NV; v++) xv[j][v] = vload(xp + j * C + v * W);
    const float* d = dyrow + ox * O + o0;
#pragma GCC unroll 8
    for (int r = 0; r < R; r++) {
      const vf dv = vset1(d[r]);
#pragma GCC unroll 3
      for (int j = 0; j < 3; j++)
#pragma GCC unroll 2
        for (int v = 0; v < NV; v++) a[j][r][v] = vfmadd(dv, xv[j][v], a[j][r][v]);
    }
  }
#pragma GCC unroll 3
  for (int j = 0; j < 3; j++)
#pragma GCC unroll 8
    for (int r = 0; r < R; r++)
#pragma GCC unroll 2
      for (int v = 0; v < NV; v++) vstore(acc + (j * O + o0 + r) * C + v0 + v * W, a[j][r][v]);
}
template <int R, int NV>
inline void swgrad_rows(int rows, const SGeo& g, const float* xrow, const float* dyrow, float* acc, int64_t o0,
                        int64_t v0) {
  if constexpr (R > 0) {
    if (rows == R)
      swgrad_block<R, NV>(g, xrow, dyrow, acc, o0, v0);
    else
      swgrad_rows<R - 1, NV>(rows, g, xrow, dyrow, acc, o0, v0);
  }
}
// every tap's accumulators (acc: [tap][co][ci]) from dL/dy row (n, oy)
inline void swgrad_row(const SGeo& g, const float* x, const float* dy, float* acc, int64_t n, int64_t oy) {
  const int64_t C = g.ci, O = g.co;
  const float* dyrow = dy + (n * g.ho + oy) * g.wo * O;
  for (int i = 0; i < 3; i++) {
    const float* xrow = x + (n * g.h + 2 * oy + i) * g.w * C;
    float* at = acc + i * 3 * O * C;
    for (int64_t v0 = 0; v0 < C; v0 += 2 * W) {
      const bool two = v0 + 2 * W <= C;
      int64_t o = 0;
      for (; o + WR <= O; o += WR)
        two ? swgrad_block<WR, 2>(g, xrow, dyrow, at, o, v0) : swgrad_block<WR, 1>(g, xrow, dyrow, at, o, v0);
      if (o < O)
        two ? swgrad_rows<WR - 1, 2>((int)(O - o), g, xrow, dyrow, at, o, v0)
            : swgrad_rows<WR - 1, 1>((int)(O - o), g, xrow, dyrow, at, o, v0);
    }
  }
}

}  // namespace WINO_NS
}  // namespace wino
